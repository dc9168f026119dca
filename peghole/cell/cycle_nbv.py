"""The cycle's answer to an ambiguous pose (issue #16): one more view, planned where the competing
poses differ most, taken with the arm, and the poses judged on it
(peghole.perception.next_best_view). Undecided, the cycle inserts nothing."""

from __future__ import annotations

import numpy as np

from peghole import spatial
from peghole.cad.workpiece import Workpiece
from peghole.cell.cycle_config import CycleJob
from peghole.cell.report import json_number
from peghole.errors import RobotError

#: the failure reason of every hole when the pose stays ambiguous
AMBIGUOUS = "ambiguous pose"


def needs_view(loc, job: CycleJob) -> bool:
    """The localization leaves the pose ambiguous (a distinct pose within its ``min_margin``,
    which the cycle raises to ``next_best_view.min_margin``)."""
    return bool(loc.registration.ambiguous and loc.registration.competitors)


def distinct(T_base_parts: list[np.ndarray], workpiece: Workpiece, limit: int, distinct_m: float) -> list[np.ndarray]:
    """The poses ``next_best_view.distinct_poses`` keeps, in order."""
    from peghole.perception.next_best_view import distinct_poses

    return [np.asarray(T_base_parts[i], float) for i in distinct_poses(T_base_parts, workpiece, limit, distinct_m)]


def view_distance(workpiece: Workpiece, job: CycleJob) -> float:
    """Camera to part centre for the extra view: the part's largest side across the vertical
    field of view (close: the telling feature gets pixels), but its near end 5 cm beyond the
    sensor's near range (a D435 returns nothing closer than 0.2 m), and no farther than the scan."""
    cam = job.camera
    vfov_half = np.arctan(np.tan(np.radians(0.5 * cam.hfov_deg)) * cam.height / cam.width)
    extent = float(np.max(workpiece.mesh.extents))
    near = (cam.depth_noise().min_range_m if cam.tof is None else 0.2) + 0.5 * extent + 0.05
    return float(min(max(extent / np.tan(vfov_half), near), max(job.scan.distance_m, near)))


