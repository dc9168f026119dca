"""Synthetic hand-eye stations with a known X and Y (tests, benchmarks): a grid of points seen by a
640x480 camera, pixels with Gaussian noise, T_cam_target from PnP on them (so its error has PnP's
shape: depth along the optical axis worst), the robot's reported pose with Gaussian noise in the
flange frame, and outlier stations."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from peghole import spatial
from peghole.calibration.handeye import Mount, check_mount


@dataclass(frozen=True)
class SyntheticStations:
    """Stations of a simulated calibration without images: the truth ``X``, ``Y``; what a user
    would record: ``T_base_flange`` (the robot's report, noisy; corrupted at ``outliers``),
    ``image_points`` (noisy pixels of ``object_points``) and ``T_cam_target`` (PnP on them)."""

    mount: str
    X: np.ndarray
    Y: np.ndarray
    T_base_flange: np.ndarray
    T_cam_target: np.ndarray
    image_points: list
    object_points: np.ndarray
    K: np.ndarray
    outliers: tuple[int, ...]
    T_cam_target_true: np.ndarray | None = None  # the target's true pose in the camera (M, 4, 4)


def _default_truth(mount: str) -> tuple[np.ndarray, np.ndarray]:
    if mount == "in-hand":  # T_flange_cam, T_base_target (board face up on the table)
        return (spatial.transform_from(Rotation.from_euler("xyz", [4, -6, 92], degrees=True).as_matrix(),
                                       [0.032, -0.051, 0.064]),
                spatial.transform_from(Rotation.from_euler("xyz", [180, 0, 8], degrees=True).as_matrix(),
                                       [0.52, 0.08, 0.012]))
    return (spatial.look_at([1.1, 0.2, 0.7], [0.5, 0.0, 0.35]),  # T_base_cam, T_flange_target
            spatial.transform_from(Rotation.from_euler("xyz", [0, 0, 30], degrees=True).as_matrix(),
                                   [0.01, -0.02, 0.04]))


def synthetic_stations(rng: np.random.Generator, *, mount: Mount = "in-hand", n: int = 20,
                       truth: tuple[np.ndarray, np.ndarray] | None = None, grid: tuple[int, int] = (9, 6),
                       pitch_m: float = 0.025, distance_m: tuple[float, float] = (0.35, 0.6),
                       tilt_deg: tuple[float, float] = (5.0, 35.0), px_sigma: float = 0.2,
                       robot_t_sigma_m: float = 2e-4, robot_r_sigma_rad: float = np.radians(0.02),
                       outliers: int = 0, outlier_t_m: float = 0.005,
                       outlier_r_rad: float = np.radians(1.0), target_noise: str = "pnp",
                       target_t_sigma_m: float = 2e-4, target_r_sigma_rad: float = np.radians(0.02)) -> SyntheticStations:
    """``n`` stations seeing a ``grid`` of points ``pitch_m`` apart from ``distance_m`` at a tilt
    of ``tilt_deg`` off the board's normal (random azimuth, ±40° roll), a 640x480 camera of 600 px
    focal length: pixels with ``px_sigma`` noise, the robot's reported pose with Gaussian
    ``robot_*_sigma`` noise, and ``outliers`` stations whose robot pose is off by exactly
    ``outlier_t_m`` and ``outlier_r_rad`` in random directions. ``target_noise="pnp"``: T_cam_target
    from PnP on the noisy pixels (its error has PnP's shape: depth and tilt worst); ``"isotropic"``:
    the true pose with Gaussian ``target_*_sigma`` per axis instead (the image points stay as they are)."""
    check_mount(mount)
    if target_noise not in ("pnp", "isotropic"):
        raise ValueError(f"target_noise={target_noise!r}; use pnp or isotropic")
    X, Y = truth if truth is not None else _default_truth(mount)
    K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])
    c, r = np.meshgrid(np.arange(grid[0]), np.arange(grid[1]))
    P = np.column_stack([c.ravel() * pitch_m, r.ravel() * pitch_m, np.zeros(c.size)])
    centre = P.mean(axis=0)
    bad = tuple(sorted(rng.choice(n, size=outliers, replace=False).tolist())) if outliers else ()
    G_rep, B_meas, uvs, B_true = [], [], [], []
    while len(B_meas) < n:
        th, ph = np.radians(rng.uniform(*tilt_deg)), rng.uniform(0, 2 * np.pi)
        d = rng.uniform(*distance_m)
        eye = centre + d * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])
        T_target_cam = spatial.look_at(eye, centre + rng.normal(scale=0.02, size=3), up=[0.0, 1.0, 0.0])
        T_target_cam = T_target_cam @ spatial.transform_from(
            Rotation.from_rotvec([0, 0, np.radians(rng.uniform(-40, 40))]).as_matrix())
        B = spatial.invert(T_target_cam)
        pc = P @ B[:3, :3].T + B[:3, 3]
        uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        if not (np.all(uv > 5) and np.all(uv < [635, 475])):
            continue  # the whole board in view
        uv = uv + rng.normal(scale=px_sigma, size=uv.shape)
        ok, rv, tv = cv2.solvePnP(P, uv, K, None, flags=cv2.SOLVEPNP_IPPE)
        rv, tv = cv2.solvePnPRefineLM(P, uv, K, None, rv, tv)
        if target_noise == "pnp":
            B_meas.append(spatial.transform_from(cv2.Rodrigues(rv)[0], tv.ravel()))
        else:
            B_meas.append(spatial.perturb(B, rng, target_t_sigma_m, target_r_sigma_rad))
        uvs.append(uv)
        B_true.append(B)
        loop = Y @ T_target_cam @ spatial.invert(X)  # in-hand T_base_flange; to-hand T_flange_base
        T_bf = loop if mount == "in-hand" else spatial.invert(loop)
        i = len(B_meas) - 1
        if i in bad:
            u, w = rng.normal(size=3), rng.normal(size=3)
            T_bf = T_bf @ spatial.transform_from_rotvec(w / np.linalg.norm(w) * outlier_r_rad,
                                                        u / np.linalg.norm(u) * outlier_t_m)
        else:
            T_bf = spatial.perturb(T_bf, rng, robot_t_sigma_m, robot_r_sigma_rad)
        G_rep.append(T_bf)
    return SyntheticStations(mount, X, Y, np.array(G_rep), np.array(B_meas), uvs, P, K, bad, np.array(B_true))
