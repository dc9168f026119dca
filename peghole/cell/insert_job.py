"""`peghole insert`: one compliant insertion in the simulated workcell, against a hole whose
estimate is off by a given position and axis error, with the truth recorded beside it.

``run_insert(job)`` builds the cell (the hole module at the hole's true pose), perturbs the
estimate (random directions from the seed), runs the insertion skill on the robot interface,
and returns an ``InsertResult``: the phase timeline, search time, peak estimated and true contact
force, final depth, outcome, and the real-time factor. ``write_json`` and ``write_plots`` put it
on disk. Every draw comes from ``job.seed``: the same job gives the same result.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.control.skill import PHASES, SkillConfig
from peghole.sim.workcell import WorkcellConfig

CONTACT_PHASES = ("contact", "search", "engage", "insert", "release")
HAND_SAMPLE_STEPS = 20  # the hand's true pose against the part every this many control periods in contact


class InsertJob(BaseModel):
    """One insertion, SI units (the unit in each name). The cell itself (clearance, grasp,
    friction) is ``workcell``; the controller (the search pattern among it) is ``skill``."""

    model_config = ConfigDict(extra="forbid")

    workpiece: str = Field("panel", description="built-in part (panel, plate) or a part YAML file")
    hole: str | None = Field(None, description="hole name; the part's first hole when None")
    position_error_m: float = Field(0.003, ge=0.0, le=0.03, description="estimate off in the entry plane, m")
    axis_error_deg: float = Field(1.0, ge=0.0, le=15.0, description="estimated axis tilted by, deg")
    yaw_error_deg: float = Field(2.0, ge=0.0, le=45.0, description="a square/rect hole's estimated yaw about its "
                                 "axis off by, deg (sign drawn); round holes ignore it")
    position_sigma_m: float | None = Field(None, ge=0.0, le=0.03, description="the estimate's stated position "
                                           "uncertainty (sigma per axis in the entry plane, m): the search region "
                                           "and its budget scale with it (control.search_plan); None: not stated")
    yaw_sigma_deg: float | None = Field(None, ge=0.0, le=45.0, description="a square/rect estimate's stated yaw "
                                        "sigma (deg): the rotation search's amplitude scales with it")
    seed: int = Field(0, ge=0)
    min_depth_m: float | None = Field(None, gt=0.0, description="true depth that counts as inserted, m; None: "
                                      "the hole's own (peghole.control.insert_plan)")
    workcell: WorkcellConfig = Field(default_factory=WorkcellConfig)
    skill: SkillConfig = Field(default_factory=SkillConfig)
    start: Literal["home", "above"] = Field("home", description="the arm starts at the FR3 home pose, or "
                                            "(benchmarks) already above the estimated hole")
    start_above_m: float = Field(0.06, gt=0.005, description="for start='above': this far along the axis, m")
    start_yaw_deg: float | None = Field(None, ge=-180.0, le=180.0, description="for start='above' and a square/rect "
                                        "hole: the peg starts turned this far about the axis from the hole's "
                                        "believed yaw (the skill turns it back); None: as the IK leaves it")
    hand_turn: bool = Field(True, description="for start='above' and a round hole where the hand check finds some "
                            "turns about the axis blocked by the part: the hand starts at the middle of the longest "
                            "free run (control.insert_plan.hand_turn_deg); false: the wrist as the IK leaves it")
    record: bool = Field(True, description="keep the per-period traces (plots); off for benchmarks")


@dataclass
class InsertResult:
    success: bool  # the skill said so, the truth agrees (depth), and the robot ended out of contact
    failure_reason: str | None
    skill_success: bool
    hole: str
    search_s: float
    depth_mm: float  # true depth of the tip below the entry face, along the true axis, at release / end
    depth_estimated_mm: float  # what the controller measured
    peak_force_n: float  # estimated (observer) contact force magnitude, contact to release
    peak_true_force_n: float  # from MuJoCo's constraint forces (truth)
    out_of_contact: bool
    timeline: list[dict]
    position_error_mm: float
    axis_error_deg: float
    sim_s: float
    wall_s: float
    cpu_s: float
    real_time_factor: float  # simulated / wall seconds, whole run
    contact_real_time_factor: float  # the same over contact .. release
    contact_cpu_real_time_factor: float  # simulated / CPU seconds over contact .. release
    traces: dict = field(default_factory=dict, repr=False)
    shape: str = "round"
    yaw_error_deg: float = 0.0  # a square/rect hole's estimate off about the axis (0 for round)
    key_misalignment_deg: float | None = None  # a keyed bore: the truth, from the slot to the peg's rib at the end
    hand_overlap_mm3: float = 0.0  # the most of the part inside the hand (body, fingers) at any sampled pose in contact

    def summary(self) -> dict:
        """JSON-ready fields (no traces)."""
        return {k: v for k, v in self.__dict__.items() if k != "traces"}


def _rng_streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators for the cell (grasp, sensors) and the hole estimate."""
    a, b = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(a), np.random.default_rng(b)


