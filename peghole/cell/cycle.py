"""The whole assembly cycle (seed 000 Fig. 1–2) in the simulated FR3 cell — ``peghole run``.

1. The part lands at a random pose (±15 cm, ±20°) and is fabricated with its holes off the CAD.
2. Scan: the arm moves the eye-in-hand camera through the scan plan (joint-space minimum-jerk
   moves within the FR3's velocity and acceleration limits, streamed to the 1 kHz joint
   interface) and captures at each pose. The depth image is ray cast from the *true* camera
   (the simulated flange and the true mount); the pose handed to perception is the one the cell
   believes: forward kinematics of the *measured* joints and the *believed* hand-eye transform.
3. Perception localizes every hole (``peghole.perception.pipeline.localize``). A part dropped
   anywhere (``scene.placement: anywhere``) is found on that scan without a prior; rival poses
   get one more view (``cycle_nbv.resolve``), and a decided pose a close look: the arm scans it
   again from where its smallest hole is resolved, along its holes, and they are measured there
   (``cycle_nbv.close_look``, ``peghole.perception.close_look``).
4. Per hole: pick its peg from the rack (pre-grasp, down, close, up — the grasp keeps the play
   the peg had in its slot, see ``RackConfig``), move above the estimated hole, and run the
   insertion skill (approach, contact, search, insert, release, retract). A hole that is not
   localized, not reachable or not inserted is recorded with its reason and the cycle goes on.
5. Return home.

The workcell is rebuilt for each peg (MuJoCo compiles the new peg in ~0.1 s) and the arm's state
and clock carry over, so robot time adds up over the whole cycle. Every draw comes from the
job's seed through independent streams.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from peghole import spatial
from peghole.cad import load_workpiece
from peghole.cad.workpiece import Hole, Workpiece
from peghole.cell import heap
from peghole.cell.cycle_config import CycleJob, HandEyeBelief
from peghole.cell.cycle_nbv import AMBIGUOUS, close_look, needs_view, resolve, take_views
from peghole.cell.report import json_number
from peghole.control.motion import ik, ik_any, joint_margin_rad
from peghole.control.search import yaw_match
from peghole.errors import CalibrationError, PegholeError, RobotError

#: independent random streams of one cycle, by purpose
_STREAMS = ("placement", "fabrication", "hand_eye", "camera", "cell", "grasp", "friction", "tilt", "kinematics", "tare")


@dataclass
class HoleOutcome:
    name: str
    localized: bool
    inserted: bool = False
    error_mm: float = float("nan")  # 3D distance of the estimated entry centre from the true one
    plane_error_mm: float = float("nan")  # its part in the hole's entry plane
    axis_error_deg: float = float("nan")
    yaw_error_deg: float = float("nan")  # a square/rect/keyed hole: its yaw about the axis, within the symmetry
    sigma_mm: float = float("nan")  # the estimate's stated uncertainty, per axis in the entry plane
    source: str = ""  # rim (measured) / cad (transferred) / not_covered
    search_s: float = float("nan")
    depth_mm: float = float("nan")  # true depth at release
    peak_force_n: float = float("nan")  # estimated (observer)
    peak_true_force_n: float = float("nan")
    grasp_offset_mm: float = float("nan")
    grasp_tilt_deg: float = float("nan")
    # the true peg tip's distance from the true hole axis at the standoff, as the guarded descent began:
    # what the search had to make up (localization, hand-eye, the arm's kinematics, the grasp together)
    arrival_mm: float = float("nan")
    hand_overlap_mm3: float = float("nan")  # the most of the part inside the hand at a sampled true pose in contact
    failure_reason: str | None = None
    center_m: list[float] | None = None  # the estimated entry centre, base frame
    axis: list[float] | None = None  # the estimated axis
    true_center_m: list[float] | None = None  # simulation: the true entry centre (base frame), for signed errors
    true_axis: list[float] | None = None  # simulation: the true axis
    timeline: list[dict] = field(default_factory=list)  # the skill's phases, robot time (s)
    traces: dict = field(default_factory=dict, repr=False)


@dataclass
class CycleResult:
    job: CycleJob
    workpiece: Workpiece  # the CAD
    part_true: Workpiece  # as fabricated (part frame)
    T_base_part_true: np.ndarray
    T_base_part_estimated: np.ndarray | None
    holes: list[HoleOutcome]
    timeline: list[dict]  # {phase, hole, t_start_s, t_end_s} in robot time, the whole cycle
    robot_s: dict[str, float]  # robot time per phase
    compute_s: dict[str, float]  # wall time per stage (perception stages, simulation)
    localization: object | None = None  # peghole.perception.pipeline.LocalizationResult
    views: list = field(default_factory=list)
    draws: dict = field(default_factory=dict)
    next_best_view: dict | None = None  # the extra view: chosen pose, disagreement, outcome (cycle_nbv.resolve)
    pose: dict | None = None  # pose_found, ambiguous, margin, method of the localization the cycle acted on
    close_look: dict | None = None  # the part found anywhere, measured up close (cycle_nbv.close_look); None: not

    @property
    def robot_total_s(self) -> float:
        """Robot time of the assembly cycle (a hand-eye calibration run before it not counted)."""
        return float(sum(r["t_end_s"] - r["t_start_s"] for r in self.timeline if r["phase"] != "calibration"))

    def metrics(self) -> dict:
        """metrics.json: ``holes`` and ``timings_s`` (robot and compute, per phase)."""
        def num(x):
            return json_number(x, 4)

        first = next((h for h in self.holes if h.inserted), None)
        t_first = None
        if first is not None:
            t_cal = sum(r["t_end_s"] - r["t_start_s"] for r in self.timeline if r["phase"] == "calibration")
            t_first = max(r["t_end_s"] for r in self.timeline if r["hole"] == first.name) - t_cal
        return {
            "workpiece": self.workpiece.name, "seed": self.job.seed,
            "inserted": sum(h.inserted for h in self.holes), "holes_total": len(self.holes),
            "holes": [{"name": h.name, "inserted": h.inserted, "localized": h.localized,
                       "error_mm": num(h.error_mm), "plane_error_mm": num(h.plane_error_mm),
                       "axis_error_deg": num(h.axis_error_deg), "yaw_error_deg": num(h.yaw_error_deg),
                       "sigma_mm": num(h.sigma_mm), "source": h.source,
                       "search_s": num(h.search_s), "depth_mm": num(h.depth_mm),
                       "peak_force_n": num(h.peak_force_n), "peak_true_force_n": num(h.peak_true_force_n),
                       "grasp_offset_mm": num(h.grasp_offset_mm), "grasp_tilt_deg": num(h.grasp_tilt_deg),
                       "arrival_mm": num(h.arrival_mm),
                       "hand_overlap_mm3": num(h.hand_overlap_mm3), "failure_reason": h.failure_reason,
                       "center_m": h.center_m, "axis": h.axis,
                       "true_center_m": h.true_center_m, "true_axis": h.true_axis}
                      for h in self.holes],
            "timings_s": {"robot": {k: round(v, 3) for k, v in self.robot_s.items()},
                          "robot_total": round(self.robot_total_s, 3),
                          "robot_to_first_peg": None if t_first is None else round(t_first, 3),
                          "compute": {k: round(v, 3) for k, v in self.compute_s.items()}},
            "draws": self.draws,
            "pose": self.pose,
            "next_best_view": self.next_best_view,
            "close_look": self.close_look,
        }


def _draw_streams(seed: int) -> dict[str, np.random.Generator]:
    seqs = np.random.SeedSequence(seed).spawn(len(_STREAMS))
    return {name: np.random.default_rng(s) for name, s in zip(_STREAMS, seqs)}


def true_hand_eye(T_flange_cam_nominal: np.ndarray, he_cfg: HandEyeBelief, rng: np.random.Generator) -> np.ndarray:
    """T_flange_cam of the simulated camera: the nominal CAD mount, off by ``mount_error`` when the
    cell calibrates (a real mount never sits where the drawing says)."""
    if he_cfg.mode != "calibrate":
        return T_flange_cam_nominal.copy()
    from peghole.calibration.sim import offset_pose

    return offset_pose(T_flange_cam_nominal, rng, he_cfg.mount_error_m, np.radians(he_cfg.mount_error_deg))


def believed_hand_eye(T_flange_cam_true: np.ndarray, he_cfg: HandEyeBelief, rng: np.random.Generator,
                      drive=None) -> tuple[np.ndarray, dict, tuple | None]:
    """T_flange_cam the cell believes, what the calibration reported, and the simulated session
    ((``HandEyeReport``, ``SimHandEyeData``), None unless calibrated here): from the calibration
    file, from a simulated calibration run, or the truth off by the configured error (exact
    magnitudes, random directions)."""
    if he_cfg.mode == "file":
        from peghole.calibration.io import load_calibration
        from peghole.errors import ConfigError

        if not he_cfg.calibration_file:
            raise ConfigError("hand_eye.mode: file needs hand_eye.calibration_file")
        return np.asarray(load_calibration(he_cfg.calibration_file).T_flange_cam, float), {"source": "file"}, None
    if he_cfg.mode == "calibrate":
        from peghole.calibration.poses import PosePlanConfig
        from peghole.calibration.sim import SimCalibrationConfig, calibrate_in_sim

        cfg = SimCalibrationConfig(mount="in-hand", poses=PosePlanConfig(n_poses=he_cfg.stations))
        rep, data, truth = calibrate_in_sim(cfg, rng, T_mount_true=T_flange_cam_true, drive=drive)
        return np.asarray(rep.result.X, float), {
            "source": "calibrate", "method": rep.method, "E_mm": round(float(rep.E_m * 1e3), 4),
            "removed": list(rep.removed),
            "translation_error_mm": round(truth["translation_error_mm"], 4),
            "rotation_error_deg": round(truth["rotation_error_deg"], 4)}, (rep, data)
    return T_flange_cam_true @ he_cfg.error.draw(rng), {"source": "assumed"}, None


def calibrate_arm_geometry(session: tuple, he_cfg: HandEyeBelief, true_kinematics=None):
    """The arm's joint zeros and link offsets with the hand-eye, on the session's board images
    (``calibration.arm_kinematics``): (its ArmKinematics, T_flange_cam refined with it, what to
    report; in simulation with the flange error against ``true_kinematics`` before and after)."""
    from peghole.calibration.arm_kinematics import calibrate_kinematics

    rep, data = session
    names = list(rep.kept_names or rep.names)
    S = {s.name: s for s in data.samples}
    fit = calibrate_kinematics(rep.result.X, rep.result.Y, np.array([S[n].q_measured for n in names]),
                               [rep.detections[n].image_points for n in names],
                               [rep.detections[n].object_points for n in names], rep.K, rep.dist,
                               joint_sigma_deg=he_cfg.kinematics_prior.joint_offset_deg,
                               link_sigma_m=he_cfg.kinematics_prior.link_offset_m, mount=rep.mount)
    info = fit.summary()
    if true_kinematics is not None:  # simulation: the flange over the cycle's 50 fixed configurations
        from peghole.robots.kinematic_errors import ArmKinematics, flange_error_rms, unseen_base_motion

        for key, kin in (("flange_error_rms_mm_nominal", ArmKinematics.nominal()), ("flange_error_rms_mm", fit.kinematics)):
            info[key] = round(flange_error_rms(true_kinematics, kin)[0], 4)
        info["true_joint_offset_deg"] = np.round(np.degrees(true_kinematics.joint_ref), 4).tolist()
        # what one board cannot see: joint 1's zero and link 1's offset move board and arm together,
        # so true T_base_flange = G T_base_flange believed (G about joint 1's axis; the rest calibrated)
        info["T_true_believed_unseen"] = np.round(unseen_base_motion(true_kinematics, fit.kinematics), 9).tolist()
    return fit.kinematics, fit.X, info


def measure_tare(arm, session: tuple, rng: np.random.Generator) -> tuple[float, dict]:
    """The depth camera's tare on the hand-eye session's board (``calibration.tare``): at every
    station the arm's depth frame of the board, the board's pose from PnP on its image; returns
    the disparity offset to take out (px) and what to report of it, with the simulated truth."""
    from peghole.calibration.tare import tare_from_board
    from peghole.sensors.artifacts import bias_offset_px

    rep, data = session
    samples = {s.name: s for s in data.samples}
    depths, poses, K = [], [], None
    for name, T_cam_board in zip(rep.names, rep.T_cam_target):
        s = samples[name]
        z, K = arm.board_depth(spatial.invert(s.T_base_cam_true) @ s.T_base_target_true, rng)
        depths.append(z)
        poses.append(T_cam_board)
    art = arm.job.world.camera_artifacts()
    tare = tare_from_board(depths, poses, K, data.cfg.target.size_m, art.baseline_m)
    true_px = bias_offset_px(art.bias_at_1m_m, K.fx, art.baseline_m) if art.depth_bias else 0.0
    return tare.offset_px, {
        "offset_px": round(tare.offset_px, 5), "std_px": round(tare.spread_px, 5), "views": len(tare.per_view_px),
        "depth_mm_at_0.5m": round(tare.depth_offset_m(0.5, K.fx, art.baseline_m) * 1e3, 4),
        "true_offset_px": round(true_px, 5)}


def _tool_pose_along(center: np.ndarray, axis: np.ndarray, height: float, R_hint: np.ndarray) -> np.ndarray:
    """Tool pose ``height`` above ``center`` along ``axis`` (out of the material), z into it,
    x as close to ``R_hint``'s x as the axis allows."""
    z = -axis / np.linalg.norm(axis)
    x = R_hint[:, 0] - (R_hint[:, 0] @ z) * z
    x /= np.linalg.norm(x)
    return spatial.transform_from(np.column_stack([x, np.cross(z, x), z]), center + height * axis)


