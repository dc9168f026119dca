"""Contact estimation without a wrist F/T sensor: the momentum observer (seed eq. 8–10), the
wrench estimate (eq. 11–12), and contact detection.

Sign convention (one for the whole package): τ_ext and h_ext act *on the robot* —
``M q̈ + C q̇ + F q̇ + g = τ + τ_ext`` and ``τ_ext = Jᵀ h_ext`` (eq. 11), so a surface pushing the
peg back along −n̂ gives ``h_ext[:3] · n̂ < 0``. ``normal_force`` returns that push as a positive
number, the quantity the seed thresholds to detect contact (section 4.3).

The measured torque fed to the observer must be the one the model explains: in simulation the
actuator torque plus the joint friction and damping that the model does not carry (what a
link-side torque sensor behind the friction reads); on the Franka ``tau_J`` with an armature-free
model. What the model gets wrong (inertia, friction) shows up as τ_ext: ``rezero`` removes the
part that is constant while the arm approaches slowly, right before contact.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.control.linalg import solve
from peghole.errors import ControlError
from peghole.robots.model import RobotModel, check_joint_vector


_EYE6 = np.eye(6)


MAX_BRIDGED_PERIODS = 10  # missed ticks up to this are integrated over (torque held); beyond, the estimate is held


class MomentumObserver:
    """Generalized-momentum observer, eq. 9, discretized at a fixed ``dt`` (forward Euler).

    Its estimate follows the true external torque as the first-order filter of eq. 10,
    ``dτ̂/dt + K_O τ̂ = K_O τ_ext`` (time constant 1/K_O), exactly in steady state.
    """

    def __init__(self, model: RobotModel, dt: float, gain_per_s: float | np.ndarray = 50.0,
                 viscous_friction: np.ndarray | None = None, rezero_window: int = 50) -> None:
        if not dt > 0.0:
            raise ControlError(f"observer dt={dt} s must be positive (the control period, e.g. 0.001)")
        K = np.broadcast_to(np.asarray(gain_per_s, dtype=np.float64), (model.nq,)).copy()
        if np.any(K <= 0.0) or np.any(K * dt > 1.0):
            raise ControlError(f"observer gain K_O={K} 1/s with dt={dt} s: need 0 < K_O·dt ≤ 1 for a stable, "
                               f"non-oscillating discrete filter; use K_O ≤ {1.0 / dt:.0f} 1/s")
        self.model, self.dt, self.K = model, float(dt), K
        self.F = np.zeros(model.nq) if viscous_friction is None else check_joint_vector(
            viscous_friction, model.nq, "viscous_friction")
        self._history: deque[np.ndarray] = deque(maxlen=max(1, int(rezero_window)))
        self._dynamics = getattr(model, "dynamics", None)
        self._ready = False

    def reset(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Start at t0 with τ̂ = 0: store the initial momentum v(t0) (eq. 8) and clear the integral."""
        q, dq = check_joint_vector(q, self.model.nq), check_joint_vector(dq, self.model.nq, "dq")
        self._p0 = self.model.mass_matrix(q) @ dq
        self._integral = np.zeros(self.model.nq)
        self._r = np.zeros(self.model.nq)
        self._bias = np.zeros(self.model.nq)
        self._history.clear()
        self._ready = True

    def update(self, q: np.ndarray, dq: np.ndarray, tau_measured: np.ndarray) -> np.ndarray:
        """One control period: return τ̂_ext (nq,) N·m, minus the bias last re-zeroed.

        ``tau_measured`` is the joint torque that acted over the period that led to (q, q̇): in a
        lockstep simulation, the torque of the step just taken, paired with the state after it
        (pairing it with the state before the step adds a lag error of ~0.05 N·m in motion).
        """
        if not self._ready:
            raise ControlError("MomentumObserver.update before reset; call reset(q, dq) at the first sample")
        n = self.model.nq
        q, dq = check_joint_vector(q, n), check_joint_vector(dq, n, "dq")
        return self._update(q, dq, check_joint_vector(tau_measured, n, "tau_measured"))

    def _update(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, periods: int = 1) -> np.ndarray:
        """``update`` for float64 (nq,) inputs already checked at the robot interface (the
        skill's 1 kHz loop: a NaN there reaches the joint command, which refuses it).
        ``periods``: how many control periods passed since the last sample (a loop that missed
        robot ticks): eq. 9's integral spans the time that really passed, with the torque held,
        else the momentum the arm gained in the missed ticks reads as an external force. A gap
        longer than ``MAX_BRIDGED_PERIODS`` (the stream ended for a gripper move) holds no
        torque that stood for it: the estimate is held across it (the integral restarts at the
        momentum now)."""
        if self._dynamics is not None:  # M, C, g in one call where the model offers it
            M, C, g = self._dynamics(q, dq)
        else:
            M, C, g = self.model.mass_matrix(q), self.model.coriolis(q, dq), self.model.gravity(q)
        # eq. 8: generalized momentum v = M(q) q̇
        p = M @ dq
        # eq. 9: integrate Cᵀ q̇ − F q̇ − g + τ + τ̂ (the model's momentum rate plus the estimate)
        beta = C.T @ dq - self.F * dq - g
        if periods > MAX_BRIDGED_PERIODS:
            self._integral = p - self._p0 - self._r / self.K  # r unchanged: the estimate held
        else:
            self._integral += (beta + tau + self._r) * (self.dt * periods)  # dt * 1 is dt, bit for bit
        self._r = self.K * (p - self._p0 - self._integral)
        self._history.append(self._r.copy())
        return self._r - self._bias

    @property
    def tau_ext_hat(self) -> np.ndarray:
        """The latest estimate, bias removed, (nq,) N·m."""
        if not self._ready:
            raise ControlError("MomentumObserver has no estimate yet; call reset(q, dq) and update(...)")
        return self._r - self._bias

    def rezero(self) -> np.ndarray:
        """Re-zero before contact: take the mean raw estimate over the last ``rezero_window``
        samples as bias (model error, payload, slow drift) and subtract it from now on; return it."""
        if not self._history:
            raise ControlError("MomentumObserver.rezero with no samples; run update() for a while "
                               "in free motion before re-zeroing")
        self._bias = np.mean(np.asarray(self._history), axis=0)
        return self._bias.copy()


