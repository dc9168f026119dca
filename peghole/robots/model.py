"""The robot-model protocol the controllers are written against, and joint limits as data.

A ``RobotModel`` answers the questions of the seed's section 4 — direct kinematics ``k(q)``,
the geometric Jacobian ``J(q)``, and the dynamic model ``M(q) q̈ + C(q, q̇) q̇ + g(q) = τ + τ_ext``
(eq. 8–10) — for the arm's ``nq`` joints. Poses are (4, 4) float64 ``T_base_<frame>``; Jacobians
are (6, nq), rows ``[v; ω]`` of the frame origin, expressed in (aligned with) the base frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from peghole.errors import RobotError


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits, each (nq,) float64 in SI units (rad, rad/s, rad/s², rad/s³, N·m, N·m/s)."""

    q_min: np.ndarray
    q_max: np.ndarray
    dq_max: np.ndarray
    ddq_max: np.ndarray
    dddq_max: np.ndarray
    tau_max: np.ndarray
    dtau_max: np.ndarray

    def __post_init__(self) -> None:
        n = np.asarray(self.q_min).shape
        for name in ("q_min", "q_max", "dq_max", "ddq_max", "dddq_max", "tau_max", "dtau_max"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != n or not np.all(np.isfinite(value)):
                raise RobotError(f"JointLimits.{name} must be a finite array of shape {n}, got {value.shape}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if np.any(self.q_min >= self.q_max):
            raise RobotError("JointLimits: every q_min must be below its q_max; check the order of the bounds")

    @property
    def nq(self) -> int:
        return int(self.q_min.shape[0])

    def within(self, q: np.ndarray, margin: float = 0.0) -> bool:
        """True when every joint lies within [q_min + margin, q_max - margin]."""
        q = np.asarray(q, dtype=np.float64)
        return bool(np.all(q >= self.q_min + margin) and np.all(q <= self.q_max - margin))

    def clip(self, q: np.ndarray, margin: float = 0.0) -> np.ndarray:
        return np.clip(np.asarray(q, dtype=np.float64), self.q_min + margin, self.q_max - margin)


@runtime_checkable
class RobotModel(Protocol):
    """Kinematics and rigid-body dynamics of an arm with ``nq`` joints (the seed's ν)."""

    @property
    def nq(self) -> int:
        """Number of actuated joints."""
        ...

    @property
    def frames(self) -> tuple[str, ...]:
        """Names accepted by ``fk`` and ``jacobian`` (at least ``"flange"`` and ``"tool"``)."""
        ...

    @property
    def limits(self) -> JointLimits:
        """Joint position, velocity, acceleration, jerk and torque limits."""
        ...

    def fk(self, q: np.ndarray, frame: str = "tool") -> np.ndarray:
        """T_base_<frame>, (4, 4) float64, metres."""
        ...

    def jacobian(self, q: np.ndarray, frame: str = "tool") -> np.ndarray:
        """(6, nq) geometric Jacobian: ``[v; ω] = J q̇`` of the frame origin, base-aligned."""
        ...

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """(nq, nq) joint-space inertia M(q), symmetric positive definite, kg·m²."""
        ...

    def coriolis(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """(nq, nq) matrix C(q, q̇) with Ṁ − 2C skew-symmetric; Coriolis torques are C q̇."""
        ...

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """(nq,) gravity torques g(q), N·m."""
        ...


def check_joint_vector(x: np.ndarray, nq: int, name: str = "q") -> np.ndarray:
    """Validate a joint-space vector; return it as a float64 (nq,) array."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (nq,):
        raise RobotError(f"{name} must have shape ({nq},) (one entry per arm joint), got {x.shape}; "
                         "drop finger joints and pass arm joints only")
    # x·x is finite for every finite joint vector (a 1 kHz hot path: ~1 µs, np.all(isfinite) ~5 µs)
    if not math.isfinite(float(x @ x)) and not np.all(np.isfinite(x)):
        raise RobotError(f"{name} contains NaN or inf: {x}; check the state read from the robot")
    return x
