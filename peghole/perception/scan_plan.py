"""Scan plan: n camera poses that cover the nominal part (seed 000 sec. 3, 5.2)."""

from __future__ import annotations

import numpy as np

from peghole import spatial
from peghole.config import ScanPlanConfig


def plan_scan(T_base_part_nominal: np.ndarray, part_center: np.ndarray, cfg: ScanPlanConfig) -> list[np.ndarray]:
    """T_base_cam for each of the n views.

    The cameras lie on an arc of radius ``distance_m`` around the nominal part centre, linearly
    interpolated in angle between the first and the last pose (as in the seed), all looking at
    the centre, so consecutive views overlap widely. The arc's plane is tilted from the vertical
    by (90 - elevation) towards the robot side (-x of the part frame... here base -y).
    """
    c = spatial.apply(T_base_part_nominal, np.asarray(part_center, float)[None])[0]
    yaw = np.arctan2(T_base_part_nominal[1, 0], T_base_part_nominal[0, 0])
    R_yaw = spatial.rotvec_to_matrix([0.0, 0.0, yaw])
    tilt = np.radians(90.0 - cfg.elevation_deg)
    half = 0.5 * np.radians(cfg.arc_deg)
    poses = []
    for theta in np.linspace(-half, half, cfg.n_views):
        if cfg.sweep_axis == "x":
            d = np.array([np.sin(theta) * np.cos(tilt), -np.sin(tilt), np.cos(theta) * np.cos(tilt)])
        else:
            d = np.array([-np.sin(tilt), np.sin(theta) * np.cos(tilt), np.cos(theta) * np.cos(tilt)])
        eye = c + R_yaw @ d * cfg.distance_m
        # image width along the part's long (x) axis
        poses.append(spatial.look_at(eye, c, up=R_yaw @ np.array([0.0, 1.0, 0.0])))
    return poses


def candidate_views(center: np.ndarray, distance: float, elevations_deg: tuple[float, ...] = (40.0, 60.0),
                    n_azimuth: int = 12) -> list[np.ndarray]:
    """T_base_cam on rings around ``center`` (base frame): ``n_azimuth`` directions at each
    elevation, ``distance`` from it, looking at it, image rows horizontal (the next-best view's
    candidates, peghole.perception.next_best_view; the cell keeps those its arm reaches)."""
    c = np.asarray(center, float)
    poses = []
    for el in np.radians(elevations_deg):
        for az in np.linspace(0.0, 2 * np.pi, n_azimuth, endpoint=False):
            d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            poses.append(spatial.look_at(c + distance * d, c))  # image rows horizontal, the table down
    return poses