def run_insert(job: InsertJob, progress=None) -> InsertResult:
    """Build the cell, perturb the estimate, run the skill, collect the truth (see module doc).
    ``progress(stage)`` hears each phase of the skill as it starts. BLAS on one thread throughout
    (``cycle.run_cycle``: its idle pool thread spins beside the loop otherwise)."""
    from peghole.perception.blas import one_blas_thread

    with one_blas_thread("cell"):
        return _run_insert(job, progress)


def _run_insert(job: InsertJob, progress=None) -> InsertResult:
    from peghole.cad import load_workpiece
    from peghole.control.skill import InsertionSkill
    from peghole.robots import Q_HOME, FR3Model, Payload
    from peghole.sim.workcell import Workcell

    workpiece = load_workpiece(job.workpiece)
    hole_name = job.hole or workpiece.holes[0].name
    hole = workpiece.hole(hole_name)  # refuses unknown names with the list of holes
    wcfg = job.workcell
    # refused here, before any motion, when the peg and gripper cannot insert this hole
    from peghole.cad.resting import opens_towards_table, own_rest
    from peghole.errors import InsertionRefused

    axis_rest = own_rest(workpiece)[:3, :3] @ hole.axis  # the axis as the part lies (the cell turns it only in yaw)
    if opens_towards_table(axis_rest):
        raise InsertionRefused(f"hole {hole_name!r} opens towards the table as the part lies (axis "
                               f"{np.round(axis_rest, 3).tolist()} on the table); rest the part on another face "
                               "(resting_face in its YAML)")
    plan = plan_for(hole, wcfg, job.skill, workpiece.mesh, job.position_sigma_m, job.yaw_sigma_deg)
    skill_cfg = plan.skill_config(job.skill)
    min_depth_m = plan.success_m if job.min_depth_m is None else job.min_depth_m
    rng_cell, rng_est = _rng_streams(job.seed)

    from peghole.sim.randomize import resting_pose
    from peghole.sim.workcell import estimated_hole

    T_base_part = resting_pose(workpiece, wcfg.part_xy_m, np.radians(wcfg.part_yaw_deg), wcfg.table_z_m)
    estimate = estimated_hole(hole, T_base_part, job.position_error_m, job.axis_error_deg, rng_est, job.yaw_error_deg)
    # a keyed bore: the peg taken turned by 180 deg in the hand where the key would need joint 7 far out
    T_turn = keyed_grasp_turn(wcfg.grasp.nominal_T_flange_tip(), estimate, job.start_above_m)
    T_tip_true = None if T_turn is None else wcfg.grasp.true_T_flange_tip(rng_cell) @ T_turn  # the cell's own draw
    cell = Workcell(workpiece, hole_name, wcfg, rng_cell, T_base_part=T_base_part, T_flange_tip_true=T_tip_true)
    T_nominal = cell.T_flange_tip_nominal if T_turn is None else cell.T_flange_tip_nominal @ T_turn
    # the controller's model: the URDF arm (as on the real robot) with the nominal peg as payload
    peg = cell.scene.peg
    peg_mass = (7850.0 * np.pi * peg.radius**2 * peg.length if peg.half_size is None  # round: the same bits as ever
                else 7850.0 * peg.cross_section_m2() * peg.length)
    com = T_nominal[:3, :3] @ np.array([0.0, 0.0, -0.5 * cell.scene.peg.length]) + T_nominal[:3, 3]
    model = FR3Model(T_flange_tool=T_nominal, payload=Payload(peg_mass, com))
    q0 = Q_HOME if job.start == "home" else _ik_above(model, estimate, job.start_above_m, job.start_yaw_deg,
                                                      hand_x_for(plan, hole, T_base_part) if job.hand_turn else None)
    cell.reset(q0)

    rec = _Recorder(cell, job.record, progress)
    skill = rec.skill = InsertionSkill(cell, model, estimate.center, estimate.axis, skill_cfg, monitor=rec,
                                       hole_x_axis=estimate.x_axis if estimate.symmetry else None,
                                       symmetry=estimate.symmetry)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    res = skill.run()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    rec.close()

    inserted, out_of_contact, failure, depth_true = judge_insertion(cell, res, min_depth_m)
    # the simulated hand collides only with the hole module and the table: its touch of the part
    # is measured here, the hand's boxes against the part's mesh at its true poses in contact
    overlap = hand_overlap_m3(workpiece.mesh, cell.T_base_part, rec.T_base_flange, cell.scene.finger_opening)
    lg = res.log.arrays()
    in_contact = np.isin(lg["phase"], [PHASES.index(p) for p in CONTACT_PHASES]) if len(lg["t"]) else np.zeros(0, bool)
    peak_est = float(lg["f_abs"][in_contact].max()) if in_contact.any() else 0.0
    sim_contact = rec.sim_s(CONTACT_PHASES)
    return InsertResult(
        success=bool(inserted and out_of_contact), failure_reason=failure, skill_success=res.success,
        hole=hole_name, search_s=float(res.search_s), depth_mm=float(depth_true * 1e3),
        depth_estimated_mm=float(res.depth_m * 1e3), peak_force_n=peak_est, peak_true_force_n=rec.peak_true_force,
        out_of_contact=out_of_contact,
        timeline=[{"phase": p.phase, "t_start_s": p.t_start, "t_end_s": p.t_end, "note": p.note} for p in res.timeline],
        position_error_mm=job.position_error_m * 1e3, axis_error_deg=job.axis_error_deg,
        sim_s=cell.time, wall_s=wall, cpu_s=cpu, real_time_factor=cell.time / wall,
        contact_real_time_factor=sim_contact / max(rec.wall_s(CONTACT_PHASES), 1e-9),
        contact_cpu_real_time_factor=sim_contact / max(rec.cpu_s(CONTACT_PHASES), 1e-9),
        traces=rec.traces(lg, estimate) if job.record else {},
        shape=hole.shape, yaw_error_deg=job.yaw_error_deg if hole.symmetry else 0.0,
        key_misalignment_deg=cell.key_misalignment_deg(), hand_overlap_mm3=overlap * 1e9)