def _tool_for_hand(hand_x: np.ndarray, axis: np.ndarray, R_down: np.ndarray, T_flange_tool: np.ndarray) -> np.ndarray:
    """The tool's orientation (base frame, z into the hole along -``axis``) that puts the hand's x
    (its TCP frame's) along ``hand_x``, of the two ways round the one nearer ``R_down``."""
    from peghole.robots.fr3 import T_FLANGE_HAND_TCP

    z = -axis / np.linalg.norm(axis)
    R_tcp_tool = (spatial.invert(T_FLANGE_HAND_TCP) @ T_flange_tool)[:3, :3]
    best = None
    for sign in (1.0, -1.0):
        hx = sign * (hand_x - (hand_x @ z) * z)
        hx /= np.linalg.norm(hx)
        R_tool = np.column_stack([hx, np.cross(z, hx), z]) @ R_tcp_tool
        if best is None or R_tool[:, 0] @ R_down[:, 0] > best[:, 0] @ R_down[:, 0]:
            best = R_tool
    return best


def run_cycle(job: CycleJob, progress: Callable[[str], None] | None = None, hardware=None) -> CycleResult:
    """One cycle (module doc). ``hardware``: ``(robot, camera)`` of a real cell (``peghole.hardware``)
    instead of the simulated one. Raises ``PegholeError`` only when the cycle cannot start (bad
    part, scan impossible); per-hole failures are outcomes. BLAS runs on one thread throughout, as
    in a campaign worker: the cycle's products are small, and once OpenBLAS's pool has started its
    idle thread spins beside the 1 kHz loops (``perception.blas``)."""
    from peghole.perception.blas import one_blas_thread

    with one_blas_thread("cell"):
        return _run_cycle(job, progress, hardware)


