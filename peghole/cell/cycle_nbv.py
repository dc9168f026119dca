"""The cycle's views beyond the plain scan, taken with the arm (``take_views``, which the scan
uses too). An ambiguous pose (issue #16) gets one more view, planned where the competing poses
differ most, and the poses are judged on it (``peghole.perception.next_best_view.look_again``);
undecided, the cycle inserts nothing. A part found anywhere gets a close look
(``peghole.perception.close_look``)."""

from __future__ import annotations

import numpy as np

from peghole import spatial
from peghole.cad.workpiece import Workpiece
from peghole.cell.cycle_config import CycleJob
from peghole.errors import RobotError

#: the failure reason of every hole when the pose stays ambiguous
AMBIGUOUS = "ambiguous pose"


def camera_ik(arm, T_base_cam: np.ndarray, T_flange_cam: np.ndarray):
    """The arm's IK solution that puts the camera at ``T_base_cam`` (the flange at T_base_cam ·
    T_flange_cam⁻¹), from where it stands or from home, the posture home (as the scan plans its
    poses)."""
    from peghole.control.motion import ik_any
    from peghole.robots import Q_HOME

    return ik_any(arm.model_free, T_base_cam @ spatial.invert(T_flange_cam), [arm.q, Q_HOME], frame="flange",
                  q_posture=Q_HOME)


def take_views(arm, T_flange_cam: np.ndarray, T_base_cams: list[np.ndarray], settle_s: float, label: str,
               stop_on_contact: bool = False) -> tuple[list, list[int], float]:
    """(views, skipped, capture seconds): the arm moved to each camera pose its IK reaches
    (``camera_ik``), settled, and a view
    captured; ``skipped``: the indices it does not reach. A move that stops (contact) raises, or
    with ``stop_on_contact`` ends the views with those taken so far. The cycle's scan and its close
    look."""
    import time

    views, skipped, capture_s = [], [], 0.0
    for k, T in enumerate(T_base_cams):
        sol = camera_ik(arm, T, T_flange_cam)
        if not sol.converged:
            skipped.append(k)
            continue
        try:
            arm.move(sol.q, f"{label} {k}")
        except RobotError:
            if not stop_on_contact:
                raise
            break
        arm.hold(settle_s)
        t = time.perf_counter()
        views.append(arm.capture(T_flange_cam))
        capture_s += time.perf_counter() - t
    return views, skipped, capture_s


def needs_view(loc, job: CycleJob) -> bool:
    """The localization leaves the pose ambiguous (a distinct pose within its ``min_margin``,
    which the cycle raises to ``next_best_view.min_margin``)."""
    return bool(loc.registration.ambiguous and loc.registration.competitors)


def reachable_views(arm, T_flange_cam: np.ndarray, T_base_cams: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(T_base_cam, q) of the candidates the arm's IK reaches (``camera_ik``) within its joint
    limits."""
    out = []
    for T in T_base_cams:
        sol = camera_ik(arm, T, T_flange_cam)
        if sol.converged and np.all(sol.q >= arm.limits.q_min) and np.all(sol.q <= arm.limits.q_max):
            out.append((T, sol.q))
    return out


def resolve(arm, job: CycleJob, workpiece: Workpiece, loc, T_flange_cam: np.ndarray, pc, say,
            T_base_nominal: np.ndarray) -> tuple[object, dict]:
    """(localization, record): the record is ``next_best_view`` of the cycle's report (chosen
    pose, disagreement, outcome); the localization is decided when the new view, taken with the
    arm from a pose its IK reaches, picks one hypothesis (``next_best_view.look_again``)."""
    from peghole.perception.next_best_view import look_again, view_terms
    from peghole.perception.pipeline import look_elsewhere
    from peghole.sensors.camera import Intrinsics

    def take(T_base_cam: np.ndarray, q: np.ndarray):
        t0 = arm.t
        try:
            arm.move(q, "next-best view")
        except RobotError as e:  # the move stopped (contact): no evidence
            arm.phase("next_best_view", None, t0)
            return f"robot: {e}"
        arm.hold(job.motion.settle_s)
        view = arm.capture(T_flange_cam)
        arm.phase("next_best_view", None, t0)
        return view

    nb = job.next_best_view
    K = Intrinsics.from_fov(job.camera.width, job.camera.height, job.camera.hfov_deg)
    distance, noise = view_terms(nb, job.camera, workpiece, job.scan.distance_m)
    return look_again(loc, workpiece, nb, K, job.scene.table_z_m, distance, pc.localize.distinct_hole_m, pc,
                      lambda Ts: reachable_views(arm, T_flange_cam, Ts), take, noise, say,
                      lambda other: look_elsewhere(other, workpiece, pc, T_base_nominal, job.seed))


def close_look(arm, job: CycleJob, own: tuple, workpiece: Workpiece, loc, T_flange_cam: np.ndarray, pc,
               say) -> tuple[object, dict]:
    """(localization, record): the part found anywhere, scanned again up close along its holes and
    measured there (``peghole.perception.close_look``); ``own``: the job's scan and perception
    settings before the part's were derived. The arm goes to every close-look pose it reaches; a
    move that stops (contact) ends the close look with the views taken so far."""
    from peghole.perception.close_look import close_settings, look_closer

    part, near_scan, near_cfg = close_settings(loc, workpiece, job.camera, job.scene, *own)
    # the stated uncertainty of the cell's camera poses, as the first scan's
    holes = near_cfg.localize.holes.model_copy(update={"pose_sigma_m": pc.localize.holes.pose_sigma_m,
                                                        "pose_sigma_deg": pc.localize.holes.pose_sigma_deg})
    near_cfg = near_cfg.model_copy(update={"localize": near_cfg.localize.model_copy(update={"holes": holes})})
    t0, skipped = arm.t, []

    def capture(T_base_cams: list[np.ndarray]) -> list:
        views, missed, _ = take_views(arm, T_flange_cam, T_base_cams, job.motion.settle_s, "close look pose",
                                      stop_on_contact=True)
        skipped.extend(missed)
        return views

    loc, record = look_closer(loc, part, capture, near_scan, near_cfg, job.scan.distance_m, job.seed,
                              lambda s: say(f"localize: {s}"))
    arm.phase("close_look", None, t0)
    return loc, record | {"skipped": skipped}