def hand_overlap_m3(mesh, T_base_part: np.ndarray, T_base_flange: list[np.ndarray], opening_m: float) -> float:
    """The most volume (m³) of the part (``mesh``, part frame, at ``T_base_part``) inside the
    Franka hand's boxes (``control.insert_plan.hand_boxes``, fingers ``opening_m`` from the peg
    axis) at any of the flange poses: 0 = the hand never touched the part."""
    if not T_base_flange:
        return 0.0
    from peghole.control.insert_plan import hand_inside_many_m3, part_solid
    from peghole.robots.fr3 import T_FLANGE_HAND_TCP

    T_part_base = spatial.invert(T_base_part)
    T_part_tcp = [T_part_base @ T @ T_FLANGE_HAND_TCP for T in T_base_flange]
    return float(hand_inside_many_m3(part_solid(mesh), T_part_tcp, opening_m).max())


KEYED_WRIST_DEG = 120.0  # a keyed peg is taken turned by 180 deg when its key would need joint 7 beyond this


def keyed_grasp_turn(T_flange_tip: np.ndarray, estimate, start_above_m: float) -> np.ndarray | None:
    """For a keyed bore's ``estimate``: the turn of the peg in the hand (T, 180 deg about the
    peg's axis) when, held as ``T_flange_tip``, its key would need joint 7 past
    ``KEYED_WRIST_DEG`` above the bore (the two-finger grasp holds it either way; joint 7 spans
    only ±166 deg, and far out a wrist turn presses the joint against its limit: a keyed peg
    then met 'excessive_moment' with no contact force); None: no turn (or no key)."""
    from peghole.control.search import yaw_match
    from peghole.robots import FR3Model

    if estimate.key is None:
        return None
    probe = FR3Model(T_flange_tool=T_flange_tip)
    q = _ik_above(probe, estimate, start_above_m)
    T = probe.fk(q, "tool")
    need = np.mod(q[6] + yaw_match(T[:3, 0], estimate.x_axis, T[:3, 2], 1) + np.pi, 2 * np.pi) - np.pi
    if abs(need) <= np.radians(KEYED_WRIST_DEG):
        return None
    return spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, np.pi]))


