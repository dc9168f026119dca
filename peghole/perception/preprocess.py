"""Preprocess one depth view: back-project, remove the table, crop to the part's region,
downsample, remove statistical outliers. Normals (oriented to the camera) come later, at the
resolution each stage registers at."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole import spatial
from peghole.config import PreprocessConfig
from peghole.errors import SensorError
from peghole.sensors.camera import Intrinsics, points_from_depth


@dataclass
class View:
    """One depth capture: z-depth image (H, W) in metres (0/NaN = no return), the camera's
    intrinsics and the pose the robot believes the camera had, T_base_cam."""

    depth: np.ndarray
    K: Intrinsics
    T_base_cam: np.ndarray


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


def preprocess_view(view: View, region: Region, table_z: float, cfg: PreprocessConfig, index: int = 0):
    """An open3d PointCloud of the part's points in the view, in the *camera* frame.

    Crop and table removal are done in the base frame with the believed camera pose; the cloud
    is returned in the camera frame so that reconstruction can move it by its own pose estimate.
    Normals are estimated later, at the resolution each stage registers at.
    """
    import open3d as o3d

    p_cam = check_view(view, index)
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


def estimate_normals(pcd, radius: float, max_nn: int, viewpoint: np.ndarray) -> None:
    """Normals in place, oriented towards the viewpoint (the camera that saw the points)."""
    import open3d as o3d

    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    pcd.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64))


def fit_table_plane(points_base: np.ndarray, threshold: float, rng_seed: int) -> float:
    """Height of the dominant near-horizontal plane (RANSAC), for cells whose table is not known."""
    import open3d as o3d

    o3d.utility.random.seed(rng_seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_base))
    (a, b, c, d), inl = pcd.segment_plane(threshold, 3, 500)
    if abs(c) < 0.95 or len(inl) < 0.1 * len(points_base):
        raise SensorError("no horizontal table plane found; give table_z_m in the config")
    return float(-d / c)
