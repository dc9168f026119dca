"""A simulated recorded sequence at a Kinect's size: a hand-held depth camera (640 x 480, 57 deg,
7.5 cm baseline) walking past a room (floor, three walls, a table with boxes, the panel on it),
ray cast with the repository's stereo noise model; the truth is known, and the "recorded" poses
are the truth off by a given translation and rotation per view (issue #24's benchmark)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from peghole import spatial
from peghole.sensors.camera import Intrinsics, points_from_depth
from peghole.sensors.noise import DepthNoise, apply_depth_noise
from peghole.sensors.render import RaycastScene

# sigma_z = z^2 sigma_d / (f B) = 1.4e-3 z^2 (m), the Kinect v1 random error of Khoshelham & Elberink (2012)
KINECT_NOISE = DepthNoise(baseline_m=0.075, sigma_disparity_px=0.06, min_range_m=0.5, max_range_m=4.5)


@dataclass
class RecordedViews:
    clouds_cam: list[np.ndarray]  # (N_i, 3) per view, camera frame (m)
    T_world_cam_true: list[np.ndarray]
    T_world_cam_input: list[np.ndarray]  # the truth off by the pose error
    K: Intrinsics


def room_scene(rng: np.random.Generator, with_panel: bool = True) -> RaycastScene:
    """Floor (6 x 6 m), three walls (2.6 m), a table (1.4 x 0.8 x 0.75 m) with boxes on it and
    on the floor, and the panel part on the table: enough structure in every direction for ICP."""
    rs = RaycastScene()

    def box(size, centre, yaw=0.0, name="box"):
        m = trimesh.creation.box(size)
        T = spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, yaw]), centre)
        rs.add(m.vertices, m.faces, T, name)

    box((6.0, 6.0, 0.05), (0.0, 0.0, -0.025), name="floor")
    box((0.1, 6.0, 2.6), (-3.0, 0.0, 1.3), name="wall")
    box((6.0, 0.1, 2.6), (0.0, 3.0, 1.3), name="wall")
    box((6.0, 0.1, 2.6), (0.0, -3.0, 1.3), name="wall")
    box((1.4, 0.8, 0.04), (0.0, 0.0, 0.73), name="table")
    for x in (-0.65, 0.65):
        for y in (-0.35, 0.35):
            box((0.05, 0.05, 0.71), (x, y, 0.355), name="leg")
    for _ in range(5):  # boxes on the table
        s = rng.uniform(0.08, 0.3, 3)
        box(s, (rng.uniform(-0.55, 0.55), rng.uniform(-0.3, 0.3), 0.75 + s[2] / 2), rng.uniform(0, np.pi))
    for _ in range(6):  # and on the floor
        s = rng.uniform(0.2, 0.7, 3)
        ang = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(1.2, 2.4)
        box(s, (r * np.cos(ang), r * np.sin(ang), s[2] / 2), rng.uniform(0, np.pi))
    if with_panel:
        from peghole.cad import load_workpiece

        w = load_workpiece("panel")
        V = np.asarray(w.mesh.vertices)
        rs.add(V, w.mesh.faces, spatial.transform_from(p=(0.1, 0.0, 0.75 - V[:, 2].min())), "panel")
    return rs


def camera_track(n_views: int, rng: np.random.Generator, arc_deg: float = 70.0, radius_m: float = 2.0,
                 height_m: float = 1.5) -> list[np.ndarray]:
    """T_world_cam of a hand-held walk on an arc around the table, looking at it, with jitter."""
    out = []
    for a in np.radians(np.linspace(-arc_deg / 2, arc_deg / 2, n_views)) + np.radians(-90.0):
        eye = np.array([radius_m * np.cos(a), radius_m * np.sin(a), height_m]) + rng.normal(0, 0.03, 3)
        target = np.array([0.0, 0.0, 0.8]) + rng.normal(0, 0.1, 3)
        out.append(spatial.look_at(eye, target))
    return out


def off_by(T: np.ndarray, rng: np.random.Generator, error_m: float, error_deg: float) -> np.ndarray:
    """T composed with a motion of exactly ``error_m`` and ``error_deg`` in random directions."""
    u, w = rng.normal(size=3), rng.normal(size=3)
    dT = spatial.transform_from_rotvec(w / np.linalg.norm(w) * np.radians(error_deg), u / np.linalg.norm(u) * error_m)
    return T @ dT


def simulate_recording(n_views: int = 20, rng: np.random.Generator | None = None, error_m: float = 0.005,
                       error_deg: float = 1.0, width: int = 640, height: int = 480, hfov_deg: float = 57.0,
                       exact_first: bool = False) -> RecordedViews:
    """The views of a Kinect-like walk past the room; ``exact_first``: view 0's input pose is the
    truth (the recording's world frame is its first camera)."""
    rng = rng or np.random.default_rng(0)
    rs = room_scene(rng)
    K = Intrinsics.from_fov(width, height, hfov_deg)
    T_true = camera_track(n_views, rng)
    clouds, T_in = [], []
    for i, T in enumerate(T_true):
        depth, cos, _ = rs.render(T, K)
        noisy = apply_depth_noise(depth, cos, K.fx, KINECT_NOISE, rng)
        clouds.append(points_from_depth(noisy, K)[0])
        T_in.append(T.copy() if (exact_first and i == 0) else off_by(T, rng, error_m, error_deg))
    return RecordedViews(clouds, T_true, T_in, K)


def pose_errors(T_est: list[np.ndarray], T_true: list[np.ndarray], align: bool = False,
                depth_m: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Per view (translation error m, rotation error deg); ``align``: after the best rigid map of
    the estimated trajectory onto the true one (the gauge that no scan can tell), fitted on
    points ``depth_m`` in front of every camera: the scene's distance (a fit at 2 m in front of a
    camera 0.5 m from its scene weighs turns by a lever the scene does not have)."""
    if align:
        from peghole.perception.reconstruct import fit_poses_rigidly

        G = fit_poses_rigidly(T_est, T_true, depth=depth_m)
        T_est = [G @ T for T in T_est]
    e = [spatial.pose_error(a, b) for a, b in zip(T_est, T_true)]
    return np.array([x[0] for x in e]), np.degrees([x[1] for x in e])