def plan_for(hole, wcfg: WorkcellConfig, skill: SkillConfig, mesh=None, sigma_m: float | None = None,
             yaw_sigma_deg: float | None = None):
    """The hole's insertion plan with this cell's peg and grasp (``InsertionRefused`` if none);
    with the part's ``mesh``, the hand's clearance checked too; with the estimate's stated
    ``sigma_m`` (m) / ``yaw_sigma_deg``, the search scaled to it (or refused: too long)."""
    from peghole.control.insert_plan import plan_insertion

    return plan_insertion(hole, hole.diameter - wcfg.clearance_m, wcfg.peg_length_m, wcfg.grasp.stickout_m, skill,
                          mesh=mesh, peg_chamfer_m=wcfg.chamfer_m, sigma_m=sigma_m, yaw_sigma_deg=yaw_sigma_deg)


def judge_insertion(cell, res, min_depth_m: float) -> tuple[bool, bool, str | None, float]:
    """The truth on one skill run: (inserted, out_of_contact, failure_reason, true depth m).
    Inserted: the skill succeeded, the peg was released and its true tip lies at least
    ``min_depth_m`` below the hole's entry face; the robot must end out of contact."""
    depth_true = cell.released_depth if cell.released else cell.hole_depth()
    out_of_contact = not cell.robot_in_contact()
    inserted = bool(res.success and cell.released and depth_true >= min_depth_m)
    failure = res.failure_reason
    if res.success and not inserted:
        failure = f"not inserted (true depth {depth_true * 1e3:.2f} mm < {min_depth_m * 1e3:g} mm)"
    if not out_of_contact:
        failure = (failure + "; " if failure else "") + "robot still in contact at the end"
    return inserted, out_of_contact, failure, float(depth_true)


