"""Closed-loop inverse kinematics (seed section 4.2–4.4): tasks as small objects, the solve as a
plain function.

* ``AlignmentTask`` — σ_a = (z_e − n̂)ᵀ(z_e − n̂) (eq. 15), J_a = 2(n̂ − z_e)ᵀ S(z_e) J_o (eq. 16),
  commanded rate −k σ_a;
* ``PositionTask`` — p_e with J_p, commanded rate ṗ_r + K (p_r − p_e) (eq. 17);
* ``PoseTask`` — the full peg pose for search and insertion (eq. 20): ẋ_r + Λ (x_r − x_e), with
  the orientation error as the rotation vector of R_r R_eᵀ (singularity-free, as the admittance
  filter's), so the geometric Jacobian replaces eq. 20's T_A(φ) J;
* ``PostureTask`` — optional, resolved in the null space of the others (the FR3 has 7 joints).

``solve_clik`` stacks the tasks into one damped least-squares problem. When the tasks do not
conflict in the sense of eq. 18 (J_p J_a^† = 0, J_a J_p^† = 0) the stacked solution *is* eq. 17's
sum of pseudo-inverses; when they do — generally the case at the FR3's peg tip, see
``check_conflict`` — the stacked solve still meets every task rate exactly as long as the stacked
Jacobian keeps full row rank, whereas eq. 17's sum lets each task disturb the other
(``method="sum"`` keeps the literal eq. 17). Joint position and velocity limits are bounds on q̇.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.optimize import lsq_linear

from peghole.control.linalg import solve
from peghole.errors import ControlError
from peghole.robots.model import JointLimits, RobotModel, check_joint_vector
from peghole.spatial import checked_pose, skew, so3_log


class ClikGains(BaseModel):
    """CLIK gains of seed Table 1 (1/s)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    K: tuple[float, float, float] = Field((150.0, 150.0, 150.0), description="position task (eq. 17), 1/s")
    Lambda: tuple[float, float, float, float, float, float] = Field(
        (150.0, 150.0, 150.0, 30.0, 30.0, 30.0), description="pose task (eq. 20): linear then angular, 1/s")
    k: float = Field(5.0, gt=0.0, description="alignment task (eq. 17), 1/s")


