"""Admittance filter at the peg tip (seed eq. 13–14, gains of Table 1).

The filter turns the estimated contact wrench into a compliant reference pose ``T_base_ref``
around the desired one ``T_base_des``. Its state is the displacement of the reference from the
desired pose, in the desired (peg-tip) frame::

    Δ = [ R_dᵀ (p_r − p_d) ;  φ ],   exp([φ]×) = R_dᵀ R_r          (eq. 14)
    M_p Δ̈ + D_p Δ̇ + K_p Δ = T_A(φ)ᵀ h^d                             (eq. 13)

with ``h^d`` the wrench *on the peg* in desired-frame axes. This is the seed's eq. 13 with its
``x_dr = x_d − x_r`` and its ``h_e`` (the wrench the peg exerts) both negated, which is the same
equation, written so that the peg yields to the push it feels. Orientation follows the seed's
ref. [42] (Caccavale et al., six-DOF impedance on angle/axis representations): the relative
orientation is expressed in the peg frame, where it stays small, as a rotation vector φ, whose
``T(φ)`` (the left Jacobian of SO(3), ω^d = T(φ) φ̇) is singular only at |φ| = 2π — no Euler
representation singularity. For a rotation about a fixed axis T(φ)ᵀ μ = μ, so each axis is the
linear second-order system of Table 1's gains.

Integration is the exact zero-order-hold discretization of the linear part at ``dt`` (the wrench
held over each period), so a step response is the analytic one to rounding.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy.linalg import expm

from peghole.errors import ControlError
from peghole.spatial import checked_pose, skew, so3_exp, so3_left_jacobian

class AdmittanceGains(BaseModel):
    """Diagonals of M_p, D_p, K_p (seed Table 1 by default): three translational entries along
    the peg frame's x, y, z, then three rotational ones about them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    M_p: tuple[float, float, float, float, float, float] = Field(
        (15.0, 15.0, 15.0, 0.5, 0.5, 0.5), description="virtual inertia: kg, then kg·m²")
    D_p: tuple[float, float, float, float, float, float] = Field(
        (30.0, 30.0, 30.0, 1.0, 1.0, 1.0), description="virtual damping: N·s/m, then N·m·s/rad")
    K_p: tuple[float, float, float, float, float, float] = Field(
        (45.0, 45.0, 150.0, 1.5, 1.5, 1.5), description="virtual stiffness: N/m, then N·m/rad")

    @field_validator("M_p", "D_p")
    @classmethod
    def _positive(cls, v):
        if any(not x > 0.0 for x in v):
            raise ValueError(f"every entry must be positive, got {v}")
        return v

    @field_validator("K_p")
    @classmethod
    def _non_negative(cls, v):
        if any(not x >= 0.0 for x in v):
            raise ValueError(f"stiffness entries must be ≥ 0 (0 = pure damping along that axis), got {v}")
        return v

    def natural_frequency(self) -> np.ndarray:
        """ω_n = √(K/M) per axis, rad/s."""
        return np.sqrt(np.asarray(self.K_p) / np.asarray(self.M_p))

    def damping_ratio(self) -> np.ndarray:
        """ζ = D / (2 √(K M)) per axis (inf where K = 0)."""
        with np.errstate(divide="ignore"):
            return np.asarray(self.D_p) / (2.0 * np.sqrt(np.asarray(self.K_p) * np.asarray(self.M_p)))


