"""A simulated eye-in-hand depth scan: the true (fabricated) part on a table, ray cast from the
true camera poses, D435-like (or ToF) noise; the robot believes slightly different camera poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from peghole import spatial
from peghole.cad.workpiece import Hole, Workpiece
from peghole.config import CameraConfig, CameraPoseErrors, ScanPlanConfig, SceneConfig
from peghole.sensors.camera import View
from peghole.perception.scan_plan import plan_scan
from peghole.sensors.camera import Intrinsics
from peghole.sensors.render import RaycastScene
from peghole.cad.resting import footprint_radius
from peghole.sim.randomize import anywhere_placement, fabricate, random_distractors, random_placement, resting_pose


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
    """T_base_part of the nominal placement: at the nominal place and yaw, on the part's own
    resting face (``peghole.cad.resting.on_face`` applies ``scene.resting_face`` to the part)."""
    return resting_pose(workpiece, np.array(scene.nominal_xy_m), np.radians(scene.nominal_yaw_deg), scene.table_z_m)


def simulate_scan(workpiece: Workpiece, scene: SceneConfig, camera: CameraConfig, plan: ScanPlanConfig,
                  rng: np.random.Generator, T_base_part_true: np.ndarray | None = None,
                  T_base_cam_planned: list[np.ndarray] | None = None,
                  pose_errors: CameraPoseErrors | None = None,
                  distractors: list[tuple[trimesh.Trimesh, np.ndarray]] = ()) -> SimulatedScan:
    """Place, fabricate, scan. Every random draw comes from ``rng`` in a fixed order. The camera
    poses the robot believes are the planned ones; the true ones differ by ``pose_errors`` (by
    default ``CameraPoseErrors()``: 1 mm / 0.3° hand-eye, 0.5 mm / 0.15° per view, RMS).
    ``distractors``: other objects on the table, (mesh, T_base_object) each."""
    pose_errors = CameraPoseErrors() if pose_errors is None else pose_errors
    T_nom = nominal_pose(workpiece, scene)
    if T_base_part_true is None and scene.placement == "anywhere":
        T_base_part_true = anywhere_placement(workpiece, T_nom, rng, scene.max_offset_m, scene.table_z_m,
                                              scene.faces)
    elif T_base_part_true is None:
        T_base_part_true = random_placement(workpiece, T_nom, rng, scene.max_offset_m,
                                            np.radians(scene.max_yaw_deg), scene.table_z_m)
    if scene.distractors and not distractors:  # drawn only then: scans without them keep their draws
        radius = footprint_radius(workpiece, T_base_part_true)
        distractors = random_distractors(rng, scene.distractors, T_nom, scene.max_offset_m, T_base_part_true, radius,
                                         scene.table_z_m)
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
    # believed = true · E for the shared (hand-eye) and the per-view (robot) error: true = believed · E⁻¹
    E_shared = spatial.invert(pose_errors.hand_eye.draw(rng))  # true = believed · E_shared
    views, T_true = [], []
    for T_b in T_base_cam_planned:
        T_t = T_b @ E_shared @ spatial.invert(pose_errors.per_view.draw(rng))
        depth, cos, _ = rs.render(T_t, K)
        views.append(View(camera.noisy(depth, cos, K.fx, rng), K, T_b))
        T_true.append(T_t)
    holes_true = [h.transformed(T_base_part_true) for h in part.holes]
    return SimulatedScan(views, T_true, T_base_part_true, T_nom, holes_true, part, E_shared)
