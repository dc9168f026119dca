"""Free motion between configurations: inverse kinematics and joint-space point-to-point moves
within the FR3's velocity and acceleration limits — pure functions over numpy arrays.

* ``ik`` — a pose of any frame from a seed configuration, by iterating the CLIK pose task
  (eq. 20 with no reference velocity) with a posture task in its null space and the joint limits;
* ``move_duration`` — the shortest minimum-jerk duration that keeps every joint within
  ``speed_factor`` of its velocity and acceleration limits (peak speed 1.875 Δ/T, peak
  acceleration 5.7735 Δ/T² of the quintic);
* ``joint_move`` — q(t), q̇(t) of that quintic, for streaming to a 1 kHz joint interface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole.control.clik import PoseTask, PostureTask, solve_clik
from peghole.control.surface import min_jerk
from peghole.errors import ControlError
from peghole.robots.model import JointLimits, RobotModel

#: peak speed and peak acceleration of the minimum-jerk quintic over a unit move in unit time
_V_PEAK, _A_PEAK = 1.875, 5.773502691896258


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray
    position_error_m: float
    angle_error_deg: float
    converged: bool


def ik(model: RobotModel, T_base_target: np.ndarray, q_seed: np.ndarray, *, frame: str = "tool",
       q_posture: np.ndarray | None = None, iterations: int = 400, tol_m: float = 1e-4,
       tol_deg: float = 0.05) -> IKResult:
    """q with ``frame`` at ``T_base_target``: CLIK (eq. 20, ẋ_r = 0) iterated from ``q_seed``.

    Converged when within ``tol_m`` and ``tol_deg``; an unreachable pose returns the closest
    configuration found with ``converged=False`` (the caller decides what that means)."""
    q = np.asarray(q_seed, dtype=np.float64).copy()
    posture = PostureTask(q.copy() if q_posture is None else np.asarray(q_posture, float), 0.5)
    task = PoseTask(np.asarray(T_base_target, float), gain=np.full(6, 20.0), frame=frame)
    dt = 0.02  # a fictitious period: 20/s × 0.02 s = 40 % of the error per iteration
    for _ in range(iterations):
        e = task.error(model, q)
        if np.linalg.norm(e[:3]) < tol_m and np.degrees(np.linalg.norm(e[3:])) < tol_deg:
            break
        q = q + dt * solve_clik(model, q, [task], dt, posture=posture)
    e = task.error(model, q)
    p_err, a_err = float(np.linalg.norm(e[:3])), float(np.degrees(np.linalg.norm(e[3:])))
    return IKResult(q, p_err, a_err, bool(p_err < tol_m and a_err < tol_deg))


def joint_margin_rad(model: RobotModel, q: np.ndarray) -> float:
    """How close (rad) the nearest joint of ``q`` comes to its position limits (negative: beyond)."""
    lim = model.limits
    q = np.asarray(q, dtype=np.float64)
    return float(min(np.min(q - lim.q_min), np.min(lim.q_max - q)))


def ik_any(model: RobotModel, T_base_target: np.ndarray, seeds: list[np.ndarray], *,
           min_margin_rad: float = -np.inf, **kw) -> IKResult:
    """``ik`` from each seed in turn (the current configuration first, then e.g. home); the first
    that converges with every joint at least ``min_margin_rad`` inside its limits, else the
    converged one with the widest margin, else the closest. A local solver from one seed misses
    reachable poses when the arm stands far from them in joint space, and from an arm wound
    round (joints 1 and 3 turned opposite, near their limits) it stays wound: a solution on a
    limit leaves the compliant motion after it no room (issue #18: an approach stalled 2.4 mm
    above the hole with joint 1 on its limit)."""
    best, best_margin = None, -np.inf
    closest = None
    for q in seeds:
        sol = ik(model, T_base_target, q, **kw)
        if sol.converged:
            margin = joint_margin_rad(model, sol.q)
            if margin >= min_margin_rad:
                return sol
            if margin > best_margin:
                best, best_margin = sol, margin
        elif closest is None or sol.position_error_m < closest.position_error_m:
            closest = sol
    return best if best is not None else closest


def move_duration(q0: np.ndarray, q1: np.ndarray, limits: JointLimits, speed_factor: float = 0.5,
                  minimum_s: float = 0.1) -> float:
    """Shortest minimum-jerk duration (s) from q0 to q1 within ``speed_factor`` × (q̇_max, q̈_max)."""
    if not 0.0 < speed_factor <= 1.0:
        raise ControlError(f"speed_factor={speed_factor} must be in (0, 1] (a share of the FR3's limits)")
    d = np.abs(np.asarray(q1, float) - np.asarray(q0, float))
    t_v = _V_PEAK * d / (speed_factor * limits.dq_max)
    t_a = np.sqrt(_A_PEAK * d / (speed_factor * limits.ddq_max))
    return float(max(minimum_s, t_v.max(initial=0.0), t_a.max(initial=0.0)))


def joint_move(q0: np.ndarray, q1: np.ndarray, duration_s: float, t: float) -> tuple[np.ndarray, np.ndarray]:
    """q(t), q̇(t) (rad, rad/s) of the minimum-jerk move from q0 to q1 in ``duration_s``."""
    s, ds = min_jerk(t / duration_s)
    dq = np.asarray(q1, float) - np.asarray(q0, float)
    return q0 + s * dq, dq * ds / duration_s