def wrench_from_torque(J: np.ndarray, tau: np.ndarray, damping: float = 1e-3) -> np.ndarray:
    """eq. 12: ĥ = J^{†T} τ̂ with the damped right pseudo-inverse, ``(J Jᵀ + λ² I)⁻¹ J τ``.

    J (6, nq) is the Jacobian of the frame where the wrench acts (base-aligned ``[v; ω]``);
    returns h (6,) ``[f; m]``, N and N·m, at that frame's origin in base axes.
    """
    J = np.asarray(J, dtype=np.float64)
    tau = np.asarray(tau, dtype=np.float64)
    if J.ndim != 2 or J.shape[0] != 6 or tau.shape != (J.shape[1],):
        raise ControlError(f"wrench_from_torque needs J (6, nq) and tau (nq,), got {J.shape} and {tau.shape}")
    return _wrench(J, tau, damping**2 * _EYE6)


def _wrench(J: np.ndarray, tau: np.ndarray, damping2: np.ndarray) -> np.ndarray:
    """``wrench_from_torque`` for a float64 J (6, nq) and τ (nq,) already checked (the 1 kHz
    loop's own Jacobian and observer output), ``damping2`` = λ² I (6, 6)."""
    # eq. 11 inverted in the least-squares sense: τ = Jᵀ h
    return solve(J @ J.T + damping2, J @ tau)


def normal_force(h_ext: np.ndarray, n_hat: np.ndarray) -> float:
    """The force (N, ≥ 0 when pressing) with which the peg presses along n̂ (the hole axis, pointing
    into the surface): the surface pushes back along −n̂, so it is ``−f_ext · n̂``."""
    n_hat = np.asarray(n_hat, dtype=np.float64)
    return float(-np.asarray(h_ext, dtype=np.float64)[:3] @ n_hat) / math.sqrt(float(n_hat @ n_hat))


class ContactThresholds(BaseModel):
    """Franka-like thresholds (libfranka ``setCollisionBehavior``: the defaults of its examples).
    Above *contact* a flag is raised; above *collision* the real arm stops with a reflex."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    joint_contact_Nm: list[float] = Field(default=[20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0], min_length=1)
    joint_collision_Nm: list[float] = Field(default=[20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0], min_length=1)
    cartesian_contact_N_Nm: list[float] = Field(default=[20.0, 20.0, 20.0, 25.0, 25.0, 25.0], min_length=6,
                                                max_length=6)
    cartesian_collision_N_Nm: list[float] = Field(default=[20.0, 20.0, 20.0, 25.0, 25.0, 25.0], min_length=6,
                                                  max_length=6)

    def joint_contact(self, tau_ext: np.ndarray) -> np.ndarray:
        return np.abs(tau_ext) > np.asarray(self.joint_contact_Nm)

    def joint_collision(self, tau_ext: np.ndarray) -> np.ndarray:
        return np.abs(tau_ext) > np.asarray(self.joint_collision_Nm)

    def cartesian_contact_flags(self, h_ext: np.ndarray) -> np.ndarray:
        return np.abs(h_ext) > np.asarray(self.cartesian_contact_N_Nm)

    def cartesian_collision_flags(self, h_ext: np.ndarray) -> np.ndarray:
        return np.abs(h_ext) > np.asarray(self.cartesian_collision_N_Nm)


class ContactDetector:
    """Seed section 4.3: contact when the estimated force along n̂ exceeds ``threshold_N`` for
    ``n_confirm`` consecutive samples (one noisy sample is not a contact)."""

    def __init__(self, threshold_N: float = 1.0, n_confirm: int = 3) -> None:
        if not threshold_N > 0.0 or n_confirm < 1:
            raise ControlError(f"ContactDetector(threshold_N={threshold_N}, n_confirm={n_confirm}): need a positive "
                               "threshold (N) above the free-motion residual, and n_confirm ≥ 1")
        self.threshold_N, self.n_confirm = float(threshold_N), int(n_confirm)
        self._count = 0

    def reset(self) -> None:
        self._count = 0

    def update(self, h_ext: np.ndarray, n_hat: np.ndarray) -> bool:
        self._count = self._count + 1 if normal_force(h_ext, n_hat) > self.threshold_N else 0
        return self._count >= self.n_confirm