def _ik_above(model, estimate, height: float, yaw_deg: float | None = None,
              hand_x: np.ndarray | None = None) -> np.ndarray:
    """A joint configuration with the (believed) tip ``height`` above the estimated hole along its
    axis, peg aligned (eq. 17 iterated offline from the home pose); with ``yaw_deg`` and a
    square/rect estimate, the last joint turned so that the peg's w side lies ``yaw_deg`` from the
    nearest equivalent of the hole's x_axis (joint 7's axis is the peg's: the flange z); with
    ``hand_x`` (base frame) and a round estimate, turned so the hand's x (its TCP frame's) lies
    along it, either way round (the hand's turn that clears the part: ``hand_turn_deg``)."""
    from peghole.control.clik import AlignmentTask, PositionTask, PostureTask, solve_clik
    from peghole.control.search import yaw_match
    from peghole.robots import Q_HOME

    q = Q_HOME.copy()
    tasks = [AlignmentTask(-estimate.axis, gain=20.0), PositionTask(estimate.center + height * estimate.axis,
                                                                      gain=np.full(3, 20.0))]
    for _ in range(600):
        q = q + 0.01 * solve_clik(model, q, tasks, 0.01, posture=PostureTask(Q_HOME, 1.0))
    if yaw_deg is not None and estimate.symmetry:
        T = model.fk(q, "tool")
        # joint 7 turns the tool about its z = n̂ (right hand): turn it by the match, less the wanted offset
        q = q.copy()
        q[6] += yaw_match(T[:3, 0], estimate.x_axis, T[:3, 2], estimate.symmetry) - np.radians(yaw_deg)
    elif hand_x is not None and not estimate.symmetry:
        from peghole.robots.fr3 import T_FLANGE_HAND_TCP

        T = model.fk(q, "tool")
        x_hand = (model.fk(q, "flange") @ T_FLANGE_HAND_TCP)[:3, 0]
        q = q.copy()
        q[6] += yaw_match(x_hand, np.asarray(hand_x, float), T[:3, 2], 2)
    return q


def hand_x_for(plan, hole, T_base_part: np.ndarray) -> np.ndarray | None:
    """The hand's x (base frame) at the turn about the hole axis that clears the part
    (``control.insert_plan.hand_turn_deg`` of the plan's free turns, in the CAD hole frame, the
    part at ``T_base_part``); None for a hole with a yaw of its own (its peg's turn is the hole's)
    or where any turn clears."""
    from peghole.control.insert_plan import hand_turn_deg

    turn = hand_turn_deg(plan.free_yaws_deg)
    if turn is None or hole.symmetry:
        return None
    t = np.radians(turn)
    return spatial.rotate(T_base_part @ hole.frame(), np.array([np.cos(t), np.sin(t), 0.0]))