def _run_cycle(job: CycleJob, progress: Callable[[str], None] | None, hardware) -> CycleResult:
    from peghole.cad.resting import footprint_radius, own_rest
    from peghole.cell.cycle_arms import HardwareArm, SimArm
    from peghole.perception.pipeline import localize
    from peghole.perception.scan_plan import plan_scan
    from peghole.robots import Q_HOME
    from peghole.sim.randomize import anywhere_placement, fabricate, random_distractors, random_placement, yaw_on_table
    from peghole.sim.scan import nominal_pose

    say = progress or (lambda s: None)
    wall0 = time.perf_counter()
    compute: dict[str, float] = {}
    rng = _draw_streams(job.seed)
    from peghole.cad.resting import on_face, opens_towards_table

    workpiece = on_face(load_workpiece(job.scene.workpiece), job.scene.resting_face)  # on its own face or the scene's
    from peghole.perception.part_settings import derive

    # the scan and perception settings still at their defaults, derived from the part
    own = (job.scan, job.perception)  # the close look derives its own from these
    scan_cfg, perception_cfg, _ = derive(workpiece, job.camera, job.scene, job.scan, job.perception)
    job = job.model_copy(update={"scan": scan_cfg, "perception": perception_cfg})
    if hardware is None:  # the hard world's contact (sharp peg, friction range, clearance), when switched on
        from peghole.cell.cycle_world import contact_job

        job = contact_job(job)
    sc = job.scene
    T_nom, T_rest = nominal_pose(workpiece, sc), own_rest(workpiece)
    t = time.perf_counter()
    if hardware is None:  # the simulated cell: the part lands and is made at random
        if sc.placement == "anywhere":  # dropped anywhere in the work area at any yaw: no pose prior
            T_true = anywhere_placement(workpiece, T_nom, rng["placement"], sc.max_offset_m, sc.table_z_m)
        else:
            T_true = random_placement(workpiece, T_nom, rng["placement"], sc.max_offset_m, np.radians(sc.max_yaw_deg),
                                      sc.table_z_m)
        others = []  # other objects on the table, drawn only when asked (the camera sees them)
        if sc.distractors:
            others = random_distractors(rng["placement"], sc.distractors, T_nom, sc.max_offset_m, T_true,
                                        footprint_radius(workpiece, T_true), sc.table_z_m)
        part = fabricate(workpiece, rng["fabrication"], sc.fabrication_m)
        from peghole.cell.cycle_world import arm_kinematics, tilted_placement

        # the hard world: the table and the part tilted, an uncalibrated arm (each drawn only when on)
        T_true, T_table, others, world_draws = tilted_placement(job.world, T_true, T_nom, sc.table_z_m, rng["tilt"],
                                                                others)
        kin, kin_draws = arm_kinematics(job.world, rng["kinematics"])
        if job.friction is None:
            job = job.model_copy(deep=True)
            job.friction = float(rng["friction"].uniform(*job.friction_range))
        draws = {"offset_mm": [round(float(v), 2) for v in (T_true[:2, 3] - T_nom[:2, 3]) * 1e3],
                 "yaw_deg": round(float(np.degrees(yaw_on_table(T_true, T_rest) - yaw_on_table(T_nom, T_rest))), 2),
                 "friction": round(job.friction, 3), "light": job.camera.light,
                 "world": {"profile": job.world.profile, **world_draws, **kin_draws}}
        hard = {"kinematics": kin, "T_base_table": T_table}
        if job.hand_eye.mode == "calibrate":  # on the empty table, before the part arrives (it lies 3 m away)
            arm = SimArm(job, part, spatial.transform_from(p=[3.0, 0.0, sc.table_z_m - 1.0]), rng["cell"], rng["camera"],
                         **hard)
        else:
            arm = SimArm(job, part, T_true, rng["cell"], rng["camera"], others=others, **hard)
        arm.T_flange_cam_true = true_hand_eye(arm.T_flange_cam_true, job.hand_eye, rng["hand_eye"])
        truth = {h.name: h.transformed(T_true) for h in part.holes}
    else:  # a real cell: where the part lies is for perception to say
        if job.hand_eye.mode != "file":
            from peghole.errors import ConfigError

            raise ConfigError("a real cell needs its hand-eye from a calibration file: --calibration FILE "
                              "(`peghole calibrate hand-eye --images DIR --robot-poses FILE --out FILE`)")
        T_true, part, draws, truth, others = None, workpiece, {}, {}, []
        arm = HardwareArm(job, *hardware)
    compute["build_cell"] = time.perf_counter() - t
    t, t_cal0 = time.perf_counter(), arm.t
    T_flange_cam, he_info, session = believed_hand_eye(getattr(arm, "T_flange_cam_true", None), job.hand_eye,
                                                       rng["hand_eye"], drive=arm.drive_and_report)
    kin_believed = None  # the arm's geometry the cell moves and poses the camera with (None: nominal)
    if job.hand_eye.mode == "file":  # a calibration file may carry the arm's geometry too (--arm-kinematics)
        from peghole.calibration.io import load_calibration

        kin_believed = load_calibration(job.hand_eye.calibration_file).arm_kinematics
        if kin_believed is not None:
            he_info["kinematics"] = {"source": "file"}
    if job.hand_eye.mode == "calibrate":
        compute["hand_eye_calibration"] = time.perf_counter() - t
        arm.phase("calibration", None, t_cal0)
        if job.hand_eye.kinematics and session is not None:  # the arm's own geometry, on the same images
            from peghole.robots.kinematic_errors import ArmKinematics

            t = time.perf_counter()
            true_kin = None if hardware is not None else (arm.kinematics or ArmKinematics.nominal())
            kin_believed, T_flange_cam, he_info["kinematics"] = calibrate_arm_geometry(session, job.hand_eye, true_kin)
            compute["arm_kinematics"] = time.perf_counter() - t
        if hardware is None:  # now the part is put down; the arm and its clock go on
            tare_px = 0.0
            if job.hand_eye.tare and job.camera.tof is None:  # a stereo camera's depth offset, on the same board
                t = time.perf_counter()
                try:
                    tare_px, he_info["tare"] = measure_tare(arm, session, rng["tare"])
                except CalibrationError as e:  # the scan goes on with the depth as the camera gives it
                    warnings.warn(f"{e}; no tare taken out", stacklevel=2)
                    he_info["tare"] = {"skipped": str(e)}
                compute["depth_tare"] = time.perf_counter() - t
            cal = arm
            arm = SimArm(job, part, T_true, rng["cell"], rng["camera"], q0=cal.q, t0=cal.t, others=others, **hard)
            arm.T_flange_cam_true, arm.timeline, arm.sim_wall = cal.T_flange_cam_true, cal.timeline, cal.sim_wall
            arm.tare_px = tare_px
    if kin_believed is not None:
        arm.believe_kinematics(kin_believed)
    if hardware is None:
        T_true_mount = arm.T_flange_cam_true
        he_info["error_mm"] = round(float(np.linalg.norm(T_flange_cam[:3, 3] - T_true_mount[:3, 3]) * 1e3), 3)
    draws["hand_eye"] = he_info

    # --- 2. scan --------------------------------------------------------------------------------------
    say("scan")
    t_scan0 = arm.t
    views, skipped, capture_s = take_views(arm, T_flange_cam, plan_scan(T_nom, workpiece.mesh.bounds.mean(0), job.scan),
                                           job.motion.settle_s, "scan pose")
    if views:
        compute["capture"] = capture_s
    arm.phase("scan", None, t_scan0)
    if len(views) < 2:
        raise PegholeError(f"scan: only {len(views)} of {job.scan.n_views} scan poses reachable "
                           f"(skipped {skipped}); move the part closer or change the scan plan")
    draws["views"] = len(views)

    heap.release(collect=False)  # the scan's moves and renders (a trim: a collection finds nothing here worth 0.1 s)

    # --- 3. localize ----------------------------------------------------------------------------------
    pc = job.perception.model_copy(deep=True)
    pc.localize.max_offset_m = max(pc.localize.max_offset_m, sc.max_offset_m)
    pc.localize.max_tilt_deg = max(pc.localize.max_tilt_deg, sc.max_yaw_deg)
    # the camera poses' stated error, from the hand-eye the cell believes (perception.uncertainty)
    if job.hand_eye.mode == "assumed":
        pc.localize.holes.pose_sigma_m = job.hand_eye.error.translation_m
        pc.localize.holes.pose_sigma_deg = job.hand_eye.error.rotation_deg
    elif job.hand_eye.mode == "calibrate" and "E_mm" in he_info:  # the calibration's own error
        pc.localize.holes.pose_sigma_m = he_info["E_mm"] * 1e-3
    if sc.placement == "anywhere":  # no pose prior: the whole work area, any yaw, the part's own face
        pc.localize.placement_prior, pc.localize.rest_faces = "none", "nominal"
        pc.localize.anywhere_half_size_m = sc.max_offset_m
        pc.localize.min_margin = max(pc.localize.min_margin, job.next_best_view.min_margin)  # rivals within it reported
    t = time.perf_counter()
    loc, nbv, ambiguous = None, None, False
    try:
        loc = localize(views, workpiece, T_nom, sc.table_z_m, pc, job.seed, progress=lambda s: say(f"localize: {s}"))
        compute.update({f"perception_{k}": v for k, v in loc.timings_s.items()})
    except PegholeError as e:
        loc_error = str(e)
    compute["perception"] = time.perf_counter() - t
    if loc is not None and needs_view(loc, job):  # rival poses: one more view decides, or nothing is inserted
        t = time.perf_counter()
        if job.next_best_view.enabled:
            loc, nbv = resolve(arm, job, workpiece, loc, T_flange_cam, pc, say, T_nom)
            # the extra view, when taken (and a second one after looking elsewhere)
            draws["views"] = len(views) + int("telling_px" in nbv) + int("telling_px" in nbv.get("elsewhere", {}))
        ambiguous = loc.registration.ambiguous
        compute["next_best_view"] = time.perf_counter() - t
    close = None
    if loc is not None and sc.placement == "anywhere" and not ambiguous:  # found: its holes measured up close
        t = time.perf_counter()
        loc, close = close_look(arm, job, own, workpiece, loc, T_flange_cam, pc, say)
        draws["views"] += close.get("views", 0) if close["taken"] else 0
        compute["close_look"] = time.perf_counter() - t
    estimates = {} if loc is None else {h.name: h for h in loc.holes}
    if ambiguous:
        estimates = {}
        why = nbv["outcome"] if nbv else "next_best_view.enabled is off"
        loc_error = (f"{AMBIGUOUS}: {len(loc.registration.competitors)} distinct poses score within "
                     f"{loc.registration.margin:.3f} of the best ({why}); nothing is inserted into a guess")

    heap.release(collect=False)  # perception's temporaries: the insertions start from a trimmed heap

    # --- 4. per hole: pick, insert ------------------------------------------------------------------------
    outcomes = []
    R_down = arm.model_free.fk(Q_HOME, "tool")[:3, :3]
    for i, hole in enumerate(workpiece.holes):
        est = estimates.get(hole.name)
        out = HoleOutcome(hole.name, localized=bool(est is not None and est.localized))
        outcomes.append(out)
        if est is None:
            out.failure_reason = loc_error if ambiguous else f"not localized ({loc_error})"
            continue
        if hole.name in truth:
            _score(out, est, truth[hole.name])
        out.source = est.source
        out.sigma_mm = float(est.sigma_m * 1e3)
        out.center_m, out.axis = est.hole.center.tolist(), est.hole.axis.tolist()
        if not est.localized:
            out.failure_reason = f"not localized ({est.note})"
            continue
        if opens_towards_table(est.hole.axis):  # the part lies on this hole: no peg is picked for it
            out.failure_reason = (f"unreachable: opens towards the table (axis {np.round(est.hole.axis, 3).tolist()} in "
                                  "the base frame as the part lies); rest the part on another face (resting_face)")
            continue
        say(f"{hole.name}: pick")
        try:
            inserted = _pick_and_insert(arm, job, i, hole, est.hole, out, rng["grasp"], R_down, say, workpiece.mesh,
                                        est.sigma_m if np.isfinite(est.sigma_m) else None, est.yaw_sigma_deg,
                                        loc.T_base_part)
        except RobotError as e:
            out.failure_reason = f"robot: {e}"
            inserted = False
        out.inserted = inserted
        heap.release(collect=False)  # the workcell rebuilt with this peg and its compile's leftovers
        say(f"{hole.name}: {'inserted' if inserted else 'not inserted: ' + str(out.failure_reason)}")

    # --- 5. home -----------------------------------------------------------------------------------------
    say("home")
    t0 = arm.t
    try:
        arm.move(_lift(arm, 0.05), "lift")
        arm.move(Q_HOME, "home")
    except RobotError as e:
        say(f"home: {e}")
    arm.phase("home", None, t0)
    robot_s: dict[str, float] = {}
    for r in arm.timeline:
        robot_s[r["phase"]] = robot_s.get(r["phase"], 0.0) + r["t_end_s"] - r["t_start_s"]
    compute["simulation"] = arm.sim_wall
    compute["total"] = time.perf_counter() - wall0
    pose = None if loc is None else {"pose_found": bool(loc.registration.pose_found), "ambiguous": ambiguous,
                                     "margin": _finite(loc.registration.margin), "method": loc.registration.method}
    return CycleResult(job, workpiece, part, T_true, None if loc is None or ambiguous else loc.T_base_part, outcomes,
                       arm.timeline, robot_s, compute, loc, views, draws, nbv, pose, close)


