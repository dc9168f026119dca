"""The arm's own geometry calibrated on the hand-eye session (issue #18: an uncalibrated FR3 is off
by 0.5-1 mm at the flange, the largest share of the hard world's hole error).

The hand-eye chain (seed 002's X⁻¹ G_i⁻¹ Y, ``calibration.chain``) takes the robot's flange poses
G_i as exact up to noise; an arm whose joint zeros and link offsets are off gives poses whose error
changes with the configuration, which no constant X can absorb. Here G_i is computed from the
joint readings q_i by the arm's kinematics with its parameters θ free — every joint's zero offset
δq (7) and every link offset δp (7 x 3), ``robots.kinematic_errors.ArmKinematics`` — and θ is
estimated with X and Y from the same board images, maximum a posteriori:

    min  Σ_n ‖π(X⁻¹ FK(q_i(n); θ)⁻¹ Y P_n) − u_n‖² / σ_px²  +  Σ_k θ_k² / σ_k²

π the calibrated camera's projection (with its distortion), σ_px the detector's noise (from each
view's own PnP residual), σ_k the arm's stated accuracy class (the prior: joint zeros and link
offsets of an uncalibrated arm). The prior is what makes the problem well posed: part of θ is not
observable from one board — a turn of joint 1 is a turn of the board about the base z, a shift
of link 1 a shift of the board, and some link offsets trade against X — and the prior keeps those
directions at their expected value, zero, instead of letting noise move them. Observable is what
changes the camera's pose relative to the board between configurations: that is also what moves a
scan's view of the part against where the cell believes the camera is.

Eye-in-hand and eye-to-hand alike (G_i = T_base_flange or its inverse, ``handeye._loop_inputs``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from peghole import spatial
from peghole.calibration.chain import _corrected, _inverse_stack, _pnp_px_sigma, _project, _stack_points
from peghole.errors import CalibrationError
from peghole.robots.kinematic_errors import ArmKinematics, chain_fk_many

#: parameters: X correction (6), Y correction (6), joint zeros (7), link offsets (7 x 3)
N_KIN = 7 + 21


@dataclass(frozen=True)
class KinematicsFit:
    """The calibrated arm: its geometry, X and Y refined with it, and how well each explains the
    images. ``rms_px`` and ``rms_px_nominal``: the chain's pixel RMS with the calibrated and the
    nominal geometry (X and Y refitted for each); ``sigma_joint_deg`` / ``sigma_link_mm``: the
    posterior standard deviation of each parameter (Gauss-Newton), the prior's where the images
    say nothing; ``flange_change_mm``: how far the calibrated kinematics move the flange from the
    nominal ones, RMS over the stations."""

    kinematics: ArmKinematics
    X: np.ndarray
    Y: np.ndarray
    mount: str
    rms_px: float
    rms_px_nominal: float
    px_sigma: float
    stations: int
    joint_offset_deg: np.ndarray
    link_offset_mm: np.ndarray
    sigma_joint_deg: np.ndarray
    sigma_link_mm: np.ndarray
    flange_change_mm: float

    def summary(self) -> dict:
        return {"stations": self.stations, "rms_px": round(self.rms_px, 4),
                "rms_px_nominal": round(self.rms_px_nominal, 4), "px_sigma": round(self.px_sigma, 4),
                "joint_offset_deg": np.round(self.joint_offset_deg, 4).tolist(),
                "sigma_joint_deg": np.round(self.sigma_joint_deg, 4).tolist(),
                "link_offset_mm": np.round(self.link_offset_mm, 4).tolist(),
                "flange_change_mm": round(self.flange_change_mm, 4)}


def kinematics_from(nominal: ArmKinematics, theta: np.ndarray) -> ArmKinematics:
    """``nominal`` with joint zeros theta[:7] (rad) and link offsets theta[7:28] (m, 7 x 3) added."""
    return ArmKinematics(nominal.body_pos + theta[7:28].reshape(7, 3), nominal.body_quat.copy(),
                         nominal.joint_ref + theta[:7])


def calibrate_kinematics(X: np.ndarray, Y: np.ndarray, q: np.ndarray, image_points: Sequence[np.ndarray],
                         object_points: Sequence[np.ndarray], K: np.ndarray, dist: np.ndarray, *,
                         joint_sigma_deg: float, link_sigma_m: float, mount: str = "in-hand",
                         px_sigma: float | None = None, nominal: ArmKinematics | None = None) -> KinematicsFit:
    """The arm's joint zeros and link offsets with X and Y (module doc) from the board's image
    points at every station and the joint readings ``q`` (M, 7) there. ``X``, ``Y``: the hand-eye
    result on the nominal arm (the start); ``joint_sigma_deg`` / ``link_sigma_m``: the prior (the
    arm's accuracy class); ``px_sigma``: the detector's noise (default: from each view's PnP)."""
    from scipy.optimize import least_squares

    if mount not in ("in-hand", "to-hand"):
        raise CalibrationError(f"mount {mount!r}; use in-hand or to-hand")
    q = np.asarray(q, np.float64)
    if q.ndim != 2 or q.shape[1] != 7 or len(q) != len(image_points):
        raise CalibrationError(f"q must be (stations, 7) with one row per station; got {q.shape} for "
                               f"{len(image_points)} stations")
    if len(q) < 8:
        raise CalibrationError(f"{len(q)} stations: the arm's kinematics need at least 8 (28 parameters)")
    if not (joint_sigma_deg > 0 and link_sigma_m > 0):
        raise CalibrationError("the prior's joint_sigma_deg and link_sigma_m must be > 0")
    nominal = ArmKinematics.nominal() if nominal is None else nominal
    uv, P, idx = _stack_points(image_points, object_points)
    K = np.asarray(K, np.float64)
    d5 = np.concatenate([np.asarray(dist, np.float64).ravel(), np.zeros(5)])[:5]
    M = len(q)
    px_sigma = _pnp_px_sigma(uv, P, idx, M, K, d5) if px_sigma is None else float(px_sigma)
    prior = np.r_[np.full(7, np.radians(joint_sigma_deg)), np.full(21, link_sigma_m)]

    def chain(x, with_kin):
        Xm, Ym = _corrected(X, x[0:6]), _corrected(Y, x[6:12])
        kin = kinematics_from(nominal, x[12:]) if with_kin else nominal
        G = chain_fk_many(kin, q)  # T_base_flange at the readings
        Ginv = _inverse_stack(G) if mount == "in-hand" else G  # G_i⁻¹ of the loop
        return spatial.invert(Xm) @ Ginv @ Ym

    def fun(x, with_kin):
        r = (_project(chain(x, with_kin), P, idx, K, d5) - uv).ravel() / px_sigma
        return np.concatenate([r, x[12:] / prior]) if with_kin else r

    scale = np.r_[np.full(12, 1e-3), prior]
    # the nominal arm with X and Y refitted (the reference), then the arm's geometry free
    r0 = least_squares(fun, np.zeros(12), args=(False,), method="trf", x_scale=scale[:12])
    r1 = least_squares(fun, np.r_[r0.x, np.zeros(N_KIN)], args=(True,), method="trf", x_scale=scale)
    theta = r1.x[12:]
    kin = kinematics_from(nominal, theta)
    # posterior covariance (Gauss-Newton, whitened residuals): (JᵀJ)⁻¹
    J = r1.jac
    cov = np.linalg.pinv(J.T @ J)
    sig = np.sqrt(np.clip(np.diag(cov)[12:], 0.0, None))
    n_px = 2 * len(idx)
    rms = float(np.sqrt(np.mean((r1.fun[:n_px] * px_sigma) ** 2)))
    rms0 = float(np.sqrt(np.mean((r0.fun * px_sigma) ** 2)))
    moved = np.linalg.norm(chain_fk_many(kin, q)[:, :3, 3] - chain_fk_many(nominal, q)[:, :3, 3], axis=1)
    return KinematicsFit(kin, _corrected(X, r1.x[0:6]), _corrected(Y, r1.x[6:12]), mount, rms, rms0, px_sigma, M,
                         np.degrees(theta[:7]), theta[7:].reshape(7, 3) * 1e3, np.degrees(sig[:7]),
                         sig[7:].reshape(7, 3) * 1e3, float(np.sqrt(np.mean(moved ** 2)) * 1e3))