class _Recorder:
    """The skill's per-period monitor: the truth beside the controller's view, and the time
    spent per phase (wall and CPU). With ``record``, per period: the true contact force (its
    magnitude from ``Workcell.contact_force`` and its base-frame vector summed over the robot's
    contacts), the true depth and tip, the joint angles, and — once ``skill`` is set — the
    observer's estimated force vector ĥ[:3] (base frame)."""

    def __init__(self, cell, record: bool, progress=None) -> None:
        self.cell, self.record, self.progress = cell, record, progress
        self.skill = None  # the InsertionSkill this monitors (set by the caller after building it)
        self.peak_true_force = 0.0
        self._time: dict[str, list[float]] = {}
        self._last: tuple[str, float, float, float] | None = None
        self.f_true: list[float] = []
        self.f_true_xyz: list[np.ndarray] = []
        self.f_est_xyz: list[np.ndarray] = []
        self.depth_true: list[float] = []
        self.tip_true: list[np.ndarray] = []
        self.q: list[np.ndarray] = []
        self.T_base_flange: list[np.ndarray] = []  # the true flange every HAND_SAMPLE_STEPS periods in contact
        # the true tip's distance from the true hole axis as the guarded descent begins (m): what the
        # search must make up, every error on the way in (localization, hand-eye, kinematics, grasp)
        self.arrival_offset_m = float("nan")
        self._n = 0

    def __call__(self, phase: str) -> None:
        # the clocks are read only when the phase changes: process_time is a system call that
        # costs ~0.8 ms in this sandbox, more than a physics step
        if self._last is None or phase != self._last[0]:
            self._close_phase(phase)
            if phase == "contact" and not np.isfinite(self.arrival_offset_m):
                self.arrival_offset_m = self.cell.lateral_offset()
            if self.progress is not None:
                self.progress(f"insert: {phase} (robot time {self.cell.time:.2f} s)")
        f = self.cell.contact_force() if self.cell.data.ncon else 0.0
        self.peak_true_force = max(self.peak_true_force, f)
        self._n += 1
        if phase in CONTACT_PHASES and self._n % HAND_SAMPLE_STEPS == 0:
            self.T_base_flange.append(self.cell.true_flange_pose())
        if self.record:
            self.f_true.append(f)
            self.f_true_xyz.append(self._true_force_vector())
            self.f_est_xyz.append(np.array(self.skill.h[:3]) if self.skill is not None else np.full(3, np.nan))
            self.depth_true.append(self.cell.hole_depth() if not self.cell.released else self.cell.released_depth)
            self.tip_true.append(self.cell.true_tip_pose()[:3, 3])
            self.q.append(self.cell.data.qpos[:7].copy())

    def _true_force_vector(self) -> np.ndarray:
        """(3,) N, base frame: the contact force on the robot, summed over its contacts
        (``mujoco.mj_contactForce`` gives geom1's push on geom2 in the contact frame)."""
        import mujoco

        d, m = self.cell.data, self.cell.model
        total, f6 = np.zeros(3), np.zeros(6)
        robot = self.cell._robot_geoms
        for i in range(d.ncon):
            c = d.contact[i]
            on1, on2 = c.geom1 in robot, c.geom2 in robot
            if on1 == on2:
                continue
            mujoco.mj_contactForce(m, d, i, f6)
            f_world = c.frame.reshape(3, 3).T @ f6[:3]  # on geom2
            total += -f_world if on1 else f_world
        return total

    def _close_phase(self, next_phase: str) -> None:
        now_w, now_c, now_s = time.perf_counter(), time.process_time(), self.cell.time
        if self._last is not None:
            p, w, c, s = self._last
            acc = self._time.setdefault(p, [0.0, 0.0, 0.0])
            acc[0] += now_w - w
            acc[1] += now_c - c
            acc[2] += now_s - s
        self._last = (next_phase, now_w, now_c, now_s)

    def close(self) -> None:
        self._close_phase("done")

    def wall_s(self, phases) -> float:
        return sum(self._time.get(p, [0.0] * 3)[0] for p in phases)

    def cpu_s(self, phases) -> float:
        return sum(self._time.get(p, [0.0] * 3)[1] for p in phases)

    def sim_s(self, phases) -> float:
        return sum(self._time.get(p, [0.0] * 3)[2] for p in phases)

    def traces(self, lg: dict, estimate) -> dict:
        n = min(len(lg["t"]), len(self.f_true))
        T_base_hole = self.cell.T_base_hole
        tip = np.asarray(self.tip_true[:n]) if n else np.zeros((0, 3))
        tip_hole = (tip - T_base_hole[:3, 3]) @ T_base_hole[:3, :3]  # true tip in the true hole frame
        est_hole = T_base_hole[:3, :3].T @ (estimate.center - T_base_hole[:3, 3])
        return {"t": lg["t"][:n], "phase": lg["phase"][:n], "f_est_n": lg["f_n"][:n], "f_est_abs": lg["f_abs"][:n],
                "f_true": np.asarray(self.f_true[:n]), "depth_true": np.asarray(self.depth_true[:n]),
                "depth_est": lg["depth"][:n], "tip_hole": tip_hole, "estimate_hole": est_hole,
                "hole_radius": 0.5 * self.cell.hole.diameter, "peg_radius": self.cell.scene.peg.radius,
                "f_est_xyz": np.asarray(self.f_est_xyz[:n]).reshape(-1, 3),
                "f_true_xyz": np.asarray(self.f_true_xyz[:n]).reshape(-1, 3),
                "q": np.asarray(self.q[:n]).reshape(-1, 7), "T_base_hole": T_base_hole.copy(),
                "estimate_center": np.asarray(estimate.center, float), "estimate_axis": np.asarray(estimate.axis, float)}


