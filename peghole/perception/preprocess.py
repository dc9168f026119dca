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
    spatial.check_transform(view.T_base_cam, f"view {index} T_base_cam")
    pts, _ = points_from_depth(view.depth, view.K)  # NaN and inf are no return there (as 0 is)
    if len(pts) == 0 and not np.isfinite(np.asarray(view.depth, dtype=np.float64)).any():
        raise SensorError(f"view {index}: the depth image is all NaN/inf; check the camera stream")
    if len(pts) == 0:
        raise SensorError(f"view {index}: the depth image has no valid pixel (all zeros); "
                          "check the exposure, range and that the camera is connected")
    return pts


def preprocess_view(view: View, region: Region, table_z: float, cfg: PreprocessConfig, index: int = 0,
                    p_cam: np.ndarray | None = None, plane: np.ndarray | None = None):
    """An open3d PointCloud of the part's points in the view, in the *camera* frame.

    Crop and table removal are done in the base frame with the believed camera pose; the cloud
    is returned in the camera frame so that reconstruction can move it by its own pose estimate.
    Normals are estimated later, at the resolution each stage registers at. ``p_cam``: the view's
    points from ``check_view``, when the caller has them already. ``plane``: the table as the
    height plane z = a x + b y + c fitted from the scan (``fit_scan_table``); None: z = table_z.
    """
    import open3d as o3d

    spatial.check_transform(view.T_base_cam, f"view {index} T_base_cam")
    p_cam = check_view(view, index) if p_cam is None else p_cam
    R, t = view.T_base_cam[:3, :3], view.T_base_cam[:3, 3]
    # Remove the table first (most of the image): everything within the threshold above the
    # plane z = table_z; the threshold grows with range^2 as the stereo depth noise does.
    z_base = p_cam @ R[2] + t[2]
    z_table = table_z if plane is None else (p_cam @ R[:2].T + t[:2]) @ plane[:2] + plane[2]
    keep = (z_base > z_table + cfg.table_threshold_m + cfg.table_noise_per_m2 * p_cam[:, 2] ** 2) & (z_base <= region.z_max)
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
                   p_cam: np.ndarray | None = None, plane: np.ndarray | None = None) -> tuple[np.ndarray, Leveling | None]:
    """T_base_cam corrected so that the table seen in the view lies on the known plane z = table_z.

    A free reference: the table's plane fixes 3 of the 6 pose errors of every view (the two tilts
    and the height) - the part of a hand-eye or robot error that shifts the scene most. The plane
    is fitted robustly in the believed base frame, its normal turned onto +z about the camera
    centre, and the camera put at the measured height above it. Returns the pose unchanged (and
    None) when the view sees too little table. Assumes the table is flat and its plane known in
    the base frame (the robot stands on it); switch it off otherwise, or give ``plane``: the
    table z = a x + b y + c fitted from the whole scan (``fit_scan_table``), the view then levelled
    onto that plane instead (its tilt and height are estimated, not assumed).
    """
    target = np.array([0.0, 0.0, table_z]) if plane is None else np.asarray(plane, dtype=np.float64)
    p_cam = check_view(view, index) if p_cam is None else p_cam
    R, t = view.T_base_cam[:3, :3], view.T_base_cam[:3, 3]
    # The band from the base z alone (and x, y only for a tilted plane); the ~20k points the fit
    # takes moved to the base frame, not the whole image.
    h = p_cam @ R[2] + (t[2] - target[2])
    if plane is not None:
        h -= (p_cam @ R[:2].T + t[:2]) @ target[:2]
    near = np.flatnonzero(np.abs(h) < cfg.level_band_m)
    if len(near) < cfg.level_min_points:
        return view.T_base_cam, None
    P = p_cam[near[:: max(1, len(near) // 20000)]] @ R.T + t
    # Robust plane z = a x + b y + c in the believed base frame (Tukey-weighted least squares
    # started from the target table, deterministic): the part's feet in the band get no weight.
    coef, w = fit_height_plane_tukey(P, target, cfg.level_tukey_m, 8)
    n_base = np.array([-coef[0], -coef[1], 1.0]) / np.linalg.norm([coef[0], coef[1], 1.0])
    n_target = np.array([-target[0], -target[1], 1.0]) / np.linalg.norm([target[0], target[1], 1.0])
    if n_base @ n_target < np.cos(np.radians(10.0)):
        return view.T_base_cam, None  # not the table: a > 10 deg tilt is no pose error
    height = float(t[2] - (coef[0] * t[0] + coef[1] * t[1] + coef[2])) * n_base[2]  # camera above the plane
    # Minimal rotation taking the observed normal onto the target's, about the camera centre.
    axis = np.cross(n_base, n_target)
    angle = float(np.arcsin(np.clip(np.linalg.norm(axis), 0.0, 1.0)))
    R_c = spatial.rotvec_to_matrix(axis / max(np.linalg.norm(axis), 1e-12) * angle)
    # the camera moved along z to the measured height above the target plane
    z_cam = float(target[0] * t[0] + target[1] * t[1] + target[2] + height / n_target[2])
    T = spatial.transform_from(R_c @ R, [t[0], t[1], z_cam])
    return T, Leveling(float(np.degrees(angle)), float(z_cam - t[2]), int((w > 0).sum()))


def fit_scan_table(views: list[View], p_cams: list[np.ndarray], table_z: float, cfg: PreprocessConfig
                   ) -> np.ndarray:
    """The table plane z = a x + b y + c (base frame) fitted to every view's table points at once
    with the believed camera poses: Tukey-weighted least squares started from z = table_z over
    the points within ``table_search_m`` of it (the per-view pose errors average out over the
    views; the table's own tilt and height do not). SensorError when the views see too little
    table or the plane is steeper than ``max_table_tilt_deg``."""
    chunks = []
    for v, p in zip(views, p_cams):
        p_base = spatial.apply(v.T_base_cam, p)
        near = np.abs(p_base[:, 2] - table_z) < cfg.table_search_m
        chunks.append(p_base[near][:: max(1, int(near.sum()) // 20000)])  # at most ~20k points a view
    P = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    if len(P) < cfg.level_min_points:
        raise SensorError(f"only {len(P)} table points within {cfg.table_search_m * 1e3:.0f} mm of z = {table_z} m "
                          "in the scan: the table plane cannot be fitted; set preprocess.table_plane: known")
    # a wide robust scale first (the tilt may put the far table ~1 cm off), then the fine one
    coef, _ = fit_height_plane_tukey(P, np.array([0.0, 0.0, table_z]), 2.0 * cfg.table_search_m / 3.0, 4)
    coef, _ = fit_height_plane_tukey(P, coef, cfg.level_tukey_m, 8)
    tilt = np.degrees(np.arctan(np.hypot(coef[0], coef[1])))
    if tilt > cfg.max_table_tilt_deg:
        raise SensorError(f"the fitted table is tilted {tilt:.1f} deg (more than preprocess.max_table_tilt_deg "
                          f"{cfg.max_table_tilt_deg}): check the camera poses or the table")
    return coef


def fit_table_plane(points_base: np.ndarray, threshold: float, rng_seed: int) -> float:
    """Height of the dominant near-horizontal plane (RANSAC), for cells whose table is not known."""
    (a, b, c, d), inl = fit_plane_o3d(points_base, threshold, 500, rng_seed)
    if abs(c) < 0.95 or len(inl) < 0.1 * len(points_base):
        raise SensorError("no horizontal table plane found; give table_z_m in the config")
    return float(-d / c)
