"""Preprocess one depth view: back-project, remove the table, crop to the part's region,
downsample, remove statistical outliers. Normals (oriented to the camera) come later, at the
resolution each stage registers at."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole import spatial
from peghole.config import PreprocessConfig
from peghole.errors import SensorError
from peghole.perception.registration import fit_height_plane_tukey, fit_plane_o3d
from peghole.sensors.camera import View, points_from_depth


@dataclass
class Region:
    """Where the part can be: a vertical cylinder around the nominal centre (base frame)."""

    center: np.ndarray
    radius: float
    z_min: float
    z_max: float


def check_view(view: View, index: int) -> np.ndarray:
    """The view's valid points (N, 3) in the camera frame; SensorError for empty/NaN views."""
    depth = np.asarray(view.depth, dtype=np.float64)
    spatial.check_transform(view.T_base_cam, f"view {index} T_base_cam")
    finite = np.isfinite(depth)
    if not finite.any():
        raise SensorError(f"view {index}: the depth image is all NaN/inf; check the camera stream")
    pts, _ = points_from_depth(np.where(finite, depth, 0.0), view.K)
    if len(pts) == 0:
        raise SensorError(f"view {index}: the depth image has no valid pixel (all zeros); "
                          "check the exposure, range and that the camera is connected")
    return pts


def preprocess_view(view: View, region: Region, table_z: float, cfg: PreprocessConfig, index: int = 0,
                    p_cam: np.ndarray | None = None):
    """An open3d PointCloud of the part's points in the view, in the *camera* frame.

    Crop and table removal are done in the base frame with the believed camera pose; the cloud
    is returned in the camera frame so that reconstruction can move it by its own pose estimate.
    Normals are estimated later, at the resolution each stage registers at. ``p_cam``: the view's
    points from ``check_view``, when the caller has them already.
    """
    import open3d as o3d

    spatial.check_transform(view.T_base_cam, f"view {index} T_base_cam")
    p_cam = check_view(view, index) if p_cam is None else p_cam
    R, t = view.T_base_cam[:3, :3], view.T_base_cam[:3, 3]
    # Remove the table first (most of the image): everything within the threshold above the
    # plane z = table_z; the threshold grows with range^2 as the stereo depth noise does.
    z_base = p_cam @ R[2] + t[2]
    keep = (z_base > table_z + cfg.table_threshold_m + cfg.table_noise_per_m2 * p_cam[:, 2] ** 2) & (z_base <= region.z_max)
    p_cam = p_cam[keep]
    # Crop to the cylinder where the part can lie.
    xy_base = p_cam @ R[:2].T + t[:2]
    pts = p_cam[np.sum((xy_base - region.center[:2]) ** 2, axis=1) <= region.radius**2]
    if len(pts) < cfg.min_points:
        raise SensorError(f"view {index}: only {len(pts)} points remain inside the part's region "
                          f"(need {cfg.min_points}); the part is not in this view - check the "
                          "scan plan, the nominal pose and the camera pose")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd = pcd.voxel_down_sample(cfg.voxel_m)
    pcd, _ = pcd.remove_statistical_outlier(cfg.sor_neighbors, cfg.sor_std_ratio)
    if len(pcd.points) < cfg.min_points:
        raise SensorError(f"view {index}: {len(pcd.points)} points after filtering (need {cfg.min_points})")
    return pcd


@dataclass
class Leveling:
    """What ``level_on_table`` changed in one view (for reports)."""

    tilt_deg: float  # rotation applied about the camera centre
    height_m: float  # camera height change
    points: int  # table points used


def level_on_table(view: View, table_z: float, cfg: PreprocessConfig, index: int,
                   p_cam: np.ndarray | None = None) -> tuple[np.ndarray, Leveling | None]:
    """T_base_cam corrected so that the table seen in the view lies on the known plane z = table_z.

    A free reference: the table's plane fixes 3 of the 6 pose errors of every view (the two tilts
    and the height) - the part of a hand-eye or robot error that shifts the scene most. The plane
    is fitted robustly in the believed base frame, its normal turned onto +z about the camera
    centre, and the camera put at the measured height above it. Returns the pose unchanged (and
    None) when the view sees too little table. Assumes the table is flat and its plane known in
    the base frame (the robot stands on it); switch it off otherwise.
    """
    p_cam = check_view(view, index) if p_cam is None else p_cam
    R, t = view.T_base_cam[:3, :3], view.T_base_cam[:3, 3]
    p_base = p_cam @ R.T + t
    near = np.abs(p_base[:, 2] - table_z) < cfg.level_band_m
    if near.sum() < cfg.level_min_points:
        return view.T_base_cam, None
    P = p_base[near][:: max(1, int(near.sum()) // 20000)]
    # Robust plane z = a x + b y + c in the believed base frame (Tukey-weighted least squares
    # started from the known table, deterministic): the part's feet in the band get no weight.
    coef, w = fit_height_plane_tukey(P, np.array([0.0, 0.0, table_z]), cfg.level_tukey_m, 8)
    n_base = np.array([-coef[0], -coef[1], 1.0]) / np.linalg.norm([coef[0], coef[1], 1.0])
    if n_base[2] < np.cos(np.radians(10.0)):
        return view.T_base_cam, None  # not the table: a > 10 deg tilt is no pose error
    height = float(t[2] - (coef[0] * t[0] + coef[1] * t[1] + coef[2])) * n_base[2]  # camera above the plane
    # Minimal rotation taking the observed normal onto +z, about the camera centre.
    axis = np.cross(n_base, [0.0, 0.0, 1.0])
    angle = float(np.arcsin(np.clip(np.linalg.norm(axis), 0.0, 1.0)))
    R_c = spatial.rotvec_to_matrix(axis / max(np.linalg.norm(axis), 1e-12) * angle)
    T = spatial.transform_from(R_c @ R, [t[0], t[1], table_z + height])
    return T, Leveling(float(np.degrees(angle)), float(table_z + height - t[2]), int((w > 0).sum()))


def fit_table_plane(points_base: np.ndarray, threshold: float, rng_seed: int) -> float:
    """Height of the dominant near-horizontal plane (RANSAC), for cells whose table is not known."""
    (a, b, c, d), inl = fit_plane_o3d(points_base, threshold, 500, rng_seed)
    if abs(c) < 0.95 or len(inl) < 0.1 * len(points_base):
        raise SensorError("no horizontal table plane found; give table_z_m in the config")
    return float(-d / c)