def write_json(result: InsertResult, path: str | Path) -> None:
    """The summary as JSON (``success``, ``search_s``, ``depth_mm``, ``peak_force_n``,
    ``failure_reason`` and the rest of the summary)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def clean(v):
        if isinstance(v, float) and not np.isfinite(v):
            return None
        if isinstance(v, (np.floating, np.integer, np.bool_)):
            return v.item()
        if isinstance(v, list):
            return [clean(x) for x in v]
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        return v

    path.write_text(json.dumps(clean(result.summary()), indent=2))


def _phase_strip(ax, timeline: list[dict], t_lo: float, t_hi: float) -> None:
    """The phases as coloured spans on their own thin axis, named in a legend (names never
    overlap however short a phase is)."""
    from matplotlib.patches import Patch

    seen = {}
    for rec in timeline:
        a, b = rec["t_start_s"], rec["t_end_s"]
        if not (np.isfinite(a) and np.isfinite(b)) or b < t_lo or a > t_hi:
            continue
        color = f"C{PHASES.index(rec['phase']) % 10}"
        ax.axvspan(max(a, t_lo), min(b, t_hi), color=color, alpha=0.8, lw=0)
        seen.setdefault(rec["phase"], color)
    ax.set(yticks=[], xlim=(t_lo, t_hi))
    ax.set_ylabel("phase", rotation=0, ha="right", va="center", fontsize=8)
    ax.legend(handles=[Patch(color=c, label=p) for p, c in seen.items()], loc="lower left", bbox_to_anchor=(0.0, 1.0),
              ncol=len(seen) or 1, fontsize=7, frameon=False, handlelength=1.2, columnspacing=1.0)


def _shade(ax, timeline: list[dict]) -> None:
    for rec in timeline:
        if rec["phase"] != "approach" and np.isfinite(rec["t_end_s"]):
            ax.axvspan(rec["t_start_s"], rec["t_end_s"], alpha=0.07, color=f"C{PHASES.index(rec['phase']) % 10}", lw=0)


def _limits(*series: np.ndarray, pad: float = 0.06) -> tuple[float, float]:
    """Axis limits that hold every finite sample of every series (no percentile clipping)."""
    v = np.concatenate([np.ravel(s) for s in series])
    v = v[np.isfinite(v)]
    lo, hi = (float(v.min()), float(v.max())) if v.size else (0.0, 1.0)
    span = max(hi - lo, 1.0)
    return lo - pad * span, hi + pad * span


def write_plots(result: InsertResult, folder: str | Path) -> list[Path]:
    """force_time.png, search_path.png, depth_time.png in ``folder``; returns their paths.

    force_time.png: the phases (a strip), |f| estimated and true with f̂ along n̂ (top), and the
    components Fx, Fy, Fz of the estimated force with the true ones (bottom, base frame); the
    axes hold every sample, so the printed peaks are inside them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = result.traces
    if not tr or not len(tr["t"]):
        from peghole.errors import ConfigError

        raise ConfigError("write_plots needs the traces: run the job with record=True")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    t = tr["t"]
    shown = tr["phase"] >= PHASES.index("contact")
    t0 = t[shown][0] - 0.2 if shown.any() else t[0]
    keep = t >= t0
    t_lo, t_hi = float(t[keep][0]), float(t[keep][-1])
    out = []

    fig, (ax_p, ax_m, ax_c) = plt.subplots(3, 1, figsize=(10, 6.6), sharex=True,
                                           gridspec_kw={"height_ratios": [0.35, 3, 3]})
    _phase_strip(ax_p, result.timeline, t_lo, t_hi)
    f_true, f_abs, f_n = tr["f_true"][keep], tr["f_est_abs"][keep], tr["f_est_n"][keep]
    ax_m.plot(t[keep], f_true, lw=0.6, color="0.55", label="true |f| (MuJoCo contacts)")
    ax_m.plot(t[keep], f_abs, lw=0.9, color="C0", label="estimated |f̂| (momentum observer)")
    ax_m.plot(t[keep], f_n, lw=0.9, color="C1", label="estimated f̂ along the insertion direction n̂")
    i_true, i_est = int(np.argmax(f_true)), int(np.argmax(f_abs))
    ax_m.plot(t[keep][i_true], f_true[i_true], "v", color="0.3", ms=6,
              label=f"true peak {result.peak_true_force_n:.1f} N")
    ax_m.plot(t[keep][i_est], f_abs[i_est], "v", color="C0", ms=6, label=f"estimated peak {result.peak_force_n:.1f} N")
    _shade(ax_m, result.timeline)
    ax_m.set(ylabel="force (N)", ylim=_limits(f_true, f_abs, f_n, [0.0]))
    ax_m.legend(loc="upper left", fontsize=7, ncol=2)
    ax_m.grid(alpha=0.3)
    comps = [tr["f_true"][keep]]  # for the limits
    est = tr.get("f_est_xyz")
    tru = tr.get("f_true_xyz")
    for k, axis in enumerate("xyz"):
        if tru is not None and len(tru):
            ax_c.plot(t[keep], tru[keep, k], lw=0.6, color=f"C{k + 2}", alpha=0.45, label=f"true F{axis}")
            comps.append(tru[keep, k])
        if est is not None and len(est) and np.isfinite(est).any():
            ax_c.plot(t[keep], est[keep, k], lw=0.9, color=f"C{k + 2}", label=f"estimated F̂{axis}")
            comps.append(est[keep, k])
    _shade(ax_c, result.timeline)
    ax_c.set(xlabel="time (s)", ylabel="force, base frame (N)", ylim=_limits(*comps[1:]) if len(comps) > 1 else None)
    ax_c.legend(loc="upper left", fontsize=7, ncol=3)
    ax_c.grid(alpha=0.3)
    fig.tight_layout()
    out.append(folder / "force_time.png")
    fig.savefig(out[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    srch = (tr["phase"] == PHASES.index("search")) | (tr["phase"] == PHASES.index("engage"))
    xy = tr["tip_hole"][:, :2] * 1e3
    ax.plot(xy[srch, 0], xy[srch, 1], lw=0.7, label="true tip during search")
    th = np.linspace(0, 2 * np.pi, 200)
    R, r = tr["hole_radius"] * 1e3, tr["peg_radius"] * 1e3
    ax.plot(R * np.cos(th), R * np.sin(th), "k", lw=1.2, label="hole (truth)")
    ax.plot((R - r) * np.cos(th), (R - r) * np.sin(th), "k:", lw=0.8, label="peg centre fits")
    e = tr["estimate_hole"] * 1e3
    ax.plot(e[0], e[1], "rx", ms=9, label="estimated centre")
    ax.set(xlabel="x in the hole frame (mm)", ylabel="y (mm)", aspect="equal",
           title=f"search path ({result.search_s:.2f} s)" if np.isfinite(result.search_s) else "search path")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    out.append(folder / "search_path.png")
    fig.savefig(out[-1], dpi=120)
    plt.close(fig)

    fig, (ax_p, ax) = plt.subplots(2, 1, figsize=(10, 4.6), sharex=True, gridspec_kw={"height_ratios": [0.35, 4]})
    _phase_strip(ax_p, result.timeline, t_lo, t_hi)
    ax.plot(t[keep], tr["depth_true"][keep] * 1e3, label="true depth below the entry face (after release: the peg left)")
    ax.plot(t[keep], tr["depth_est"][keep] * 1e3, "--", label="measured depth below the contact plane")
    _shade(ax, result.timeline)
    ax.set(xlabel="time (s)", ylabel="depth (mm)")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out.append(folder / "depth_time.png")
    fig.savefig(out[-1], dpi=120)
    plt.close(fig)
    return out