def _finite(x: float) -> float | None:
    return round(float(x), 6) if np.isfinite(x) else None


def _score(out: HoleOutcome, est, true_hole: Hole) -> None:
    d = est.hole.center - true_hole.center
    out.error_mm = float(np.linalg.norm(d) * 1e3)
    out.plane_error_mm = float(np.linalg.norm(d - (d @ true_hole.axis) * true_hole.axis) * 1e3)
    out.true_center_m, out.true_axis = [float(v) for v in true_hole.center], [float(v) for v in true_hole.axis]
    out.axis_error_deg = float(np.degrees(spatial.angle_between(est.hole.axis, true_hole.axis)))
    out.yaw_error_deg = yaw_error_deg(est.hole, true_hole)


def yaw_error_deg(est: Hole, true_hole: Hole) -> float:
    """How far a shaped hole's estimated w side (``x_axis``) is turned about the true axis from
    the nearest equivalent true one under the opening's symmetry (deg, ≥ 0; nan for a round hole)."""
    if not true_hole.symmetry or est.x_axis is None or true_hole.x_axis is None:
        return float("nan")
    return abs(float(np.degrees(yaw_match(est.x_axis, true_hole.x_axis, true_hole.axis, true_hole.symmetry))))


def _lift(arm, height: float) -> np.ndarray:
    """The configuration with the tool ``height`` straight up from where it is."""
    T = arm.model_free.fk(arm.q, "tool")
    T[2, 3] += height
    sol = ik(arm.model_free, T, arm.q)
    return sol.q if sol.converged else arm.q