def reachable_views(arm, T_flange_cam: np.ndarray, T_base_cams: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(T_base_cam, q) of the candidates the arm's IK reaches (the flange at T_base_cam ·
    T_flange_cam⁻¹, from where it stands or from home, as the scan plans its poses)."""
    from peghole.control.motion import ik_any
    from peghole.robots import Q_HOME

    out = []
    for T in T_base_cams:
        sol = ik_any(arm.model_free, T @ spatial.invert(T_flange_cam), [arm.q, Q_HOME], frame="flange",
                     q_posture=Q_HOME)
        if sol.converged and np.all(sol.q >= arm.limits.q_min) and np.all(sol.q <= arm.limits.q_max):
            out.append((T, sol.q))
    return out


def resolve(arm, job: CycleJob, workpiece: Workpiece, loc, T_flange_cam: np.ndarray, pc, say) -> tuple[object, dict]:
    """(localization, record): the record is ``next_best_view`` of the cycle's report (chosen
    pose, disagreement, outcome); the localization is decided (``settle_pose``) when the new view
    picks one hypothesis, else returned as it was (``outcome`` says why)."""
    from peghole.perception.next_best_view import choose_view, judge, refit
    from peghole.perception.pipeline import settle_pose
    from peghole.perception.scan_plan import candidate_views
    from peghole.sensors.camera import Intrinsics

    nb = job.next_best_view
    K = Intrinsics.from_fov(job.camera.width, job.camera.height, job.camera.hfov_deg)
    # every competitor refitted like the winner (the whole surface on the scan), so they differ in
    # what they show, not in how well they were fitted; those that converge onto one are one
    scan = np.asarray(loc.reconstruction.cloud.points)
    raw = [loc.T_base_part] + [np.asarray(c["T_base_part"], float) for c in loc.registration.competitors]
    hyps = distinct(refit(raw[: 2 * nb.max_hypotheses], scan, workpiece.mesh), workpiece, nb.max_hypotheses,
                    pc.localize.distinct_hole_m)
    c_part = workpiece.mesh.bounds.mean(0)  # the rings are centred between the hypotheses' part centres
    centre = np.mean([spatial.apply(T, c_part[None])[0] for T in hyps], axis=0)
    record = {"hypotheses": len(hyps), "competitors": len(loc.registration.competitors),
              "margin": json_number(loc.registration.margin, 4), "T_base_part": [np.round(T, 6).tolist() for T in hyps]}
    if len(hyps) == 1:  # no view needed: the refit takes every competitor onto the winner
        return (settle_pose(loc, workpiece, hyps[0], pc, f"{loc.registration.method}+refit", refine=False),
                record | {"winner": 0, "outcome": "decided: the competing poses converge onto the first when "
                                                  "refitted"})
    cands = candidate_views(centre, nb.distance_m or view_distance(workpiece, job), nb.elevations_deg, nb.n_azimuth)
    reach = reachable_views(arm, T_flange_cam, cands)
    record["candidates"], record["reachable"] = len(cands), len(reach)
    if not reach:
        return loc, record | {"outcome": "undecided: no candidate view is reachable"}
    noise = job.camera.depth_noise() if job.camera.tof is None else None
    choice = choose_view(hyps, workpiece.mesh, [T for T, _ in reach], K, job.scene.table_z_m, nb.k_sigma, nb.floor_m,
                         noise)
    T_cam, q = reach[choice.index]
    record |= {"T_base_cam": np.round(T_cam, 6).tolist(), "disagreement_px": choice.score,
               "disagreement_share": round(choice.share, 4)}
    if choice.score < nb.min_pixels:
        return loc, record | {"outcome": f"undecided: the best reachable view tells the poses apart on only "
                                         f"{choice.score} pixels (need {nb.min_pixels})"}
    say("next-best view")
    t0 = arm.t
    try:
        arm.move(q, "next-best view")
    except RobotError as e:  # the move stopped (contact): no evidence, nothing decided
        arm.phase("next_best_view", None, t0)
        return loc, record | {"outcome": f"undecided: robot: {e}"}
    arm.hold(job.motion.settle_s)
    view = arm.capture(T_flange_cam)
    arm.phase("next_best_view", None, t0)
    # every hypothesis refitted to the scan and the new view (the whole surface), then judged
    hyps = distinct(refit(hyps, np.vstack([scan, view_points(view, centre, workpiece, job.scene.table_z_m)]),
                          workpiece.mesh), workpiece, nb.max_hypotheses, pc.localize.distinct_hole_m)
    record["T_base_part"] = [np.round(T, 6).tolist() for T in hyps]
    if len(hyps) == 1:  # with the new view's points the rivals converge onto one pose
        return (settle_pose(loc, workpiece, hyps[0], pc, f"{loc.registration.method}+next_best_view", refine=False),
                record | {"winner": 0, "outcome": "decided: refitted with the new view, the poses converge onto one"})
    verdict = judge(view.depth, hyps, workpiece.mesh, view.T_base_cam, K, job.scene.table_z_m, nb.k_sigma, nb.floor_m,
                    nb.min_pixels, nb.min_lead, noise)
    record |= {"agreement": [round(a, 4) for a in verdict.agreement], "telling_px": verdict.pixels}
    if verdict.winner is None:
        return loc, record | {"outcome": f"undecided: {verdict.reason}"}
    decided = settle_pose(loc, workpiece, hyps[verdict.winner], pc, f"{loc.registration.method}+next_best_view",
                          refine=False)
    kept = "the first pose kept" if verdict.winner == 0 else f"competitor {verdict.winner} chosen"
    return decided, record | {"winner": verdict.winner, "outcome": f"decided: {kept} ({verdict.reason})"}


def view_points(view, centre: np.ndarray, workpiece: Workpiece, table_z: float) -> np.ndarray:
    """The new view's points (base frame) within the part's bounding sphere (+1 cm) around
    ``centre`` and 3 mm above the table."""
    from peghole.sensors.camera import points_from_depth

    P = spatial.apply(view.T_base_cam, points_from_depth(view.depth, view.K)[0])
    r = 0.5 * float(np.linalg.norm(workpiece.mesh.extents)) + 0.01
    return P[(np.linalg.norm(P - centre, axis=1) < r) & (P[:, 2] > table_z + 0.003)]


def close_look(arm, job: CycleJob, own: tuple, workpiece: Workpiece, loc, T_flange_cam: np.ndarray, pc,
               say) -> tuple[object, dict]:
    """(localization, record): the part found anywhere, scanned again up close along its holes and
    measured there (``peghole.perception.close_look``); ``own``: the job's scan and perception
    settings before the part's were derived. The arm goes to every close-look pose it reaches; a
    move that stops (contact) ends the close look with the views taken so far."""
    from peghole.control.motion import ik_any
    from peghole.perception.close_look import close_settings, look_closer
    from peghole.robots import Q_HOME

    part, near_scan, near_cfg = close_settings(loc, workpiece, job.camera, job.scene, *own)
    # the stated uncertainty of the cell's camera poses, as the first scan's
    holes = near_cfg.localize.holes.model_copy(update={"pose_sigma_m": pc.localize.holes.pose_sigma_m,
                                                        "pose_sigma_deg": pc.localize.holes.pose_sigma_deg})
    near_cfg = near_cfg.model_copy(update={"localize": near_cfg.localize.model_copy(update={"holes": holes})})
    t0, skipped = arm.t, []

    def capture(T_base_cams: list[np.ndarray]) -> list:
        views = []
        for k, T in enumerate(T_base_cams):
            sol = ik_any(arm.model_free, T @ spatial.invert(T_flange_cam), [arm.q, Q_HOME], frame="flange",
                         q_posture=Q_HOME)
            if not sol.converged:
                skipped.append(k)
                continue
            try:
                arm.move(sol.q, f"close look pose {k}")
            except RobotError:
                break
            arm.hold(job.motion.settle_s)
            views.append(arm.capture(T_flange_cam))
        return views

    loc, record = look_closer(loc, part, capture, near_scan, near_cfg, job.scan.distance_m, job.seed,
                              lambda s: say(f"localize: {s}"))
    arm.phase("close_look", None, t0)
    return loc, record | {"skipped": skipped}
