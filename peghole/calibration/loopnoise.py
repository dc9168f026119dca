"""A noise model of the pose loop for pose pairs without image points: per station the covariance of
the loop residual r_i = (t_C − t_B m, rotvec(R_C R_Bᵀ) rad) in the camera frame (``chain_residuals``)
as the sum of

* PnP's covariance of the measured target pose (depth along the optical axis and the tilt about
  the image axes worst, the roll about the axis best): σ_n² (JᵀJ)⁻¹ with J the Jacobian of the
  normalized image coordinates of a virtual square target (±``half_size_m`` about where the cameras
  look, ``viewed_centre``) with respect to the pose — the first-order covariance of a
  least-squares PnP (Hartley & Zisserman, "Multiple View Geometry", 2nd ed., sec. 5.2.3);
* the robot's report noise, σ_t and σ_r per axis in the flange frame (``spatial.perturb``'s
  model), carried into the camera frame by the adjoint of the chain.

The three levels σ_n, σ_t, σ_r are estimated from the residuals by maximum likelihood
(Σ_i log det Σ_i + r_iᵀ Σ_i⁻¹ r_i, stations beyond χ²₆ 99 % left out); whitening by the Σ_i then
makes the pose-loop refinement the maximum-likelihood estimate under that model.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import minimize

from peghole import spatial
from peghole.calibration.handeye import Mount, chain_residuals, chain_target_poses


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _residual_map(t: np.ndarray) -> np.ndarray:
    """d r / d ε for a left perturbation exp(ε) C of the target pose, ε = (ω, ρ): the residual's
    translation moves by ρ + ω × t, its rotation by ω (6, 6)."""
    T = np.zeros((6, 6))
    T[:3, :3], T[:3, 3:], T[3:, :3] = -_skew(t), np.eye(3), np.eye(3)
    return T


def _adjoint(T: np.ndarray) -> np.ndarray:
    """Ad(T) on (ω, ρ): ω' = R ω, ρ' = R ρ + p × R ω (6, 6)."""
    R, p = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3], A[3:, 3:], A[3:, :3] = R, R, _skew(p) @ R
    return A


def pnp_shapes(T_cam_target: np.ndarray, centre: np.ndarray, half_size_m: float, n: int = 5) -> np.ndarray:
    """Per station (JᵀJ)⁻¹ in the residual's coordinates, unit noise in normalized image
    coordinates, for an n x n virtual target ±``half_size_m`` about ``centre`` (M, 6, 6)."""
    g = np.linspace(-half_size_m, half_size_m, n)
    P = np.array([[x, y, 0.0] for x in g for y in g]) + np.asarray(centre, np.float64)
    out = []
    for B in np.asarray(T_cam_target, np.float64):
        pc = P @ B[:3, :3].T + B[:3, 3]
        J = []
        for q in pc:
            z = q[2]
            Jp = np.array([[1 / z, 0, -q[0] / z ** 2], [0, 1 / z, -q[1] / z ** 2]])  # d (x/z, y/z) / d q
            J.append(Jp @ np.hstack([-_skew(q), np.eye(3)]))  # d q / d (ω, ρ)
        J = np.vstack(J)
        Tm = _residual_map(B[:3, 3])
        out.append(Tm @ np.linalg.inv(J.T @ J) @ Tm.T)
    return np.array(out)


def robot_parts(X: np.ndarray, Y: np.ndarray, T_base_flange: np.ndarray, mount: Mount) -> np.ndarray:
    """Per station the residual covariance of unit robot noise, translation and rotation apart
    (M, 2, 6, 6). A flange-frame error δ of the reported T_base_flange moves the chain's target pose
    C_i = X⁻¹ G_i⁻¹ Y by exp(∓Ad(A_i) δ) C_i with in-hand A_i = X⁻¹, to-hand A_i = X⁻¹ T_base_flange_i."""
    C = chain_target_poses(X, Y, T_base_flange, mount)
    Xi = spatial.invert(X)
    Dt, Dr = np.diag([0, 0, 0, 1.0, 1, 1]), np.diag([1.0, 1, 1, 0, 0, 0])
    out = []
    for Ci, Tbf in zip(C, np.asarray(T_base_flange, np.float64)):
        J = _residual_map(Ci[:3, 3]) @ _adjoint(Xi if mount == "in-hand" else Xi @ Tbf)
        out.append([J @ Dt @ J.T, J @ Dr @ J.T])
    return np.array(out)


def model_covariances(levels: np.ndarray, shapes: np.ndarray, parts: np.ndarray) -> np.ndarray:
    """Σ_i = σ_n² shape_i + σ_t² part_t,i + σ_r² part_r,i (+ a 1 µm / 1 µrad floor) (M, 6, 6)."""
    sn, st, sr = levels
    return sn ** 2 * shapes + st ** 2 * parts[:, 0] + sr ** 2 * parts[:, 1] + np.eye(6) * 1e-12


def estimate_levels(r: np.ndarray, shapes: np.ndarray, parts: np.ndarray, start: np.ndarray,
                    gate: float = 16.81) -> np.ndarray:
    """(σ_n, σ_t m, σ_r rad) by maximum likelihood on the residuals r (M, 6), the stations beyond
    ``gate`` (Mahalanobis², χ²₆ 99 %) left out, scaled by M / (M − 2) for the 12 fitted parameters."""
    use = np.ones(len(r), bool)
    x = np.log(np.maximum(start, 1e-9))
    for _ in range(3):
        def nll(lx):
            S = model_covariances(np.exp(lx), shapes[use], parts[use])
            _, logdet = np.linalg.slogdet(S)
            return float(logdet.sum() + np.einsum("mi,mij,mj->", r[use], np.linalg.inv(S), r[use]))

        x = minimize(nll, x, method="Nelder-Mead", options={"xatol": 1e-3, "fatol": 1e-6, "maxiter": 600}).x
        S = model_covariances(np.exp(x), shapes, parts)
        d2 = np.einsum("mi,mij,mj->m", r, np.linalg.inv(S), r)
        new = d2 < gate
        if new.sum() < 8 or np.array_equal(new, use):
            break
        use = new
    k = int(use.sum())
    return np.exp(x) * np.sqrt(k / max(k - 2, 1))


def loop_noise_covariances(X: np.ndarray, Y: np.ndarray, T_base_flange: np.ndarray, T_cam_target: np.ndarray,
                           mount: Mount, half_size_m: float, centre: np.ndarray,
                           start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The modelled per-station covariances (M, 6, 6) at X, Y, and the levels (σ_n, σ_t, σ_r)."""
    dt, dr = chain_residuals(X, Y, T_base_flange, T_cam_target, mount)
    shapes = pnp_shapes(T_cam_target, centre, half_size_m)
    parts = robot_parts(X, Y, T_base_flange, mount)
    lv = estimate_levels(np.hstack([dt, dr]), shapes, parts,
                         np.array([2e-4, 1e-4, 2e-4]) if start is None else start)
    return model_covariances(lv, shapes, parts), lv