def _pick_and_insert(arm, job: CycleJob, slot: int, hole_cad: Hole, estimate: Hole, out: HoleOutcome,
                     rng_grasp, R_down, say, mesh=None, sigma_m: float | None = None,
                     yaw_sigma_deg: float | None = None, T_base_part: np.ndarray | None = None) -> bool:
    from peghole.cell.insert_job import hand_x_for, keyed_grasp_turn, plan_for
    from peghole.control.skill import InsertionSkill
    from peghole.errors import InsertionRefused
    from peghole.robots import FR3Model, Payload

    rc, mc = job.rack, job.motion
    try:  # what the peg and gripper cannot insert is refused before any motion
        plan = plan_for(hole_cad, job.workcell, job.skill, mesh, sigma_m, yaw_sigma_deg)  # the search from its sigma
    except InsertionRefused as e:
        out.failure_reason = f"refused: {e}"
        return False
    T_flange_tip_nominal = job.workcell.grasp.nominal_T_flange_tip()
    T_turn = keyed_grasp_turn(T_flange_tip_nominal, estimate, mc.start_above_m)  # a key far round the wrist:
    if T_turn is not None:  # the peg taken from the rack with the wrist turned by 180 deg
        T_flange_tip_nominal = T_flange_tip_nominal @ T_turn
    tip_model = FR3Model(T_flange_tool=T_flange_tip_nominal, kinematics=arm.believed_kinematics)
    # a round hole with something beside it: the hand turned about the axis to where it clears the part
    hand_x = None if T_base_part is None else hand_x_for(plan, hole_cad, T_base_part)
    R_hint = R_down if hand_x is None else _tool_for_hand(hand_x, estimate.axis, R_down, T_flange_tip_nominal)
    # the hole must be reachable before a peg is picked for it
    T_above = _tool_pose_along(estimate.center, estimate.axis, mc.start_above_m, R_hint)
    T_at = _tool_pose_along(estimate.center, estimate.axis, -plan.target_m, R_hint)
    from peghole.robots import Q_HOME

    m = mc.joint_margin_rad  # (a start on a joint limit leaves the approach no room)
    sol_above = ik_any(tip_model, T_above, [arm.q, Q_HOME], min_margin_rad=m)
    sol_at = ik(tip_model, T_at, sol_above.q)
    if sol_above.converged and sol_at.converged and joint_margin_rad(tip_model, sol_at.q) < m:
        alt = ik(tip_model, T_above, Q_HOME)  # the bottom on a limit: the start from home, if its bottom has room
        alt_at = ik(tip_model, T_at, alt.q) if alt.converged else alt
        if alt_at.converged and joint_margin_rad(tip_model, alt_at.q) > joint_margin_rad(tip_model, sol_at.q):
            sol_above, sol_at = alt, alt_at
    if not (sol_above.converged and sol_at.converged):
        out.failure_reason = (f"unreachable (the tip cannot reach {mc.start_above_m * 1e3:.0f} mm above the hole "
                              f"or its bottom; closest {sol_above.position_error_m * 1e3:.1f} mm)")
        return False
    # pick: pre-grasp, down, close, up
    t0 = arm.t
    x, y = rc.first_slot_xy_m[0] + slot * rc.slot_pitch_m, rc.first_slot_xy_m[1]
    T_grasp = spatial.transform_from(R_down, [x, y, rc.floor_z_m])
    T_pre = spatial.transform_from(R_down, [x, y, rc.floor_z_m + rc.above_m])
    q_pre, q_grasp = ik_any(tip_model, T_pre, [arm.q, Q_HOME], min_margin_rad=m), None
    if q_pre.converged:
        q_grasp = ik(tip_model, T_grasp, q_pre.q)
    if q_grasp is None or not q_grasp.converged:
        raise RobotError(f"rack slot {slot} at ({x:.3f}, {y:.3f}) m is out of reach")
    arm.move(q_pre.q, "to the rack")
    arm.move(q_grasp.q, "down to the peg")
    arm.close_on_peg(hole_cad, out, rng_grasp, T_turn)
    arm.move(q_pre.q, "up from the rack")
    arm.phase("pick", hole_cad.name, t0)
    # transfer above the estimated hole
    t0 = arm.t
    arm.move(ik_any(tip_model, T_above, [arm.q, sol_above.q], min_margin_rad=m).q, "to the hole")
    arm.phase("transfer", hole_cad.name, t0)
    # the insertion skill, on the controller's model of the arm with the nominal peg as payload
    r, length = arm.peg_radius(hole_cad), job.workcell.peg_length_m
    peg_mass = 7850.0 * np.pi * r**2 * length
    if hole_cad.size is not None:  # a box peg: its sides the hole's less the clearance
        peg_mass = 7850.0 * float(np.prod(np.asarray(hole_cad.size) - job.workcell.clearance_m)) * length
    com = T_flange_tip_nominal[:3, :3] @ np.array([0.0, 0.0, -0.5 * length]) + T_flange_tip_nominal[:3, 3]
    model = arm.controller_model(T_flange_tip_nominal, Payload(peg_mass, com))
    skill_cfg = plan.skill_config(job.skill)
    rec = arm.recorder(job.record)
    say(f"{hole_cad.name}: insert")
    w0 = time.perf_counter()
    skill = InsertionSkill(arm.robot, model, estimate.center, estimate.axis, skill_cfg, monitor=rec,
                           hole_x_axis=estimate.x_axis if estimate.symmetry else None, symmetry=estimate.symmetry)
    if rec is not None:
        rec.skill = skill  # the recorder reads the estimated wrench (force_time.png)
    res = skill.run()
    arm.sim_wall += time.perf_counter() - w0
    if rec is not None:
        rec.close()
    for p in res.timeline:
        arm.timeline.append({"phase": p.phase, "hole": hole_cad.name, "t_start_s": round(p.t_start, 4),
                             "t_end_s": round(p.t_end, 4)})
    out.search_s, out.peak_force_n = float(res.search_s), float(res.peak_force_N)
    out.timeline = [{"phase": p.phase, "t_start_s": p.t_start, "t_end_s": p.t_end, "note": p.note}
                    for p in res.timeline]
    return arm.judge(res, rec, estimate, out, plan.success_m if job.min_depth_m is None else job.min_depth_m)
