"""A simulated eye-in-hand depth scan: the true (fabricated) part on a table, ray cast from the
true camera poses, D435-like (or ToF) noise; the robot believes slightly different camera poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from peghole import spatial
from peghole.cad.workpiece import Hole, Workpiece
from peghole.config import CameraConfig, ScanPlanConfig, SceneConfig
from peghole.perception.preprocess import View
from peghole.perception.scan_plan import plan_scan
from peghole.sensors.camera import Intrinsics
from peghole.sensors.render import RaycastScene
from peghole.sim.randomize import fabricate, random_placement, resting_pose


@dataclass
class SimulatedScan:
    views: list[View]  # depth + believed T_base_cam
    T_base_cam_true: list[np.ndarray]
    T_base_part_true: np.ndarray
    T_base_part_nominal: np.ndarray
    holes_true: list[Hole]  # base frame, as fabricated
    part_true: Workpiece  # part frame, as fabricated
    T_error_shared: np.ndarray  # believed -> true camera, common to all views


def nominal_pose(workpiece: Workpiece, scene: SceneConfig) -> np.ndarray:
    return resting_pose(workpiece, np.array(scene.nominal_xy_m), np.radians(scene.nominal_yaw_deg), scene.table_z_m)


def simulate_scan(workpiece: Workpiece, scene: SceneConfig, camera: CameraConfig, plan: ScanPlanConfig,
                  rng: np.random.Generator, T_base_part_true: np.ndarray | None = None,
                  T_base_cam_planned: list[np.ndarray] | None = None,
                  distractors: list[tuple[trimesh.Trimesh, np.ndarray]] = ()) -> SimulatedScan:
    """Place, fabricate, scan. Every random draw comes from ``rng`` in a fixed order.
    ``distractors``: other objects on the table, (mesh, T_base_object) each."""
    T_nom = nominal_pose(workpiece, scene)
    if T_base_part_true is None:
        T_base_part_true = random_placement(workpiece, T_nom, rng, scene.max_offset_m,
                                            np.radians(scene.max_tilt_deg), scene.table_z_m)
    part = fabricate(workpiece, rng, scene.fabrication_m)
    rs = RaycastScene()
    table = trimesh.creation.box((2.0, 2.0, 0.05))
    rs.add(table.vertices, table.faces, spatial.transform_from(p=[0.5, 0.0, scene.table_z_m - 0.025]), "table")
    rs.add(part.mesh.vertices, part.mesh.faces, T_base_part_true, "part")
    for k, (mesh, T) in enumerate(distractors):
        rs.add(mesh.vertices, mesh.faces, T, f"distractor{k}")
    K = Intrinsics.from_fov(camera.width, camera.height, camera.hfov_deg)
    if T_base_cam_planned is None:
        T_base_cam_planned = plan_scan(T_nom, workpiece.mesh.bounds.mean(0), plan)
    # The robot believes it is at the planned poses; the truth differs by a shared (hand-eye)
    # and a per-view (robot) error.
    E_shared = spatial.perturb(np.eye(4), rng, scene.shared_error_m / np.sqrt(3), np.radians(scene.shared_error_deg) / np.sqrt(3))
    views, T_true = [], []
    for T_b in T_base_cam_planned:
        T_t = spatial.perturb(T_b @ E_shared, rng, scene.view_error_m / np.sqrt(3), np.radians(scene.view_error_deg) / np.sqrt(3))
        depth, cos, _ = rs.render(T_t, K)
        views.append(View(camera.noisy(depth, cos, K.fx, rng), K, T_b))
        T_true.append(T_t)
    holes_true = [h.transformed(T_base_part_true) for h in part.holes]
    return SimulatedScan(views, T_true, T_base_part_true, T_nom, holes_true, part, E_shared)
