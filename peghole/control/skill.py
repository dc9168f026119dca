"""The compliant insertion skill (seed section 4) as an explicit state machine.

    approach → contact → search → engage (hole detected: +1 mm) → insert (7 mm) → release → retract

(the seed's 1 mm and 7 mm; a cell gives each hole its own from ``peghole.control.insert_plan``:
a through hole to its depth, a blind hole to a share of it)

It is pure of MuJoCo: it talks to a ``RobotInterface`` (``state()`` → q, q̇, τ_J; ``command``
a joint position and velocity; ``step``; ``release``) that the simulated workcell implements and
a Franka driver will, and it computes everything from q, q̇, τ_J and a ``RobotModel``:

* the momentum observer (eq. 8–10) and the wrench at the peg tip (eq. 11–12) every period;
* approach: CLIK with the alignment task (eq. 15–16), the position task (eq. 17) and a posture
  task in their null space, along a straight path to a point above the estimated hole;
* every phase in contact: the admittance filter (eq. 13–14) around a desired tip pose, and the
  CLIK pose task (eq. 20) on its output;
* contact when the estimated force along n̂ (the estimated hole axis, into the surface) exceeds
  a threshold (section 4.3); the search presses "some millimetres under" the surface: the
  desired tip runs ``F / K_z`` below the contact point while it follows the pattern (eq. 19 or
  the spiral); the hole is detected when the tip drops ``drop_m`` below the surface plane,
  fitted to the tip's own path while it slides (an axis error of 2° tilts the estimated plane
  by 0.2 mm over the pattern). A first sign of a hole (a 0.1 mm dip, or the pressing force
  collapsing) pauses the pattern and lets the desired follow the tip sideways, so the chamfer
  can centre the peg; then +1 mm at once and 7 mm along the estimated axis (section 4.4).

The joint impedance below gets the joint velocity of the planned motion only in free motion;
in contact phases only positions (feeding the compliant reference's velocity forward gives the
impedance a derivative kick that makes the contact bounce).

Every phase has a timeout, and in contact the skill watches force, moment, workspace and speed
limits, jamming and loss of contact; on any failure it retracts along the estimated axis to a
safe pose and returns the reason. It never ends in contact (the last phase checks it).

Gains (``SkillConfig``) differ from the seed's Table 1 where the simulated FR3 demanded it; the
reasons are on the fields.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from peghole.control.admittance import AdmittanceFilter
from peghole.control.clik import (AlignmentTask, PoseTask, PositionTask, PostureTask, joint_velocity_bounds,
                                  solve_clik)
from peghole.control.linalg import solve
from peghole.control.observer import (MAX_BRIDGED_PERIODS, MomentumObserver, _wrench, normal_force,  # noqa: F401
                                      wrench_from_torque)
from peghole.control.search import lissajous, spiral, yaw_match, yaw_oscillation
from peghole.control.search_plan import spiral_path_m
from peghole.control.skill_config import (ApproachConfig, ContactConfig, InsertConfig, LimitsConfig,  # noqa: F401
                                          ReleaseConfig, RetractConfig, SearchConfig, SkillConfig)
from peghole.control.surface import SurfacePlane, min_jerk, norm, rotation_between
from peghole.errors import ControlError
from peghole.robots.interface import RobotInterface
from peghole.robots.model import RobotModel, check_joint_vector
from peghole.spatial import checked_pose, so3_exp, so3_log

try:  # the compiled loop (numba, a core dependency); without it the numpy code below runs, the same bits
    from peghole.control import kernels
except ImportError:  # pragma: no cover - an install without numba
    kernels = None


# --- results ------------------------------------------------------------------------------------------
#: an insertion still short of its target this long after its ramp gets its whole push back (_engage_and_insert)
LATE_PUSH_S = 0.3

PHASES = ("approach", "contact", "search", "engage", "insert", "release", "retract", "done")


@dataclass
class PhaseRecord:
    phase: str
    t_start: float
    t_end: float = float("nan")
    note: str = ""


@dataclass
class SkillLog:
    """Per-period samples (lists while running, arrays after): t (s), phase index into PHASES,
    f_n (estimated force along n̂, N), f_abs (|f̂|, N), tip (3,) measured tip position (base, m),
    depth (below the contact plane along n̂, m)."""

    t: list = field(default_factory=list)
    phase: list = field(default_factory=list)
    f_n: list = field(default_factory=list)
    f_abs: list = field(default_factory=list)
    tip: list = field(default_factory=list)
    depth: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items()}


@dataclass
class SkillResult:
    success: bool
    failure_reason: str | None
    timeline: list[PhaseRecord]
    search_s: float  # time from contact to hole detection (nan if none)
    depth_m: float  # depth below the contact plane the controller measured at the end of insert
    peak_force_N: float  # peak estimated contact force magnitude
    log: SkillLog
    retracted: bool = False  # ended at the safe pose, out of contact (estimated)
    periods_slipped: int = 0  # robot periods the loop missed (slow iterations); the skill's clock skipped them


class _Failure(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


# --- the skill -----------------------------------------------------------------------------------------
class InsertionSkill:
    """One insertion into one estimated hole. ``run`` returns a ``SkillResult``.

    ``hole_center`` (3,) and ``hole_axis`` (3,) are the *estimate*, base frame; the axis points out
    of the material (as ``Hole.axis``), so the peg goes in along n̂ = −axis. A square or
    rectangular hole also gives ``hole_x_axis`` (its believed w side, base frame) and its
    ``symmetry`` (4 or 2; a keyed bore 1, its x_axis the key's direction and the peg's key
    rib on the tool x): the approach turns the peg (its w side along the tool x) onto the
    nearest equivalent yaw, and the search adds a rotation about n̂ (``yaw_search_deg``).
    """

    def __init__(self, robot: RobotInterface, model: RobotModel, hole_center: np.ndarray, hole_axis: np.ndarray,
                 config: SkillConfig | None = None, monitor: Callable[[str], None] | None = None,
                 hole_x_axis: np.ndarray | None = None, symmetry: int = 0) -> None:
        self.robot, self.model = robot, model
        self.cfg = config or SkillConfig()
        c = np.asarray(hole_center, dtype=np.float64).reshape(-1)
        a = np.asarray(hole_axis, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or a.shape != (3,) or not np.all(np.isfinite(c)) or not np.all(np.isfinite(a)):
            raise ControlError(f"InsertionSkill needs a hole centre and axis of 3 finite numbers each (base frame, "
                               f"metres), got {hole_center!r} and {hole_axis!r}")
        if np.linalg.norm(c) > 3.0:
            raise ControlError(f"hole centre {c} is {np.linalg.norm(c):.1f} m from the base; lengths are metres")
        if abs(np.linalg.norm(a) - 1.0) > 1e-3:
            raise ControlError(f"hole axis {a} must be a unit vector (out of the material)")
        self.center, self.n_hat = c, -a / np.linalg.norm(a)
        if symmetry not in (0, 1, 2, 4) or (symmetry and hole_x_axis is None):
            raise ControlError(f"InsertionSkill: symmetry {symmetry} must be 0 (round), 1 (keyed), 2 (rect) or 4 "
                               "(square), and a square/rect/keyed hole needs its hole_x_axis (base frame)")
        self.symmetry = int(symmetry)
        self.x_hole = None if not symmetry else np.asarray(hole_x_axis, dtype=np.float64).reshape(3)
        self.R_goal: np.ndarray | None = None  # the peg's orientation over a square/rect hole (yaw matched)
        self.yaw_turn = 0.0  # how far the approach turned the peg about n̂ (rad)
        self.dt = float(robot.dt)
        self.monitor = monitor
        self.observer = MomentumObserver(model, self.dt, self.cfg.observer_gain_per_s,
                                         rezero_window=self.cfg.rezero_window)
        # eq. 13 with the search's gains until the hole is found, then with the insertion's (a
        # square/rect peg searches stiffer about its own axis: its yaw is what the approach and the
        # rotation search set; in the bore it is soft again, so the walls turn it true)
        gains, gains_search = self.cfg.admittance, self.cfg.admittance_search
        if self.symmetry:
            gains_search = _yaw_stiff(gains if gains_search is None else gains_search, self.cfg.yaw_stiffness_Nm_rad)
        self._insert_admittance = AdmittanceFilter(gains, self.dt)
        self.admittance = (AdmittanceFilter(gains_search, self.dt)
                           if gains_search is not None else self._insert_admittance)
        self.pose_gain = np.asarray(self.cfg.clik.Lambda, dtype=np.float64)
        self.log = SkillLog()
        self.timeline: list[PhaseRecord] = []
        self.phase = "approach"
        self.peak_force = 0.0
        self.h = np.zeros(6)
        self.h_slow = np.zeros(6)  # low-passed wrench for the limits
        self.plane: SurfacePlane | None = None
        self.p_surface: np.ndarray | None = None
        self.n_surface: np.ndarray | None = None  # the fitted surface normal (into it), once known
        self.R_search: np.ndarray | None = None  # the desired orientation at the end of the search
        self._tip_memo: tuple | None = None  # (T_tip, surface, its fit, the tip on it): _depth, _tip_on_plane
        kin = getattr(model, "kinematics", None)  # one pass for fk and J where the model offers it
        self._kinematics = (lambda q: kin(q, "tool")) if kin is not None else self._kinematics_generic
        # the 1 kHz loop's hot path (``use_kernels``, on by default): per period one model call,
        # one compiled kernel (``control.kernels``, the same bits as the numpy code beside it),
        # the robot's command and step; the inputs were checked at the edges (``run``, the
        # robot's ``command``), so the model is asked without re-checking them
        self.use_kernels = kernels is not None
        raw_kin = getattr(model, "kinematics_unchecked", None)
        self._kinematics_raw = (lambda q: raw_kin(q, "tool")) if raw_kin is not None else self._kinematics
        self._dynamics_raw = getattr(model, "dynamics_unchecked", None) or self._dynamics_generic
        self.v_tip = np.zeros(3)
        self._zeros3, self._zeros6 = np.zeros(3), np.zeros(6)
        self._T_ref, self._twist_ref = np.eye(4), np.zeros(6)
        self._dq_r, self._dq_ff = np.zeros(model.nq), np.zeros(model.nq)
        self._clik_K = np.asarray(self.cfg.clik.K, dtype=np.float64)
        self._damping2_4 = 1e-3**2 * np.eye(4)  # solve_clik's λ² I for the 4 rows of eq. 17
        self._no_plane = (np.eye(3), np.zeros(3), np.zeros(3))
        self._wrench_damping2 = 1e-3**2 * np.eye(6)  # wrench_from_torque's default λ², the same bits
        self._damping2 = 1e-6 * np.eye(6)  # λ² I of solve_clik's damped least squares (λ = 1e-3)
        self._pattern_table: np.ndarray | None = None
        self._alpha = min(1.0, self.dt / self.cfg.limits.filter_s)
        self.t = 0.0  # the skill's clock (s): robot time less the periods the loop missed
        self._t_robot: float | None = None
        self._t_slipped = 0.0
        self.periods_slipped = 0

    # --- one control period -------------------------------------------------------------------------
    def _sense(self) -> None:
        """Read the robot; eq. 9 and eq. 12: τ̂ and ĥ at the tip; the measured tip pose."""
        s = self.robot.state()
        # the skill's clock advances one period per iteration: q_r and eq. 13 integrate with dt,
        # so a slow iteration on a real arm (ticks missed) slows the motion down instead of making
        # the trajectory jump ahead of the reference; the observer (eq. 9: physical momentum)
        # integrates over the time that really passed
        periods = 1
        if self._t_robot is not None and s.t - self._t_robot > 1.5 * self.dt:
            self._t_slipped += s.t - self._t_robot - self.dt
            periods = int(round((s.t - self._t_robot) / self.dt))
            self.periods_slipped += periods - 1
        self._t_robot = s.t
        self.t, self.q, self.dq = s.t - self._t_slipped, s.q, s.dq
        self._tip_memo = None  # a new tip (a model may hand back its T_tip buffer refilled)
        if self.use_kernels:  # eq. 9 and eq. 12 in one kernel (kernels.observer_wrench)
            obs = self.observer
            M, C, g = self._dynamics_raw(s.q, s.dq)
            self.T_tip, J = self._kinematics_raw(s.q)
            self.f_abs, self.f_n = kernels.observer_wrench(
                M, C, g, s.dq, s.tau_J, obs.F, obs.K, obs._p0, obs._integral, obs._r, obs._bias, obs.dt * periods,
                periods > MAX_BRIDGED_PERIODS, J, self._wrench_damping2, self.n_hat, self.h, self.h_slow,
                self._alpha, self.v_tip)
            obs._history.append(obs._r.copy())
            return
        tau_hat = self.observer._update(s.q, s.dq, s.tau_J, periods)  # checked at the edges: run(), command()
        self.T_tip, J = self._kinematics(s.q)
        self.h = _wrench(J, tau_hat, self._wrench_damping2)  # eq. 12 (wrench_from_torque, λ = 1e-3)
        self.v_tip = J[:3] @ s.dq
        self.f_abs = norm(self.h[:3])
        self.f_n = normal_force(self.h, self.n_hat)
        self.h_slow += self._alpha * (self.h - self.h_slow)

    def _act(self, dq_r: np.ndarray, dq_ff: np.ndarray | None) -> None:
        """Integrate q̇_r, command q_r with the velocity ``dq_ff`` (rad/s) fed forward."""
        self.q_r = self.q_r + dq_r * self.dt
        self.robot.command(self.q_r, dq_ff)
        self._record()
        self.robot.step()
        self._sense()

    def _record(self) -> None:
        lg = self.log
        lg.t.append(self.t)
        lg.phase.append(PHASES.index(self.phase))
        lg.f_n.append(self.f_n)
        lg.f_abs.append(self.f_abs)
        lg.tip.append(self.T_tip[:3, 3].copy())
        lg.depth.append(self._depth() if self.p_surface is not None else np.nan)
        if self.monitor is not None:
            self.monitor(self.phase)

    def _free_step(self, p_target: np.ndarray, v_target: np.ndarray, R_target: np.ndarray | None = None) -> None:
        """Free motion (eq. 17): alignment + position tasks, posture in their null space; with
        ``R_target`` (a square/rect hole: the yaw too) one pose task (eq. 20) instead."""
        if R_target is not None and self.use_kernels:  # kernels.free_pose_step: solve_clik's bits
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R_target, p_target
            T = checked_pose(T, "PoseTask.T_base_ref")  # (PoseTask.error's check)
            twist = np.concatenate([v_target, self._zeros3])
            T_e, J = self._kinematics_raw(self.q_r)
            lim = self.model.limits
            res = kernels.free_pose_step(T_e, J, T, twist, self.pose_gain, self.q_r, self.q_posture,
                                         self.cfg.posture_gain, self._damping2, lim.q_min, lim.q_max, lim.dq_max,
                                         self.dt, self._dq_r)
            if res == kernels.NEEDS_BOUNDED_SOLVE:  # a position limit binds: the reference's bounded solve
                dq_r = solve_clik(self.model, self.q_r, [PoseTask(T, twist, self.pose_gain)], self.dt,
                                  posture=PostureTask(self.q_posture, self.cfg.posture_gain))
            else:
                dq_r = self._dq_r
            self._act(dq_r, dq_r)
            return
        if R_target is not None:
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R_target, p_target
            dq_r = solve_clik(self.model, self.q_r, [PoseTask(T, np.concatenate([v_target, np.zeros(3)]),
                                                              np.asarray(self.cfg.clik.Lambda))], self.dt,
                              posture=PostureTask(self.q_posture, self.cfg.posture_gain))
            self._act(dq_r, dq_r)
            return
        if self.use_kernels and not self.cfg.approach.through_admittance:  # kernels.free_step: solve_clik's bits
            T_e, J = self._kinematics_raw(self.q_r)
            lim = self.model.limits
            res = kernels.free_step(T_e, J, self.n_hat, self.cfg.clik.k, p_target, v_target, self._clik_K, self.q_r,
                                    self.q_posture, self.cfg.posture_gain, self._damping2_4, lim.q_min, lim.q_max,
                                    lim.dq_max, self.dt, self._dq_r)
            if res >= kernels.NEEDS_BOUNDED_SOLVE:  # a position limit binds (or the axis is reversed): the reference
                tasks = [AlignmentTask(self.n_hat, self.cfg.clik.k), PositionTask(p_target, v_target, self._clik_K)]
                dq_r = solve_clik(self.model, self.q_r, tasks, self.dt,
                                  posture=PostureTask(self.q_posture, self.cfg.posture_gain))
            else:
                dq_r = self._dq_r
            self._act(dq_r, dq_r)
            return
        if self.cfg.approach.through_admittance:
            # eq. 17 as published: p_e,r and ṗ_e,r from eq. 13 around the planned point (peg-tip axes)
            T_d = np.eye(4)
            T_d[:3, :3], T_d[:3, 3] = self.T_tip[:3, :3], p_target
            p_target = self.admittance.step(self.h, T_d, np.concatenate([v_target, np.zeros(3)]))[:3, 3]
            v_target = self.admittance.twist_ref[:3]
        tasks = [AlignmentTask(self.n_hat, self.cfg.clik.k), PositionTask(p_target, v_target, np.asarray(self.cfg.clik.K))]
        dq_r = solve_clik(self.model, self.q_r, tasks, self.dt,
                          posture=PostureTask(self.q_posture, self.cfg.posture_gain))
        self._act(dq_r, dq_r)  # free motion: the whole reference velocity

    def _compliant_step(self, T_des: np.ndarray, twist_des: np.ndarray | None = None,
                        ceiling: float | None = None, spin: np.ndarray | None = None) -> None:
        """In contact: eq. 13 around T_des, then eq. 20 on the reference. Eq. 20 is written out
        (``solve_clik`` with one ``PoseTask``, from one kinematics pass); when a joint limit
        would bind, ``solve_clik`` itself takes over. ``ceiling`` (m): the reference may rise at
        most this far above the surface plane (a knock on the rim must not launch the peg)."""
        if self.use_kernels:
            self._compliant_step_kernel(T_des, twist_des, ceiling, spin)
            return
        T_ref = self.admittance.step(self.h, T_des, twist_des)
        twist_ref = self.admittance.twist_ref
        if ceiling is not None and self.plane is not None:
            above = -self.plane.coordinates(T_ref[:3, 3])[2] - ceiling
            if above > 0.0:
                T_ref = T_ref.copy()
                T_ref[:3, 3] += self.n_hat * above
                twist_ref = twist_ref.copy()
                twist_ref[:3] -= (twist_ref[:3] @ self.n_hat) * self.n_hat * (twist_ref[:3] @ self.n_hat < 0)
        T_e, J = self._kinematics(self.q_r)
        # eq. 20: q̇_r = J^† (ẋ_r + Λ (x_r − x_e)), orientation error as the rotation vector of R_r R_eᵀ
        e = np.concatenate([T_ref[:3, 3] - T_e[:3, 3], so3_log(T_ref[:3, :3] @ T_e[:3, :3].T)])
        JJt = J @ J.T + self._damping2
        dq_r = J.T @ solve(JJt, twist_ref + self.pose_gain * e)
        lb, ub = joint_velocity_bounds(self.model.limits, self.q_r, self.dt)
        if not ((dq_r >= lb).all() and (dq_r <= ub).all()):
            dq_r = solve_clik(self.model, self.q_r, [PoseTask(T_ref, twist_ref, self.pose_gain)], self.dt)
        # the joint impedance gets the velocity of the planned motion only (J^† of the desired
        # twist): the filter's own reaction velocity fed forward kicks the contact into bouncing
        dq_ff = None if (twist_des is None or not self.cfg.planned_feedforward) else J.T @ solve(JJt, twist_des)
        if spin is not None:
            # the rotation search's own turn rate (rad/s, base) is fed forward: against the joint
            # impedance's damping at zero velocity, the FR3's wrist (12 N·m, D = 200 N·m·s/rad)
            # turns at most ~0.06 rad/s and a ±12° sweep at 2 Hz came out ±1°
            spin_ff = J.T @ solve(JJt, np.concatenate([np.zeros(3), spin]))
            dq_ff = spin_ff if dq_ff is None else dq_ff + spin_ff
        self._act(dq_r, dq_ff)

    def _compliant_step_kernel(self, T_des: np.ndarray, twist_des: np.ndarray | None, ceiling: float | None,
                               spin: np.ndarray | None) -> None:
        """``_compliant_step``'s numpy code above as ``kernels.compliant_step`` (the same bits)."""
        adm = self.admittance
        tw = self._zeros6 if twist_des is None else twist_des
        plane = self.plane
        has_ceiling = ceiling is not None and plane is not None
        E, origin, coef = (plane.E, plane.origin, plane.coef) if has_ceiling else self._no_plane
        T_e, J = self._kinematics_raw(self.q_r)
        lim = self.model.limits
        res, ff = kernels.compliant_step(
            self.h, T_des, tw, adm._s, adm._Ad_c, adm._Bd_c, has_ceiling, ceiling if has_ceiling else 0.0, E, origin,
            coef, self.n_hat, T_e, J, self._damping2, self.pose_gain, self.q_r, lim.q_min, lim.q_max, lim.dq_max,
            self.dt, twist_des is not None and self.cfg.planned_feedforward, self._zeros3 if spin is None else spin,
            spin is not None, self._T_ref, self._twist_ref, self._dq_r, self._dq_ff)
        adm._T_base_des, adm._twist_des, adm._T_phi_cache = T_des, tw, None  # its properties as after step()
        if res == kernels.NEEDS_BOUNDED_SOLVE:  # a position limit binds: solve_clik's bounded least squares
            dq_r = solve_clik(self.model, self.q_r, [PoseTask(self._T_ref.copy(), self._twist_ref.copy(),
                                                              self.pose_gain)], self.dt)
        else:
            dq_r = self._dq_r
        self._act(dq_r, self._dq_ff if ff else None)

    @property
    def _so3_exp(self):
        """``spatial.so3_exp``, or its compiled copy where the loop runs its kernels (the same bits)."""
        return kernels.so3_exp if self.use_kernels else so3_exp

    def _kinematics_generic(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.model.fk(q, "tool"), self.model.jacobian(q, "tool")

    def _dynamics_generic(self, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        dyn = getattr(self.model, "dynamics", None)
        if dyn is not None:
            return dyn(q, dq)
        return self.model.mass_matrix(q), self.model.coriolis(q, dq), self.model.gravity(q)

    def _check_limits(self) -> None:
        lim = self.cfg.limits
        if self.use_kernels:  # the four numbers below in one kernel
            f, m, lateral, v = kernels.limit_values(self.h_slow, self.T_tip, self.center, self.n_hat, self.v_tip)
        else:
            f, m, lateral, v = norm(self.h_slow[:3]), norm(self.h_slow[3:]), self._lateral(), norm(self.v_tip)
        if f > lim.force_N:
            raise _Failure(f"excessive_force ({f:.1f} N > {lim.force_N} N in {self.phase})")
        if m > lim.moment_Nm:
            raise _Failure(f"excessive_moment ({m:.2f} N·m > {lim.moment_Nm} N·m in {self.phase})")
        if lateral > lim.workspace_m:
            raise _Failure(f"workspace (tip {lateral * 1e3:.1f} mm from the estimated axis in {self.phase})")
        if v > lim.speed_m_s:
            raise _Failure(f"velocity ({v:.2f} m/s in {self.phase})")

    def _lateral(self) -> float:
        d = self.T_tip[:3, 3] - self.center
        return norm(d - (d @ self.n_hat) * self.n_hat)

    def _depth(self) -> float:
        """Measured tip below the surface: the plane fitted during the search, or before it the
        plane through the expected/contact point with normal n̂, m."""
        if self.plane is not None:
            return self._tip_on_plane()[2]
        memo = self._tip_memo  # (the loop and the log ask for it in the same period)
        if memo is None or memo[0] is not self.T_tip or memo[1] is not self.p_surface:
            memo = self._tip_memo = (self.T_tip, self.p_surface, None,
                                     float((self.T_tip[:3, 3] - self.p_surface) @ self.n_hat))
        return memo[3]

    def _tip_on_plane(self) -> tuple[float, float, float]:
        """``plane.coordinates`` of the measured tip: computed once per period and fit of the plane
        (the search's loop, the insertion's and the log all ask for it)."""
        plane, memo = self.plane, self._tip_memo
        if memo is None or memo[0] is not self.T_tip or memo[1] is not plane or memo[2] is not plane.coef:
            memo = self._tip_memo = (self.T_tip, plane, plane.coef, plane.coordinates(self.T_tip[:3, 3]))
        return memo[3]

    def _enter(self, phase: str, note: str = "") -> float:
        if self.timeline:
            self.timeline[-1].t_end = self.t
        self.timeline.append(PhaseRecord(phase, self.t, note=note))
        self.phase = phase
        return self.t

    def _commanded_tip(self) -> np.ndarray:
        return self.model.fk(self.q_r, "tool")

    # --- phases -------------------------------------------------------------------------------------
    def _line(self, p0: np.ndarray, p1: np.ndarray, speed: float, timeout: float, tol: float | None) -> None:
        """Free motion of the tip from p0 to p1 on a minimum-jerk straight line (eq. 17)."""
        L = float(np.linalg.norm(p1 - p0))
        T = max(1.875 * L / speed, 0.1)  # min-jerk peak speed is 1.875 L / T
        t0 = self.t
        tol_rad = np.radians(self.cfg.approach.tolerance_deg)
        # a square/rect hole: the orientation goes from the tip's own to the yaw-matched one on the same profile
        phi = None if self.R_goal is None else so3_log(self.R_goal @ self.T_tip[:3, :3].T)
        R0 = None if self.R_goal is None else self.T_tip[:3, :3].copy()
        while True:
            s, ds = min_jerk((self.t - t0) / T)
            p, v = p0 + s * (p1 - p0), (p1 - p0) * ds / T
            R_t = None if R0 is None else self._so3_exp(phi * s) @ R0
            if self.t - t0 >= T and tol is not None:
                err = np.linalg.norm(self.T_tip[:3, 3] - p1)
                ang = np.arccos(np.clip(self.T_tip[:3, 2] @ self.n_hat, -1.0, 1.0))
                if err < tol and ang < tol_rad:
                    return
            elif self.t - t0 >= T:
                return
            if self.t - t0 > T + timeout:
                raise _Failure(f"timeout (approach did not converge within {timeout} s)")
            if self.f_abs > self.cfg.approach.collision_N and self.t - t0 > 0.05:
                raise _Failure(f"unexpected_contact ({self.f_abs:.1f} N during {self.phase})")
            self._free_step(p, v, R_t)

    def _yaw_goal(self) -> np.ndarray:
        """The peg's orientation over a square/rect hole: z_e along n̂, x_e (its w side) on the
        believed hole x_axis's nearest equivalent (``yaw_match``: the least turn of the wrist)."""
        n = self.n_hat
        x = self.T_tip[:3, 0] - (self.T_tip[:3, 0] @ n) * n
        if np.linalg.norm(x) < 1e-6:  # the peg's x along n̂ (it points sideways): take its y instead
            x = self.T_tip[:3, 1] - (self.T_tip[:3, 1] @ n) * n
        x /= np.linalg.norm(x)
        self.yaw_turn = yaw_match(x, self.x_hole, n, self.symmetry)
        x = so3_exp(n * self.yaw_turn) @ x
        return np.column_stack([x, np.cross(n, x), n])

    def _approach(self) -> None:
        a = self.cfg.approach
        self._enter("approach")
        if self.symmetry:
            self.R_goal = self._yaw_goal()
        p_above = self.center - self.n_hat * a.above_m
        p_standoff = self.center - self.n_hat * a.standoff_m
        if a.through_admittance:  # eq. 13 drives the approach: its wrench must read zero at rest first
            p0, t0 = self.T_tip[:3, 3].copy(), self.t
            while self.t - t0 < a.settle_s:
                self._free_step(p0, np.zeros(3), None)
            self.observer.rezero()
            self.admittance.reset()
        self._line(self.T_tip[:3, 3].copy(), p_above, a.speed_m_s, a.timeout_s, tol=None)
        self._line(p_above, p_standoff, a.final_speed_m_s, a.timeout_s, tol=a.tolerance_m)
        t0 = self.t  # settle, then re-zero the observer: the residual of the still arm becomes the bias
        while self.t - t0 < a.settle_s:
            self._free_step(p_standoff, np.zeros(3), self.R_goal)
        self.observer.rezero()
        self.admittance.reset()

    def _contact(self) -> None:
        """Guarded descent along n̂ under the admittance until the force along n̂ says contact."""
        c = self.cfg.contact
        t0 = self._enter("contact")
        T0 = self._commanded_tip()
        self.T_start = T0
        self.p_surface = self.center.copy()  # the expected surface, until contact says otherwise
        travel_max = self.cfg.approach.standoff_m + c.overtravel_m
        ramp = 0.05
        count = 0
        while True:
            tau = self.t - t0
            s = c.speed_m_s * (tau**2 / (2 * ramp) if tau < ramp else tau - ramp / 2)
            v = c.speed_m_s * min(tau / ramp, 1.0)
            T_des = T0.copy()
            T_des[:3, 3] += self.n_hat * s
            count = count + 1 if self.f_n > c.threshold_N else 0
            if count >= c.n_confirm:
                self.p_surface = self.T_tip[:3, 3].copy()
                self.s_contact, self.T_contact_des = s, T_des
                return
            if s > travel_max:
                # no surface where one was expected: either the peg went straight into the bore,
                # or there is nothing there — a sideways probe tells (the bore's wall pushes back)
                self.s_contact, self.T_contact_des = s, T_des
                if self._probe_bore(T_des):
                    raise _HoleFound()
                raise _Failure(f"no_contact (descended {s * 1e3:.1f} mm along the estimated axis, "
                               "no wall sideways)")
            if tau > c.timeout_s:
                raise _Failure("timeout (contact)")
            self._check_limits()
            twist = np.concatenate([self.n_hat * v, np.zeros(3)])
            self._compliant_step(T_des, twist)

    def _probe_bore(self, T_des: np.ndarray) -> bool:
        """Move the desired ``probe_m`` sideways along x_e and back; True when the estimated
        lateral force exceeds ``threshold_N`` on the way (a wall: the peg is in the bore)."""
        c = self.cfg.contact
        t0, T_half = self.t, 0.15
        ex = T_des[:3, 0]
        while self.t - t0 < 2 * T_half:
            s = min_jerk(min((self.t - t0) / T_half, 2.0 - (self.t - t0) / T_half))[0] * c.probe_m
            lateral = float(-self.h[:3] @ ex)  # the wall pushes the peg back, against +x_e
            if lateral > c.threshold_N:
                return True
            self._check_limits()
            T = T_des.copy()
            T[:3, 3] += ex * s
            self._compliant_step(T)
        return False

    def _pattern(self, tau: float) -> np.ndarray:
        """The pattern's offset (2,) at its own clock τ, from a table computed once per search
        (τ advances in whole periods; the spiral's arc-length inversion is too slow per step)."""
        k = int(round(tau / self.dt))
        if self._pattern_table is None or k >= len(self._pattern_table):
            sc = self.cfg.search
            taus = np.arange(0, int(round((sc.timeout_s + 1.0) / self.dt)) + max(k, 0) + 1) * self.dt
            if sc.pattern == "lissajous":
                self._pattern_table = lissajous(taus, sc.lissajous)
            else:  # out to the outer radius, back in along the same path, and out again
                T = sc.spiral.duration_s()
                phase = np.mod(taus, 2 * T)
                self._pattern_table = spiral(np.where(phase <= T, phase, 2 * T - phase), sc.spiral)
        return self._pattern_table[k]

    def _search(self) -> float:
        """Slide along the pattern, pressing; return the time of hole detection.

        The tip's drop is measured against the surface plane fitted to the tip's own path while it
        slides (the estimated axis may be off by a few degrees: over the pattern that is tenths of a
        millimetre). A small drop pauses the pattern and lets the desired follow the tip sideways,
        so the chamfer can centre the peg on the hole; a drop of ``drop_m`` is the hole."""
        sc = self.cfg.search
        t0 = self._enter("search")
        k_z = self.cfg.admittance.K_p[2]
        press = sc.press_force_N / k_z
        T_c = self.T_contact_des
        ex, ey = T_c[:3, 0], T_c[:3, 1]
        self.plane = SurfacePlane(self.p_surface, ex, ey, self.n_hat)
        s_press = 0.0
        tau = 0.0  # the pattern's own clock: it stops while a suspected hole is probed
        pause = cooldown = best = t_best = 0.0
        w = 0.0  # 0: the desired follows the pattern; 1: it follows the tip sideways
        gap = 0.0  # how long the suspicion has been gone within a pause episode
        count = low = 0
        settled = False
        xy_prev, tau_prev, xy_pause = np.zeros(2), -1.0, np.zeros(2)
        xy_global = np.zeros(2)
        local, n_local = None, 0  # [centre (2,), clock (s), where the pattern was] of a local look
        local_T = sc.local_spiral.duration_s()
        R_target = None  # the orientation flush with the fitted surface, once the fit is good
        tabu: list[np.ndarray] = []  # where pauses found nothing (plane coordinates, m)
        realigned = False
        # a square/rect hole (``yaw_search_deg`` > 0): the rotation search about n̂
        # (search.yaw_oscillation) runs on its own clock for one period at the contact point (the
        # likeliest place; the pattern waits) and then only while a pause holds the pattern over a
        # dip (a peg caught on the rim by its yaw dips there, partly in), held once the peg goes in;
        # a pause lasts at least one period. While the pattern slides the yaw stays put: turning
        # during the slide cost the xy search (±3° at 0.2 mm: 8 of 12 inserted against 12 of 12)
        yaw_amp = np.radians(self.cfg.yaw_search_deg) if self.symmetry else 0.0
        f_yaw = self.cfg.yaw_search_hz
        t_yaw, psi = 0.0, 0.0
        pause_s = max(sc.pause_s, 1.0 / f_yaw) if yaw_amp > 0.0 else sc.pause_s
        sweep_s = 1.0 / f_yaw if yaw_amp > 0.0 else 0.0
        # yaw stations (a yaw uncertainty beyond a few degrees: the peg, turned off the hole's yaw, dips
        # nowhere, so no pause would start a sweep): the spiral stops every ``yaw_station_m`` of its path,
        # out to ``yaw_station_radius_m``, for one sweep
        st_step = self.cfg.yaw_station_m if yaw_amp > 0.0 and sc.pattern == "spiral" else None
        st_radius = min(self.cfg.yaw_station_radius_m or 0.0, sc.spiral.max_radius_m)
        st_path = spiral_path_m(st_radius, sc.spiral.pitch_m) if st_step and st_radius > 0.0 else 0.0
        st_next, st_hold = (st_step or 0.0), 0.0
        while True:
            x, y, depth = self._tip_on_plane()
            if not settled and s_press >= press and tau >= sc.ramp_s:
                # the press has built up: a slightly compliant surface has given way a little
                # under it; that is no drop — the surface is where the tip rests now
                settled = True
                if abs(depth) < 0.5 * sc.drop_m:
                    self.plane = SurfacePlane(self.T_tip[:3, 3], ex, ey, self.n_hat)
                    x, y, depth = self._tip_on_plane()
            if R_target is not None and not realigned:
                depth = min(depth, 0.0)  # turning flush: the tip settles, that is no drop
            count = count + 1 if depth > sc.drop_m else 0
            if count >= sc.n_confirm:
                return self.t
            # a possible hole: the tip dips, or the surface under it gives way (the force along
            # n̂ collapses while sliding, ~20 ms before the dip shows)
            f_press = k_z * s_press  # the press force built up so far
            # (a force that collapses while the tip lifts is a bounce, not a hole)
            suspect = depth > sc.pause_drop_m or (f_press > 2 * self.cfg.contact.threshold_N and depth > -2e-5
                                                   and self.f_n < sc.pause_force_ratio * f_press)
            # where a pause already looked and found no hole, a new one is not worth the time (a peg
            # straddling the rim dips at every step: the pattern would never run)
            if suspect and pause == 0.0 and tabu and min(norm(np.array([x, y]) - q) for q in tabu) < sc.tabu_m:
                suspect = False
            # a pause episode lasts pause_s, longer while the peg keeps going down (at most 1 s);
            # after one the pattern runs at least cooldown_s before the next
            # a pause episode rides over short gaps in the suspicion (a bouncing peg's impacts: the
            # force comes back for ~20 ms at a time), so it runs to its end instead of restarting, and
            # over any gap while the tip is still sinking (a sharp peg's edge going in: the force is back
            # long before the dip reaches pause_drop_m)
            sinking = (sc.pause_hold_sinking and pause > 0.0 and depth > 0.3 * sc.pause_drop_m
                       and self.t - t_best < 0.05)
            held = suspect or (pause > 0.0 and (gap < sc.pause_gap_s or sinking))
            gap = 0.0 if suspect else gap + self.dt
            if held and cooldown <= 0.0:
                if pause == 0.0:
                    best, t_best = depth, self.t
                elif depth > best + 2e-5:
                    best, t_best = depth, self.t
                pause += self.dt
                progressing = depth > sc.pause_drop_m and self.t - t_best < 0.1
                if pause > 1.0 or (pause > pause_s and not progressing):
                    pause, cooldown = 0.0, sc.cooldown_s
                    tabu.append(xy_pause.copy())
                    if best > sc.pause_drop_m and n_local < sc.local_max and local is None:
                        # the peg dipped but did not go in: the hole is within a millimetre or so;
                        # look there on a small, slow spiral before the pattern goes on
                        local, n_local = [xy_pause.copy(), 0.0, xy_global.copy()], n_local + 1
            else:
                pause = 0.0
                cooldown -= self.dt
            if pause > 0.0:  # possible hole: hold the pattern, relax sideways, let it drop
                if w == 0.0:
                    xy_pause = np.array([x, y])
                w = min(w + self.dt / 0.005, 1.0)
            else:
                if local is not None:
                    local[1] += self.dt  # the local spiral's clock
                elif st_hold > 0.0:  # a yaw station: the pattern waits for its sweep
                    st_hold -= self.dt
                elif self.t - t0 >= sweep_s:  # (the pattern waits for the first yaw sweeps)
                    tau += self.dt
                    if st_step and st_next <= st_path and tau * sc.spiral.speed_m_s >= st_next:
                        st_hold, st_next = sweep_s, st_next + st_step
                w = max(w - self.dt / 0.05, 0.0)
            pressing = self.f_n > 0.5 * sc.press_force_N
            if pressing and not suspect and w == 0.0 and tau > sc.ramp_s:
                self.plane.add(self.T_tip[:3, 3])
            low = low + 1 if self.f_n < sc.lost_contact_N and depth < sc.pause_drop_m and self.t - t0 > 0.3 else 0
            if low * self.dt > sc.lost_contact_s:
                raise _Failure(f"lost_contact (estimated force along the axis below {sc.lost_contact_N} N "
                               f"for {sc.lost_contact_s} s during search)")
            if self.t - t0 > sc.timeout_s:
                raise _Failure(f"timeout (search, {sc.timeout_s} s)")
            self._check_limits()
            # (the first yaw sweep may press lighter: a peg dragged round on its corners walks off the spot)
            sweeping = yaw_amp > 0.0 and (self.t - t0 < sweep_s or st_hold > 0.0)
            cap = press * self.cfg.yaw_sweep_press_ratio if sweeping else press
            s_press = min(s_press + press * self.dt / sc.press_ramp_s, cap)
            ramp = min(tau / sc.ramp_s, 1.0)
            xy = xy_global = self._pattern(tau) * ramp
            if local is not None:  # around the dip, then back to the pattern within 0.15 s
                lt = local[1]
                if lt <= local_T:
                    xy = local[0] + spiral(lt, sc.local_spiral)
                elif lt <= local_T + 0.15:
                    b = min_jerk((lt - local_T) / 0.15)[0]
                    xy = (1 - b) * (local[0] + spiral(local_T, sc.local_spiral)) + b * xy_global
                else:
                    local = None
            moving = tau_prev != tau or local is not None
            v_xy = (xy - xy_prev) / self.dt if moving else np.zeros(2)
            xy_prev, tau_prev = xy, tau
            if w > 0.0:  # the desired onto the tip (within 1.5 mm of where the pause began)
                tip_xy = np.array([x, y])
                off = tip_xy - xy_pause
                r_off = norm(off)
                if r_off > 0.0015:
                    tip_xy = xy_pause + off * (0.0015 / r_off)
                xy = xy + w * (tip_xy - xy)
            if sc.align_to_surface and R_target is None and self.plane.well_posed():
                # the fitted surface says how the estimated axis is tilted: turn the peg flush with
                # it (a tilted face dips its low edge into the hole and hooks the far wall)
                n_fit = self.plane.normal()
                R_target = rotation_between(T_c[:3, 2], n_fit) @ T_c[:3, :3]
                phi_align, t_align = so3_log(T_c[:3, :3].T @ R_target), self.t
                self.n_surface = n_fit
            T_des = T_c.copy()
            if R_target is not None:
                T_des[:3, :3] = T_c[:3, :3] @ self._so3_exp(phi_align * min_jerk((self.t - t_align) / 0.3)[0])
                if not realigned and self.t - t_align > 0.4:
                    # turned flush: the tip rests a little lower (the face's low edge no longer
                    # holds it up) — measure the surface afresh from here
                    realigned = True
                    self.plane = SurfacePlane(self.T_tip[:3, 3], ex, ey, self.n_hat)
            spin = None
            if yaw_amp > 0.0:  # the rotation search: ψ(t) about n̂, its turn rate fed forward
                if (self.t - t0 < sweep_s or pause > 0.0 or st_hold > 0.0) and depth < 0.5 * sc.drop_m:
                    t_yaw += self.dt
                psi_prev, psi = psi, float(yaw_oscillation(t_yaw, yaw_amp, f_yaw, ramp_s=0.25 / f_yaw))
                T_des[:3, :3] = so3_exp(self.n_hat * psi) @ T_des[:3, :3]
                spin = self.n_hat * ((psi - psi_prev) / self.dt)
            # eq. 19 in the x_e–y_e plane, F / K_z under the surface (while pausing over a possible
            # hole, as deep under the tip: the press follows the peg down)
            omega = self._zeros3 if spin is None else spin
            if self.use_kernels:  # the numpy lines below in one kernel
                twist = kernels.search_desired(T_des, ex, ey, self.n_hat, xy, s_press + w * max(depth, 0.0), w,
                                               v_xy, omega)
            else:
                T_des[:3, 3] += ex * xy[0] + ey * xy[1] + self.n_hat * (s_press + w * max(depth, 0.0))
                v = (1.0 - w) * (ex * v_xy[0] + ey * v_xy[1])
                twist = np.concatenate([v, omega])
            self.R_search = T_des[:3, :3]
            self._compliant_step(T_des, twist, ceiling=sc.ceiling_m, spin=spin)

    def _engage_and_insert(self) -> float:
        """Hole detected: +engage_m at once, then depth_m along the estimated axis (seed 4.4; the
        hole's plan sets both, the seed's 7 mm when none did) —
        or, once the search has measured the surface, along its normal (``align_to_surface``)."""
        ic = self.cfg.insert.seed_resolved()
        k_z = self.cfg.admittance.K_p[2]
        push = ic.push_force_N / k_z
        self._enter("engage")
        if self.admittance is not self._insert_admittance:  # softer in rotation: the peg aligns
            self.admittance = self._insert_admittance
            self.admittance.reset()
        # the desired: laterally where the peg is now, oriented as the search left it, depth below
        T0 = self.T_contact_des.copy()
        if self.R_search is not None:
            T0[:3, :3] = self.R_search
        n_in = T0[:3, 2]  # the insertion direction: the peg's axis
        d_lat = self.T_tip[:3, 3] - self.p_surface
        T0[:3, 3] = self.p_surface + d_lat - (d_lat @ self.n_hat) * self.n_hat
        depth0 = max(self._depth(), 0.0)
        # +engage_m now, then depth_m more, from the depth where a search detects the hole
        target = max(depth0 + ic.engage_m, self.cfg.search.drop_m + ic.engage_m + ic.depth_m)
        t0 = self.t
        T_move = 0.05 + max(1.875 * (ic.engage_m + ic.depth_m) / ic.speed_m_s, 0.1)
        best, t_best = self._depth(), self.t
        entered_insert = False
        while True:
            tau = self.t - t0
            if not entered_insert and self._depth() >= depth0 + ic.engage_m - ic.tolerance_m:
                self._enter("insert")
                entered_insert = True
            # +engage at once (a fast ramp), then the rest on a minimum-jerk ramp
            s_eng = min(tau / 0.05, 1.0) * ic.engage_m
            s_ins, ds_ins = min_jerk((tau - 0.05) / (T_move - 0.05))
            s = depth0 + s_eng + s_ins * ic.depth_m
            v = ds_ins * ic.depth_m / (T_move - 0.05) if tau > 0.05 else ic.engage_m / 0.05
            depth = self._depth()
            if depth > best + 1e-4:
                best, t_best = depth, self.t
            if depth >= target - ic.tolerance_m and tau >= T_move:
                if not entered_insert:
                    self._enter("insert")
                return depth
            stuck, late = tau > T_move and self.t - t_best > ic.jam_s, tau > ic.timeout_s
            if (stuck or late) and depth >= ic.seated_m:  # short of the target, past what the task asks: seated
                self.timeline[-1].note = f"stopped at {depth * 1e3:.1f} mm of {target * 1e3:.1f} mm (seated)"
                return depth
            if stuck:
                raise _Failure(f"jammed (stuck at {depth * 1e3:.1f} mm of {target * 1e3:.1f} mm)")
            if late:
                raise _Failure(f"timeout (insert, at {depth * 1e3:.1f} mm of {target * 1e3:.1f} mm)")
            self._check_limits()
            T_des = T0.copy()
            # the desired leads by F/K_z to push through wall friction, not past the target; a peg still
            # short of it LATE_PUSH_S after the ramp (a tight, rough bore: the spring's push fades as the
            # peg creeps towards a desired held at the target) gets the whole push back, the desired
            # going on to the target + F/K_z over 0.1 s (the loop stops at the target)
            s_des = s + min(tau / 0.1, 1.0) * push
            late_s = tau - T_move - LATE_PUSH_S
            cap = target if late_s < 0.0 else target + min(late_s / 0.1, 1.0) * push
            if s_des >= cap:
                s_des, v = cap, 0.0
            T_des[:3, 3] += n_in * s_des
            self._compliant_step(T_des, np.concatenate([n_in * v, np.zeros(3)]))

    def _release(self) -> None:
        rc = self.cfg.release
        t0 = self._enter("release")
        T_hold = self.T_tip.copy()  # desired = where the peg is: the admittance relaxes the push
        while self.t - t0 < rc.relax_s:
            self._compliant_step(T_hold)
        self.robot.release()
        self.observer.rezero()  # the peg's weight left the hand
        t1 = self.t
        while self.t - t1 < rc.open_s:
            self._compliant_step(T_hold)
        if rc.open_s >= self.cfg.rezero_window * self.dt:
            # and once the hand has let go: the model still carries the peg, so its weight now reads
            # as a force (2.9 N for a 31 mm steel peg, above retract.clear_N: "still in contact")
            self.observer.rezero()

    def _retract(self) -> bool:
        """Back out along the estimated axis, compliant, to the safe pose; True when out of
        contact there."""
        rc = self.cfg.retract
        t0 = self._enter("retract")
        T0 = self._commanded_tip()
        T_move = max(1.875 * rc.distance_m / rc.speed_m_s, 0.2)
        while True:
            tau = self.t - t0
            s, ds = min_jerk(tau / T_move)
            T_des = T0.copy()
            T_des[:3, 3] -= self.n_hat * (s * rc.distance_m)
            v = -self.n_hat * ds * rc.distance_m / T_move
            if tau >= T_move + 0.1 and self.f_abs < rc.clear_N:
                return True
            if tau > T_move + rc.timeout_s:
                return False
            self._compliant_step(T_des, np.concatenate([v, np.zeros(3)]))

    # --- the state machine ---------------------------------------------------------------------------
    def run(self) -> SkillResult:
        s = self.robot.state()
        if self.use_kernels:
            # the kernels are compiled for float64, C-ordered, writable joint vectors (a robot that gives
            # others runs the numpy code: a new specialization would compile inside the 1 kHz loop), and
            # loaded from numba's cache (or compiled) here, before the first period, not in it
            self.use_kernels = all(isinstance(x, np.ndarray) and x.dtype == np.float64 and x.ndim == 1
                                   and x.flags.c_contiguous and x.flags.writeable for x in (s.q, s.dq, s.tau_J))
            if self.use_kernels:
                kernels.warm_up()
        self.observer.reset(s.q, s.dq)  # the interface's state checked once here (shapes, finite);
        check_joint_vector(s.tau_J, self.model.nq, "tau_J")  # per step, robot.command refuses a NaN
        self.q_r = s.q.copy()
        self.q_posture = s.q.copy()
        self.robot.command(self.q_r, np.zeros_like(self.q_r))
        self._sense()
        failure = None
        search_s = depth = float("nan")
        try:
            self._approach()
            try:
                self._contact()
                t_found = self._search()
                search_s = t_found - self.timeline[-1].t_start
            except _HoleFound:
                search_s = 0.0
            depth = self._engage_and_insert()
            self._release()
        except _Failure as f:
            failure = f.reason
            if self.timeline:
                self.timeline[-1].note = f.reason
        retracted = self._retract()
        if not retracted and failure is None:
            failure = "retract (still in contact at the safe pose)"
        self._enter("done")
        self.timeline[-1].t_end = self.t
        self.timeline.pop()
        return SkillResult(success=failure is None, failure_reason=failure, timeline=self.timeline,
                           search_s=search_s, depth_m=depth,
                           peak_force_N=float(np.max(self.log.f_abs)) if self.log.f_abs else 0.0,
                           log=self.log, retracted=retracted, periods_slipped=self.periods_slipped)


def _yaw_stiff(gains, k_yaw: float):
    """The gains with the stiffness about the peg's own axis (the 6th entry) set to ``k_yaw``."""
    K = list(gains.K_p)
    K[5] = float(k_yaw)
    return gains.model_copy(update={"K_p": tuple(K)})


class _HoleFound(Exception):
    """The guarded descent went straight into the hole (no search needed)."""
