"""The close look: find the part on a wide scan, then measure it on a close one (issue #16).

A part dropped anywhere in a ±25 cm work area is found on a scan that covers the whole area, so
its camera stands farther off than the part's own size would ask for (``part_settings.
scan_distance``): a bracket's holes are then seen at 1.1–1.8 mm per pixel, and their rims are
fitted about as badly as the CAD transfers them (zoo:bracket:0, seeds 1000–1019: 0.94 mm mean
fused against 0.97 mm transferred). An eye-in-hand camera can go closer once it knows where the
part lies. So, once the wide scan has found the part (and not ambiguously):

1. plan the part's own scan (its distance and arc, ``part_settings.derive`` with no placement
   range) centred on the found pose;
2. capture it (the caller's ``capture``: the simulator's or a robot's);
3. localize on those views with the found pose as the prior (its face, a few mm and a few
   degrees around it) and measure the holes there;
4. keep it only when it agrees with the wide scan's pose (``close_look_max_move_m``,
   ``close_look_max_turn_deg``); the wide scan's verdict (found, ambiguous, margin, face) stands.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from peghole import spatial
from peghole.cad.resting import stable_poses
from peghole.cad.workpiece import Workpiece
from peghole.config import CameraConfig, PerceptionConfig, ScanPlanConfig, SceneConfig
from peghole.errors import PegholeError
from peghole.perception.localize import transfer_holes
from peghole.perception.pipeline import LocalizationResult, localize, measure_holes
from peghole.perception.scan_plan import plan_scan
from peghole.sensors.camera import View

#: the prior's window around the found pose: the wide scan's pose is within a few mm and degrees
PRIOR_OFFSET_M = 0.01
PRIOR_TURN_DEG = 0.0  # + LocalizeConfig.pose_margin_deg (10): yaw hypotheses at -10, 0, +10 deg
#: the steepest look from the vertical an eye-in-hand camera is sent to over the table (estimate)
MAX_LOOK_TILT_DEG = 50.0


def close_distance(workpiece: Workpiece, camera: CameraConfig, scan: ScanPlanConfig) -> float:
    """The close look's camera distance (m): where the smallest hole's radius spans
    ``close_look_radius_px`` pixels, but far enough for the part (plus 2 cm) to fill no more
    than the image's height, and not nearer than ``close_look_min_distance_m``."""
    focal_px = 0.5 * camera.width / np.tan(np.radians(0.5 * camera.hfov_deg))
    vfov_half = np.arctan(np.tan(np.radians(0.5 * camera.hfov_deg)) * camera.height / camera.width)
    r_min = 0.5 * min(h.min_width for h in workpiece.holes)
    d_resolve = r_min * focal_px / scan.close_look_radius_px
    d_fit = (0.5 * float(np.max(workpiece.mesh.extents)) + 0.02) / np.tan(vfov_half)
    return float(max(d_resolve, d_fit, scan.close_look_min_distance_m))


def wanted(first: LocalizationResult, near_scan: ScanPlanConfig, first_distance_m: float) -> str | None:
    """Why no close look is taken, or None when one is (``near_scan``: the close look's plan)."""
    reg, scan, near_m = first.registration, near_scan, near_scan.distance_m
    if scan.close_look == "off":
        return "close look off"
    if not reg.pose_found or reg.ambiguous:
        return "the wide scan's pose is not decided"
    if first_distance_m < scan.close_look_ratio * near_m:
        return f"the scan at {first_distance_m:.2f} m is already near the close look's {near_m:.2f} m"
    return None


def rested(workpiece: Workpiece, T_base_part: np.ndarray, face: str, tol_deg: float = 5.0) -> Workpiece:
    """``workpiece`` with its own resting face the one it was found on (the prior's model is the
    side that faces up as it lies: peghole.perception.localize.model_cloud): the nearest stable
    pose's face within ``tol_deg`` of the found pose's down direction, else that direction."""
    if face == "nominal":
        return workpiece
    down = T_base_part[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    best = min(stable_poses(workpiece.mesh), key=lambda p: spatial.angle_between(p.normal, down))
    snap = spatial.angle_between(best.normal, down) < np.radians(tol_deg)
    return dataclasses.replace(workpiece, rest_normal=np.asarray(best.normal, float) if snap else down)


def look_direction(workpiece: Workpiece, T_base_part: np.ndarray) -> np.ndarray:
    """The direction (base frame, unit) the close look views the holes from: the mean of the axes
    their rims are measured along (a through hole that opens towards the table: its far end's,
    ``pipeline.measure_holes``), up when no rim faces up."""
    from peghole.cad.resting import opens_towards_table

    axes = []
    for h in workpiece.holes:
        a = T_base_part[:3, :3] @ h.axis
        if opens_towards_table(a):
            a = -a if h.through else None
        if a is not None and not opens_towards_table(a):
            axes.append(a)
    d = np.mean(axes, axis=0) if axes else np.array([0.0, 0.0, 1.0])
    return d / np.linalg.norm(d)


def close_plan(workpiece: Workpiece, T_base_part: np.ndarray, scan: ScanPlanConfig) -> list[np.ndarray]:
    """T_base_cam of the close look's scan plan, centred on the part's found pose, its arc's
    middle along ``look_direction`` (within ``MAX_LOOK_TILT_DEG`` of vertical; the configured
    elevation and the part's yaw when the holes face up within 90 - elevation)."""
    d = look_direction(workpiece, T_base_part)
    tilt = float(np.degrees(np.arccos(np.clip(d[2], -1.0, 1.0))))
    if tilt <= 90.0 - scan.elevation_deg:
        return plan_scan(T_base_part, workpiece.mesh.bounds.mean(0), scan)
    # plan_scan tilts the arc towards -y of the yaw it reads off the pose: the yaw that puts it along d
    c = spatial.apply(T_base_part, workpiece.mesh.bounds.mean(0)[None])[0]
    yaw = float(np.arctan2(d[0], -d[1]))
    T_aim = spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, yaw]), c)
    aimed = scan.model_copy(update={"elevation_deg": 90.0 - min(tilt, MAX_LOOK_TILT_DEG)})
    return plan_scan(T_aim, np.zeros(3), aimed)


