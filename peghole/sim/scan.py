"""A simulated eye-in-hand depth scan: the true (fabricated) part on a table, ray cast from the
true camera poses, D435-like (or ToF) noise; the robot believes slightly different camera poses."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import trimesh

from peghole import spatial
from peghole.cad.resting import footprint_radius
from peghole.cad.workpiece import Hole, Workpiece
from peghole.config import CameraConfig, CameraPoseErrors, ScanPlanConfig, SceneConfig, WorldConfig
from peghole.perception.scan_plan import plan_scan
from peghole.sensors.artifacts import captured
from peghole.sensors.camera import Intrinsics, View
from peghole.sensors.render import RaycastScene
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
    T_base_table: np.ndarray | None = None  # the table's pose (its top at z = 0 of this frame); None: level
    # more views of the same scene later (the close look, peghole.perception.close_look): believed
    # T_base_cam list, a generator for their pose errors and noise -> (views, true T_base_cam list)
    capture: Callable[[list[np.ndarray], np.random.Generator], tuple[list[View], list[np.ndarray]]] | None = \
        field(default=None, repr=False, compare=False)


def tilt_about(point: np.ndarray, rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation by an angle uniform in [0, max_deg] about a random horizontal axis through
    ``point`` (base frame): T_base_base' applied to what rests there."""
    phi = rng.uniform(0.0, 2.0 * np.pi)
    axis = np.array([np.cos(phi), np.sin(phi), 0.0])
    R = spatial.rotvec_to_matrix(axis * np.radians(rng.uniform(0.0, max_deg)))
    return spatial.transform_from(p=point) @ spatial.transform_from(R) @ spatial.transform_from(p=-np.asarray(point))


def nominal_pose(workpiece: Workpiece, scene: SceneConfig) -> np.ndarray:
    """T_base_part of the nominal placement: at the nominal place and yaw, on the part's own
    resting face (``peghole.cad.resting.on_face`` applies ``scene.resting_face`` to the part)."""
    return resting_pose(workpiece, np.array(scene.nominal_xy_m), np.radians(scene.nominal_yaw_deg), scene.table_z_m)


def simulate_scan(workpiece: Workpiece, scene: SceneConfig, camera: CameraConfig, plan: ScanPlanConfig,
                  rng: np.random.Generator, T_base_part_true: np.ndarray | None = None,
                  T_base_cam_planned: list[np.ndarray] | None = None,
                  pose_errors: CameraPoseErrors | None = None,
                  distractors: list[tuple[trimesh.Trimesh, np.ndarray]] = (),
                  world: WorldConfig | None = None) -> SimulatedScan:
    """Place, fabricate, scan. Every random draw comes from ``rng`` in a fixed order. The camera
    poses the robot believes are the planned ones; the true ones differ by ``pose_errors`` (by
    default ``CameraPoseErrors()``: 1 mm / 0.3° hand-eye, 0.5 mm / 0.15° per view, RMS).
    ``distractors``: other objects on the table, (mesh, T_base_object) each. ``world``: the hard
    world's effects (issue #18; default nominal: none, and no extra draws from ``rng``)."""
    world = WorldConfig() if world is None else world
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
    # hard world: the table tilted about the nominal place (all on it tilts with it), the part
    # on an uneven support tilted about its own footprint centre (drawn only when switched on)
    T_base_table = spatial.transform_from(p=[0.0, 0.0, scene.table_z_m])
    if world.table_tilt_deg() > 0:
        T_tilt = tilt_about(np.array([*T_nom[:2, 3], scene.table_z_m]), rng, world.table_tilt_deg())
        T_base_table, T_base_part_true = T_tilt @ T_base_table, T_tilt @ T_base_part_true
        distractors = [(m, T_tilt @ T) for m, T in distractors]
    if world.part_tilt_deg() > 0:
        foot = np.array([*T_base_part_true[:2, 3], scene.table_z_m])
        T_base_part_true = tilt_about(foot, rng, world.part_tilt_deg()) @ T_base_part_true
    rs = RaycastScene()
    table = trimesh.creation.box((2.0, 2.0, 0.05))
    rs.add(table.vertices, table.faces, T_base_table @ spatial.transform_from(p=[0.5, 0.0, -0.025]), "table")
    rs.add(part.mesh.vertices, part.mesh.faces, T_base_part_true, "part")
    for k, (mesh, T) in enumerate(distractors):
        rs.add(mesh.vertices, mesh.faces, T, f"distractor{k}")
    K = Intrinsics.from_fov(camera.width, camera.height, camera.hfov_deg)
    if T_base_cam_planned is None:
        T_base_cam_planned = plan_scan(T_nom, workpiece.mesh.bounds.mean(0), plan)
    # believed = true · E for the shared (hand-eye) and the per-view (robot) error: true = believed · E⁻¹
    E_shared = spatial.invert(pose_errors.hand_eye.draw(rng))  # true = believed · E_shared
    art = world.camera_artifacts()

    def capture(T_planned: list[np.ndarray], g: np.random.Generator) -> tuple[list[View], list[np.ndarray]]:
        views, T_true = [], []
        for T_b in T_planned:
            T_t = T_b @ E_shared @ spatial.invert(pose_errors.per_view.draw(g))
            depth, cos, _ = rs.render(T_t, K)  # the hard world's artifacts around the camera's own noise
            img = captured(depth, cos, K.fx, art, g, lambda z, c=cos: camera.noisy(z, c, K.fx, g), plan.frames_per_view)
            views.append(View(img, K, T_b))
            T_true.append(T_t)
        return views, T_true

    views, T_true = capture(T_base_cam_planned, rng)
    holes_true = [h.transformed(T_base_part_true) for h in part.holes]
    return SimulatedScan(views, T_true, T_base_part_true, T_nom, holes_true, part, E_shared,
                         None if np.allclose(T_base_table[:3, :3], np.eye(3)) else T_base_table, capture)