class AdmittanceFilter:
    """Discrete eq. 13 at a fixed ``dt``; ``step`` takes the wrench on the peg and returns the
    compliant reference pose."""

    def __init__(self, gains: AdmittanceGains | None = None, dt: float = 1e-3) -> None:
        if not dt > 0.0:
            raise ControlError(f"admittance dt={dt} s must be positive (the control period)")
        self.gains = gains or AdmittanceGains()
        self.dt = float(dt)
        M, D, K = (np.diag(np.asarray(g, dtype=np.float64)) for g in (self.gains.M_p, self.gains.D_p, self.gains.K_p))
        # ṡ = A s + B u with s = [Δ; Δ̇], u = T_Aᵀ h; exact ZOH: expm([[A, B], [0, 0]] dt)
        Minv = np.linalg.inv(M)
        A = np.block([[np.zeros((6, 6)), np.eye(6)], [-Minv @ K, -Minv @ D]])
        B = np.vstack([np.zeros((6, 6)), Minv])
        E = expm(np.block([[A, B], [np.zeros((6, 18))]]) * self.dt)
        self._Ad, self._Bd = E[:12, :12], E[:12, 12:]
        self._Ad_c, self._Bd_c = np.ascontiguousarray(self._Ad), np.ascontiguousarray(self._Bd)  # the kernels'
        self.reset()

    def reset(self) -> None:
        """Reference = desired, at rest."""
        self._s = np.zeros(12)
        self._T_phi_cache = None
        self._T_base_des = np.eye(4)
        self._twist_des = np.zeros(6)

    @property
    def displacement(self) -> np.ndarray:
        """Δ (6,): [R_dᵀ(p_r − p_d) (m); φ (rad)], in the desired frame."""
        return self._s[:6].copy()

    @property
    def velocity(self) -> np.ndarray:
        """Δ̇ (6,): m/s and rad/s (rates of the rotation-vector coordinates)."""
        return self._s[6:].copy()

    def step(self, h_ext: np.ndarray, T_base_des: np.ndarray, twist_des: np.ndarray | None = None) -> np.ndarray:
        """One period. ``h_ext`` (6,) [f; m] on the peg at its tip, base axes (N, N·m) — the
        observer's eq. 12 estimate; ``T_base_des`` the desired tip pose; ``twist_des`` (6,) its
        base-aligned [v; ω]. Returns T_base_ref (4, 4)."""
        h_ext = np.asarray(h_ext, dtype=np.float64)
        if h_ext.shape != (6,) or not math.isfinite(float(h_ext @ h_ext)):
            raise ControlError(f"h_ext must be a finite (6,) wrench [f; m] in N and N·m, got {h_ext}")
        self._T_base_des = checked_pose(T_base_des, "T_base_des")
        self._twist_des = np.zeros(6) if twist_des is None else np.asarray(twist_des, dtype=np.float64).reshape(6)
        R_d = self._T_base_des[:3, :3]
        # eq. 13 right-hand side: the wrench in the desired frame, its moment mapped by T(φ)ᵀ
        u = np.concatenate([R_d.T @ h_ext[:3], self._T_phi().T @ (R_d.T @ h_ext[3:])])
        # eq. 13 integrated over dt with u held
        self._s = self._Ad @ self._s + self._Bd @ u
        self._T_phi_cache = None
        return self.T_base_ref

    def _T_phi(self) -> np.ndarray:
        """T(φ) of the current state (computed once per period: step and twist_ref share it)."""
        if self._T_phi_cache is None:
            self._T_phi_cache = so3_left_jacobian(self._s[3:6])
        return self._T_phi_cache

    @property
    def T_base_ref(self) -> np.ndarray:
        """eq. 14 inverted: p_r = p_d + R_d Δp, R_r = R_d exp([φ]×)."""
        T = np.eye(4)
        R_d, p_d = self._T_base_des[:3, :3], self._T_base_des[:3, 3]
        T[:3, :3] = R_d @ so3_exp(self._s[3:6])
        T[:3, 3] = p_d + R_d @ self._s[:3]
        return T

    @property
    def twist_ref(self) -> np.ndarray:
        """ẋ_r (6,) base-aligned [v; ω] of the reference: the desired twist plus the filter's."""
        R_d = self._T_base_des[:3, :3]
        v_d, w_d = self._twist_des[:3], self._twist_des[3:]
        dp_base = R_d @ self._s[:3]
        v = v_d + skew(w_d) @ dp_base + R_d @ self._s[6:9]  # ω_d × R_d Δp
        w = w_d + R_d @ (self._T_phi() @ self._s[9:12])
        return np.concatenate([v, w])