def near_settings(workpiece: Workpiece, camera: CameraConfig, scene: SceneConfig, scan: ScanPlanConfig,
                  perception: PerceptionConfig, distance_m: float) -> tuple[ScanPlanConfig, PerceptionConfig]:
    """The close look's scan plan and perception settings: derived from the part
    (``part_settings.derive``, no placement range) for a scan at ``distance_m``; around a known
    pose (the prior on, its face, a window of ``PRIOR_OFFSET_M`` and the yaw hypotheses -10, 0,
    +10 deg); the stricter rim criteria of a close scan when it is one. A value the user set wins."""
    from peghole.perception.part_settings import CLOSE_SCAN_M, CLOSE_SCAN_RIM, _derive, arc_for, derive

    near = scan.model_copy(update={"distance_m": round(distance_m, 4), "arc_deg": arc_for(distance_m)})
    near_scan, cfg, _ = derive(workpiece, camera, scene.model_copy(update={"max_offset_m": 0.0}), near, perception)
    holes = _derive(cfg.localize.holes, CLOSE_SCAN_RIM) if distance_m < CLOSE_SCAN_M else cfg.localize.holes
    lc = cfg.localize.model_copy(update={
        "placement_prior": "nominal", "rest_faces": "nominal", "max_offset_m": PRIOR_OFFSET_M,
        "max_tilt_deg": PRIOR_TURN_DEG, "holes": holes})
    return near_scan, cfg.model_copy(update={"localize": lc})


def close_settings(first: LocalizationResult, workpiece: Workpiece, camera: CameraConfig, scene: SceneConfig,
                   scan: ScanPlanConfig,
                   perception: PerceptionConfig) -> tuple[Workpiece, ScanPlanConfig, PerceptionConfig]:
    """(the part as it was found to lie, the close look's scan plan and perception settings) from
    the job's own ``scan`` and ``perception`` (before ``part_settings.derive``)."""
    part = rested(workpiece, first.T_base_part, first.registration.face)
    return (part, *near_settings(part, camera, scene, scan, perception, close_distance(part, camera, scan)))


def look_closer(first: LocalizationResult, part: Workpiece, capture: Callable[[list[np.ndarray]], list[View]],
                near_scan: ScanPlanConfig, near_cfg: PerceptionConfig, first_distance_m: float, seed: int = 0,
                progress: Callable[[str], None] | None = None) -> tuple[LocalizationResult, dict]:
    """(the result to keep, a report of the close look). ``part``, ``near_scan``, ``near_cfg``:
    from ``close_settings``; ``first_distance_m``: the first scan's distance; ``capture``: the
    views at the planned T_base_cam list (those it reaches)."""
    say = progress or (lambda s: None)
    report = {"taken": False, "distance_m": round(near_scan.distance_m, 4)}
    why = wanted(first, near_scan, first_distance_m)
    if why is not None:
        return first, report | {"reason": why}
    t0 = time.perf_counter()
    say("close look")
    reg = first.registration
    # 1-2. The part's own scan, centred on where it was found, captured.
    views = capture(close_plan(part, reg.T_base_part, near_scan))
    # 3. Localized around the found pose, the holes measured up close.
    try:
        near = localize(views, part, reg.T_base_part, first.reconstruction.table_z, near_cfg, seed)
    except PegholeError as e:  # nothing better seen up close: the wide scan's result stands
        return first, report | {"views": len(views), "reason": f"not localized up close: {e}",
                                "seconds": round(time.perf_counter() - t0, 3)}
    # 4. Kept only when it agrees with the wide scan's pose.
    dt, dr = spatial.pose_error(near.T_base_part, reg.T_base_part)
    report |= {"views": len(views), "moved_mm": round(dt * 1e3, 3), "turned_deg": round(float(np.degrees(dr)), 3),
               "seconds": round(time.perf_counter() - t0, 3)}
    timings = dict(first.timings_s) | {"close_look": time.perf_counter() - t0}
    timings["total"] = first.timings_s["total"] + timings["close_look"]
    if dt > near_scan.close_look_max_move_m or np.degrees(dr) > near_scan.close_look_max_turn_deg:
        # the close registration slid (a long part seen end-on: its length is poorly constrained up close);
        # the wide scan's pose is kept, and its holes are measured on the close views, which the
        # reconstruction aligned among themselves without the CAD
        holes = measure_holes(transfer_holes(part.holes, reg.T_base_part), near.reconstruction, near.views, near_cfg,
                              reg.rmse, reg.fitness)
        kept = dataclasses.replace(reg, method=f"{reg.method}+close_look_holes")
        return dataclasses.replace(near, holes=holes, registration=kept, timings_s=timings), report | {
            "taken": True, "pose_kept": "wide", "reason": f"its pose is {dt * 1e3:.1f} mm / {np.degrees(dr):.1f} deg "
                                                          "from the wide scan's: the wide scan's pose kept, the holes "
                                                          "measured up close"}
    # The wide scan decided which pose it is (found, margin, face, rivals); the close one measures it.
    kept = dataclasses.replace(reg, T_base_part=near.T_base_part, fitness=near.registration.fitness,
                               rmse=near.registration.rmse, method=f"{reg.method}+close_look")
    return dataclasses.replace(near, registration=kept, timings_s=timings), report | {"taken": True}