class Task(Protocol):
    """A task contributes rows ``J q̇ = rhs`` to the CLIK problem."""

    def rows(self, model: RobotModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


def _unit(v: np.ndarray, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n < 1e-9:
        raise ControlError(f"{name} must be a finite non-zero 3-vector, got {v}")
    return v / n


def _vec(v, n: int, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    v = v.copy() if v.shape == (n,) else np.broadcast_to(v, (n,)).copy()
    if not math.isfinite(float(v @ v)) and not np.isfinite(v).all():
        raise ControlError(f"{name} must be finite, got {v}")
    return v


@dataclass
class PositionTask:
    """Move the frame's origin to ``target_p`` (base, m) with feedforward ``target_v`` (m/s)."""

    target_p: np.ndarray
    target_v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gain: np.ndarray | float = field(default_factory=lambda: np.array(ClikGains().K))
    frame: str = "tool"

    def error(self, model: RobotModel, q: np.ndarray) -> np.ndarray:
        """p_r − p_e (3,), m."""
        return _vec(self.target_p, 3, "PositionTask.target_p") - model.fk(q, self.frame)[:3, 3]

    def rows(self, model: RobotModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        J_p = model.jacobian(q, self.frame)[:3]
        # eq. 17, second term: ṗ_r + K (p_r − p_e)
        return J_p, _vec(self.target_v, 3, "target_v") + _vec(self.gain, 3, "gain") * self.error(model, q)


@dataclass
class AlignmentTask:
    """Align the frame's z axis (the peg axis z_e) with the hole axis ``axis`` (n̂, base)."""

    axis: np.ndarray
    gain: float = ClikGains().k
    frame: str = "tool"

    def sigma(self, model: RobotModel, q: np.ndarray) -> float:
        """eq. 15: σ_a = (z_e − n̂)ᵀ (z_e − n̂) ∈ [0, 4]."""
        d = model.fk(q, self.frame)[:3, 2] - _unit(self.axis, "AlignmentTask.axis")
        return float(d @ d)

    def jacobian(self, model: RobotModel, q: np.ndarray) -> np.ndarray:
        """eq. 16: J_a = 2 (n̂ − z_e)ᵀ S(z_e) J_o, (1, nq)."""
        z_e = model.fk(q, self.frame)[:3, 2]
        n_hat = _unit(self.axis, "AlignmentTask.axis")
        if z_e @ n_hat < -0.999:
            raise ControlError("the peg axis points against the hole axis n̂ (σ_a ≈ 4, where eq. 16 vanishes); "
                               "check n̂'s sign (it points into the surface, like the peg) or pre-rotate the peg")
        J_o = model.jacobian(q, self.frame)[3:]
        return (2.0 * (n_hat - z_e) @ skew(z_e) @ J_o)[None, :]

    def rows(self, model: RobotModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # eq. 17, first term: J_a q̇ = −k σ_a
        return self.jacobian(model, q), np.array([-self.gain * self.sigma(model, q)])


@dataclass
class PoseTask:
    """Track the reference pose ``T_base_ref`` (the admittance filter's output) with feedforward
    twist ``twist_ref`` (6,) [v; ω] base-aligned — eq. 20."""

    T_base_ref: np.ndarray
    twist_ref: np.ndarray = field(default_factory=lambda: np.zeros(6))
    gain: np.ndarray | float = field(default_factory=lambda: np.array(ClikGains().Lambda))
    frame: str = "tool"

    def error(self, model: RobotModel, q: np.ndarray) -> np.ndarray:
        """x_r − x_e (6,): [p_r − p_e (m); rotation vector of R_r R_eᵀ (rad)], base axes."""
        T_r = checked_pose(self.T_base_ref, "PoseTask.T_base_ref")
        T_e = model.fk(q, self.frame)
        e_o = so3_log(T_r[:3, :3] @ T_e[:3, :3].T)
        return np.concatenate([T_r[:3, 3] - T_e[:3, 3], e_o])

    def rows(self, model: RobotModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # eq. 20: ẋ_r + Λ (x_r − x_e)
        return model.jacobian(q, self.frame), (_vec(self.twist_ref, 6, "twist_ref")
                                               + _vec(self.gain, 6, "gain") * self.error(model, q))


@dataclass
class PostureTask:
    """Pull the joints towards ``q_target`` at ``gain`` (1/s) in the other tasks' null space."""

    q_target: np.ndarray
    gain: float = 1.0

    def rows(self, model: RobotModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.eye(model.nq), self.gain * (check_joint_vector(self.q_target, model.nq, "q_target") - q)


@lru_cache(maxsize=16)
def _eye(n: int) -> np.ndarray:
    eye = np.eye(n)
    eye.setflags(write=False)
    return eye


def damped_pinv(J: np.ndarray, damping: float) -> np.ndarray:
    """Right pseudo-inverse Jᵀ (J Jᵀ + λ² I)⁻¹ (λ = 0: the Moore–Penrose one)."""
    if damping == 0.0:
        return np.linalg.pinv(J)
    return J.T @ np.linalg.inv(J @ J.T + damping**2 * np.eye(J.shape[0]))


@dataclass(frozen=True)
class ConflictReport:
    """eq. 18 for a pair of tasks. ``residual_12 = ‖J₁ J₂^†‖`` (how much task 2's command moves
    task 1), ``residual_21 = ‖J₂ J₁^†‖``; ``coupling`` the cosine of the smallest angle between
    their row spaces (0: eq. 18 holds; 1: a shared direction); ``achievable``: the stacked
    Jacobian has full row rank, so one q̇ meets both."""

    residual_12: float
    residual_21: float
    coupling: float
    achievable: bool

    @property
    def decoupled(self) -> bool:
        return self.coupling < 1e-6


def check_conflict(model: RobotModel, q: np.ndarray, task_1: Task, task_2: Task,
                   rank_tol: float = 1e-6) -> ConflictReport:
    """The eq. 18 check for two tasks at q."""
    q = check_joint_vector(q, model.nq)
    J1, _ = task_1.rows(model, q)
    J2, _ = task_2.rows(model, q)
    # eq. 18: J_1 J_2^† = 0 and J_2 J_1^† = 0
    r12 = float(np.linalg.norm(J1 @ np.linalg.pinv(J2), 2))
    r21 = float(np.linalg.norm(J2 @ np.linalg.pinv(J1), 2))
    Q1, Q2 = _row_basis(J1, rank_tol), _row_basis(J2, rank_tol)
    coupling = float(np.linalg.norm(Q1.T @ Q2, 2)) if Q1.size and Q2.size else 0.0
    s = np.linalg.svd(np.vstack([J1, J2]), compute_uv=False)
    achievable = bool(s[-1] > rank_tol * max(s[0], 1e-12)) if J1.shape[0] + J2.shape[0] <= J1.shape[1] else False
    return ConflictReport(r12, r21, coupling, achievable)


def _row_basis(J: np.ndarray, tol: float) -> np.ndarray:
    """Orthonormal basis (nq, r) of J's row space."""
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    return Vt[s > tol * max(s.max(initial=0.0), 1e-12)].T


def joint_velocity_bounds(limits: JointLimits, q: np.ndarray, dt: float,
                          position_gain: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on q̇ (rad/s): the velocity limits, and at most ``position_gain`` of the distance
    to each position limit per step (so limits are approached geometrically, never crossed)."""
    lb = np.maximum(-limits.dq_max, position_gain * (limits.q_min - q) / dt)
    ub = np.minimum(limits.dq_max, position_gain * (limits.q_max - q) / dt)
    return lb, np.maximum(ub, lb)


def solve_clik(model: RobotModel, q: np.ndarray, tasks: list[Task], dt: float, *,
               method: Literal["stack", "sum"] = "stack", damping: float = 1e-3,
               posture: PostureTask | None = None, limits: JointLimits | None | Literal[False] = None,
               position_gain: float = 0.5) -> np.ndarray:
    """Joint-velocity reference q̇_r (nq,) rad/s for one period ``dt`` (s).

    ``method="stack"``: one damped least-squares over all task rows (eq. 17/20, conflict-safe);
    ``"sum"``: Σ J_i^† rhs_i, eq. 17 as written. ``posture`` acts in the tasks' null space.
    ``limits``: the model's limits by default, ``False`` for none. Integrate q_r += q̇_r dt.
    """
    q = check_joint_vector(q, model.nq)
    if not dt > 0.0:
        raise ControlError(f"solve_clik dt={dt} s must be positive (the control period)")
    if not tasks:
        raise ControlError("solve_clik needs at least one task (e.g. PositionTask and AlignmentTask)")
    rows = [task.rows(model, q) for task in tasks]
    J = rows[0][0] if len(rows) == 1 else np.vstack([r[0] for r in rows])
    rhs = rows[0][1] if len(rows) == 1 else np.concatenate([r[1] for r in rows])
    if method == "stack":  # damped_pinv(J) @ rhs, as one solve
        dq = J.T @ solve(J @ J.T + damping**2 * _eye(J.shape[0]), rhs)
    elif method == "sum":  # eq. 17: q̇_r = J_a^†(−k σ_a) + J_p^†(ṗ_r + K (p_r − p_e))
        dq = sum(damped_pinv(Ji, damping) @ ri for Ji, ri in rows)
    else:
        raise ControlError(f"solve_clik method={method!r}; use 'stack' or 'sum'")
    if posture is not None:  # secondary: posture projected into the null space of all tasks
        N = np.eye(model.nq) - np.linalg.pinv(J) @ J
        dq = dq + N @ posture.rows(model, q)[1]
    if limits is False:
        return dq
    lim = limits or model.limits
    lb, ub = joint_velocity_bounds(lim, q, dt, position_gain)
    if (dq >= lb).all() and (dq <= ub).all():
        return dq
    # only velocity limits bind: slow every joint alike, which keeps every task's direction
    over = np.abs(dq) > lim.dq_max
    if over.any():
        scaled = dq * float(np.min(lim.dq_max[over] / np.abs(dq[over])))
        if np.all(scaled >= lb) and np.all(scaled <= ub):
            return scaled
    # a position limit binds: let the other joints take over (bounded damped least squares)
    A = np.vstack([J, damping * np.eye(model.nq)])
    b = np.concatenate([rhs, np.zeros(model.nq)])
    if posture is not None:
        w = 1e-2
        A = np.vstack([A, w * np.eye(model.nq)])
        b = np.concatenate([b, w * posture.rows(model, q)[1]])
    return lsq_linear(A, b, bounds=(lb, ub), method="bvls").x
