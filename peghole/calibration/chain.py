"""The refinements after the closed forms (seed 002's chain, what OpenCV lacks): X and Y refined
through the chain X⁻¹ G_i⁻¹ Y on every station with a robust loss —

* ``refine_chain``: on the pixels of every target point (with the robot's poses as measurements
  too: the bundle adjustment, noise levels from variance components);
* ``refine_pose_loop``: pose pairs without image points, on the pose loop (translation + angle ×
  a length, isotropic), or whitened by the loop residual's covariance in the camera frame
  (``weighting="covariance"``: PnP's depth along the optical axis is its worst direction);
* ``filter_refined``: seed 002's leave-one-out filter (Fig. 4) on the refined chain's RMS.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from peghole import spatial
from peghole.calibration.handeye import (
    LOOP_LENGTH_SCALE_M,
    HandEyeSolution,
    Mount,
    _loop_inputs,
    _orthonormalize,
    chain_residuals,
    chain_target_poses,
)
from peghole.errors import CalibrationError

# --- the chain refinement after the closed forms ---------------------------------------------------
#: the loss of the refinements (scipy.optimize.least_squares): soft_l1 = sqrt(1 + r²) − 1, quadratic
#: below f_scale and linear above, so that a bad station pulls with a constant force
ROBUST_LOSS = "soft_l1"


@dataclass(frozen=True)
class ChainFit:
    """X and Y refined through the chain X⁻¹ G_i⁻¹ Y on every station.

    ``kind`` ``"reprojection"``: the pixel error of every target point (``rms`` and ``station`` in
    px, RMS over the station's points; ``K``/``dist`` the intrinsics used, refined when asked);
    ``"pose-loop"``: the chain's target pose against the measured one per station (``rms`` and
    ``station`` in metres: translation and L·angle together, ``station_t_m``/``station_r_rad`` apart).
    ``f_scale`` is where the robust loss turns linear (px or m). With ``covariance`` (the pose loop
    whitened by it) ``rms`` and ``station`` are in σ."""

    solution: HandEyeSolution
    kind: str
    rms: float
    station: np.ndarray
    f_scale: float
    K: np.ndarray | None = None
    dist: np.ndarray | None = None
    station_t_m: np.ndarray | None = None
    station_r_rad: np.ndarray | None = None
    length_scale_m: float = LOOP_LENGTH_SCALE_M
    robot_sigma: tuple[float, float] | None = None  # bundle adjustment: the robot's noise (m, rad)
    px_sigma: float | None = None
    covariance: np.ndarray | None = None  # pose loop whitened: the residual's 6x6 covariance (m, rad)
    station_correction: np.ndarray | None = None  # bundle adjustment: |δ_i| per station, (M, 2) m and rad
    noise: dict | None = None  # pose loop, modelled covariance: the noise levels estimated
    #: bundle adjustment: the Gauss-Newton covariance (JᵀJ)⁻¹ of the corrections (ω, ρ) of X and Y
    #: (12, 12; residuals whitened by the noise levels), the Cramér-Rao bound at those levels
    cov_xy: np.ndarray | None = None

    def error_bound(self) -> tuple[float, float, float, float] | None:
        """From ``cov_xy``: the expected error norm of X and Y, translation (m) and rotation (rad),
        E‖e‖ for e ~ N(0, C) (by 4000 fixed samples along C's eigenvectors); the translation of a
        left correction exp(ω, ρ) T is ρ + ω × t."""
        if self.cov_xy is None:
            return None
        z = np.random.default_rng(0).standard_normal((4000, 3))

        def mean_norm(C):
            return float(np.linalg.norm(z * np.sqrt(np.clip(np.linalg.eigvalsh(C), 0.0, None)), axis=1).mean())

        out = []
        for k, T in ((0, self.solution.X), (6, self.solution.Y)):
            t = T[:3, 3]
            Jt = np.hstack([-np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]), np.eye(3)])
            C = self.cov_xy[k:k + 6, k:k + 6]
            out += [mean_norm(Jt @ C @ Jt.T), mean_norm(C[:3, :3])]
        return tuple(out)

    @property
    def unit(self) -> tuple[str, float]:
        """The unit of ``rms``/``station`` and the factor to it: px, mm (pose loop) or σ (whitened)."""
        if self.kind == "reprojection":
            return "px", 1.0
        return ("σ", 1.0) if self.covariance is not None else ("mm", 1e3)


def _corrected(T0: np.ndarray, x: np.ndarray) -> np.ndarray:
    """exp(x) T0 with x = (rotation vector rad, translation m)."""
    return spatial.transform_from_rotvec(x[0:3], x[3:6]) @ T0


def _inverse_stack(T: np.ndarray) -> np.ndarray:
    """Inverses of a stack of rigid transforms (M, 4, 4)."""
    Rt = np.transpose(T[:, :3, :3], (0, 2, 1))
    out = np.zeros_like(T)
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -np.einsum("mij,mj->mi", Rt, T[:, :3, 3])
    out[:, 3, 3] = 1.0
    return out


def _robust_fit(fun, x0: np.ndarray, floor: float, loss: str, sparsity=None, f_scale: float | None = None):
    """Least squares in two passes: plain, then with the robust ``loss`` from there, its f_scale
    2.5 σ of the first pass's residuals (σ = 1.4826 × median |r|, at least ``floor``). With
    ``f_scale`` given (a warm start, e.g. the leave-one-out trials) only the robust pass."""
    from scipy.optimize import least_squares

    # lsmr: no SVD of the Jacobian (on a loaded machine the threaded SVD dominated the run time)
    kw = {"method": "trf", "x_scale": "jac", "jac_sparsity": sparsity, "tr_solver": "lsmr"}
    if f_scale is not None and np.isfinite(f_scale) and loss != "linear":
        return least_squares(fun, x0, loss=loss, f_scale=f_scale, **kw), f_scale
    r1 = least_squares(fun, x0, **kw)
    if loss == "linear":
        return r1, float("inf")
    f = max(2.5 * 1.4826 * float(np.median(np.abs(r1.fun))), floor)
    return least_squares(fun, r1.x, loss=loss, f_scale=f, **kw), f


def _pnp_px_sigma(uv: np.ndarray, P: np.ndarray, idx: np.ndarray, M: int, K: np.ndarray, dist5: np.ndarray) -> float:
    """The detector's pixel noise per coordinate, from every view's own PnP residual (6 DOF fitted
    to 2N numbers: RMS² × 2N / (2N − 6))."""
    s2, dof = 0.0, 0
    for i in range(M):
        m = idx == i
        ok, rv, tv = cv2.solvePnP(P[m], uv[m], K, dist5, flags=cv2.SOLVEPNP_IPPE)
        rv, tv = cv2.solvePnPRefineLM(P[m], uv[m], K, dist5, rv, tv)
        r = cv2.projectPoints(P[m], rv, tv, K, dist5)[0].reshape(-1, 2) - uv[m]
        s2 += float((r ** 2).sum())
        dof += 2 * int(m.sum()) - 6
    return max(float(np.sqrt(s2 / max(dof, 1))), 0.02)


#: χ²₆ at 99 %: a station whose whitened loop residual is beyond it is left out of the covariance
CHI2_6_99 = 16.81


def estimate_loop_covariance(X: np.ndarray, Y: np.ndarray, T_base_flange: np.ndarray, T_cam_target: np.ndarray,
                             mount: Mount, *, gate: float = CHI2_6_99, iterations: int = 4) -> np.ndarray:
    """The pooled 6x6 covariance of the loop residual r_i = (t_C − t_B m, rotvec(R_C R_Bᵀ) rad) in the
    camera frame (``chain_residuals``), Σ = Σ_i r_i r_iᵀ / (M − 2) (12 parameters over 6 M residuals),
    robust: stations whose Mahalanobis² r_iᵀ Σ⁻¹ r_i exceeds ``gate`` are left out and Σ re-estimated.
    PnP's error is largest in depth along the optical axis and in the tilt about the image axes, the
    robot's adds a constant part (its noise through the constant X): in the camera frame both are
    about the same at every station, so one pooled covariance weighs them."""
    dt, dr = chain_residuals(X, Y, T_base_flange, T_cam_target, mount)
    r = np.hstack([dt, dr])
    use = np.ones(len(r), bool)
    floor = np.diag(np.r_[np.full(3, 1e-6), np.full(3, 1e-6)] ** 2)  # 1 µm, 1 µrad: never singular
    S = floor
    for _ in range(iterations):
        S = r[use].T @ r[use] / max(int(use.sum()) - 2, 1) + floor
        d2 = np.einsum("mi,ij,mj->m", r, np.linalg.inv(S), r)
        new = d2 < gate
        if new.sum() < 8 or np.array_equal(new, use):
            break
        use = new
    return S


def refine_pose_loop(sol: HandEyeSolution, T_base_flange: np.ndarray, T_cam_target: np.ndarray, *,
                     length_scale_m: float = LOOP_LENGTH_SCALE_M, loss: str = ROBUST_LOSS,
                     f_scale: float | None = None, residual: str = "pose",
                     centre_target: np.ndarray | None = None, weighting: str = "isotropic",
                     covariance: np.ndarray | None = None, iterations: int = 3) -> ChainFit:
    """Pose pairs without image points: refine X and Y on the pose loop with a robust loss.

    ``residual="pose"``: per station (t_C − t_B, L · rotvec(R_C R_Bᵀ)) in metres
    (``chain_residuals``), every direction alike. ``"points"``: a virtual target instead — the
    centre (``centre_target``, default ``viewed_centre``: where the cameras look) and four corners ±L of a square, seen
    through the chain and through the measured pose, compared in the image (normalized
    coordinates × the measured depth, metres): the weighting of a reprojection error, with PnP's
    poorly measured depth and tilt counting little.

    ``weighting="covariance"`` (pose residual): the residual whitened by its 6x6 covariance in the
    camera frame, r_i ↦ L_i⁻¹ r_i with Σ_i = L_i L_iᵀ — the maximum-likelihood estimate under
    Gaussian noise of that covariance. ``covariance`` given ((6, 6) or per station (M, 6, 6)): that,
    fixed; else estimated from the data from the isotropic fit, ``iterations`` times refitted: one
    pooled Σ (``estimate_loop_covariance``), or with ``weighting="model"`` per station PnP's
    covariance of a virtual target ±``length_scale_m`` plus the robot's noise through the chain,
    their levels by maximum likelihood (``loopnoise``; they come back in ``noise``). ``rms`` and
    ``station`` are then in σ (√(r_iᵀ Σ_i⁻¹ r_i / 6), ≈ 1 at the right noise)."""
    if residual not in ("pose", "points"):
        raise CalibrationError(f"residual {residual!r}; use pose or points")
    if weighting not in ("isotropic", "covariance", "model"):
        raise CalibrationError(f"weighting {weighting!r}; use isotropic, covariance or model")
    if weighting != "isotropic" and residual != "pose":
        raise CalibrationError(f"the {weighting} weighting whitens the pose residual; use residual='pose'")
    T_base_flange = np.asarray(T_base_flange, np.float64)
    B = np.asarray(T_cam_target, np.float64)
    if weighting != "isotropic" and covariance is None:
        # estimated: the isotropic fit, then the covariance from its residuals and the whitened fit, repeated
        fit = refine_pose_loop(sol, T_base_flange, B, length_scale_m=length_scale_m, loss=loss)
        levels = None
        for _ in range(iterations):
            if weighting == "model":
                from peghole.calibration.loopnoise import loop_noise_covariances

                S, levels = loop_noise_covariances(fit.solution.X, fit.solution.Y, T_base_flange, B, sol.mount,
                                                   length_scale_m, viewed_centre(B), levels)
            else:
                S = estimate_loop_covariance(fit.solution.X, fit.solution.Y, T_base_flange, B, sol.mount)
            fit = refine_pose_loop(fit.solution, T_base_flange, B, loss=loss, weighting="covariance", covariance=S,
                                   length_scale_m=length_scale_m)
        noise = None if levels is None else {"pnp_normalized": float(levels[0]), "robot_t_m": float(levels[1]),
                                             "robot_r_rad": float(levels[2])}
        return ChainFit(HandEyeSolution(sol.mount, _refined_name(sol.method), fit.solution.X, fit.solution.Y),
                        fit.kind, fit.rms, fit.station, fit.f_scale, station_t_m=fit.station_t_m,
                        station_r_rad=fit.station_r_rad, length_scale_m=length_scale_m, covariance=fit.covariance,
                        noise=noise)
    Ginv = _inverse_stack(_loop_inputs(T_base_flange, sol.mount))
    RBt = np.transpose(B[:, :3, :3], (0, 2, 1))
    c0 = viewed_centre(B) if centre_target is None else np.asarray(centre_target, np.float64).reshape(3)
    L = length_scale_m
    Pv = c0 + np.array([[0, 0, 0], [L, L, 0], [L, -L, 0], [-L, L, 0], [-L, -L, 0]])
    pb = np.einsum("mij,kj->mki", B[:, :3, :3], Pv) + B[:, None, :3, 3]
    # whitening: W_i = L_i⁻¹ with Σ_i = L_i L_iᵀ (one Σ for all stations, or one per station)
    W = None
    if weighting != "isotropic":
        S = np.asarray(covariance, np.float64)
        S = np.broadcast_to(S, (len(B), 6, 6)) if S.ndim == 2 else S
        if S.shape != (len(B), 6, 6):
            raise CalibrationError(f"covariance of shape {S.shape}; give (6, 6) or ({len(B)}, 6, 6)")
        W = np.linalg.inv(np.linalg.cholesky(S))

    def unpack(x):
        return _corrected(sol.X, x[0:6]), _corrected(sol.Y, x[6:12])

    def fun(x):
        X, Y = unpack(x)
        C = spatial.invert(X) @ Ginv @ Y
        if residual == "points":
            pc = np.einsum("mij,kj->mki", C[:, :3, :3], Pv) + C[:, None, :3, 3]
            return ((pc[..., :2] / pc[..., 2:] - pb[..., :2] / pb[..., 2:]) * pb[..., 2:]).ravel()
        dr = Rotation.from_matrix(C[:, :3, :3] @ RBt).as_rotvec()
        if W is not None:
            return np.einsum("mij,mj->mi", W, np.hstack([C[:, :3, 3] - B[:, :3, 3], dr])).ravel()
        return np.hstack([C[:, :3, 3] - B[:, :3, 3], length_scale_m * dr]).ravel()

    res, f = _robust_fit(fun, np.zeros(12), 0.5 if W is not None else 1e-5, loss, f_scale=f_scale)
    X, Y = unpack(res.x)
    dt, dr = chain_residuals(X, Y, T_base_flange, B, sol.mount)
    if residual == "points":
        st = np.sqrt((res.fun.reshape(len(B), -1) ** 2).sum(axis=1) / len(Pv))  # RMS over the virtual points
    elif W is not None:
        st = np.sqrt((np.einsum("mij,mj->mi", W, np.hstack([dt, dr])) ** 2).sum(axis=1) / 6.0)  # √(d² / 6), σ
    else:
        st = np.sqrt((dt ** 2).sum(axis=1) + (length_scale_m ** 2) * (dr ** 2).sum(axis=1))
    refined = HandEyeSolution(sol.mount, _refined_name(sol.method), _orthonormalize(X), _orthonormalize(Y))
    return ChainFit(refined, "pose-loop", float(np.sqrt((st ** 2).mean())), st, f,
                    station_t_m=np.linalg.norm(dt, axis=1), station_r_rad=np.linalg.norm(dr, axis=1),
                    length_scale_m=length_scale_m,
                    covariance=None if W is None else np.asarray(covariance, np.float64))


def viewed_centre(T_cam_target: np.ndarray) -> np.ndarray:
    """The point of the target plane (z = 0) the cameras look at: the median over the stations of
    where the optical axis meets it, in the target frame (3,) — the board's centre as a rule."""
    B = np.asarray(T_cam_target, np.float64)
    Rt = np.transpose(B[:, :3, :3], (0, 2, 1))
    c = -np.einsum("mij,mj->mi", Rt, B[:, :3, 3])  # camera centres in the target frame
    d = Rt[:, :, 2]  # optical axes
    s = -c[:, 2] / np.where(np.abs(d[:, 2]) > 1e-9, d[:, 2], 1e-9)
    p = c + s[:, None] * d
    return np.array([np.median(p[:, 0]), np.median(p[:, 1]), 0.0])


def _refined_name(method: str) -> str:
    return method if method.endswith("+refined") else f"{method}+refined"


def _stack_points(image_points, object_points):
    uv = [np.asarray(u, np.float64).reshape(-1, 2) for u in image_points]
    P = [np.asarray(o, np.float64).reshape(-1, 3) for o in object_points]
    if len(uv) != len(P) or any(len(a) != len(b) for a, b in zip(uv, P)):
        raise CalibrationError("each station needs as many image points as target points")
    idx = np.concatenate([np.full(len(u), i) for i, u in enumerate(uv)])
    return np.concatenate(uv), np.concatenate(P), idx


def _project(T: np.ndarray, P: np.ndarray, idx: np.ndarray, K: np.ndarray, dist5: np.ndarray) -> np.ndarray:
    """Pixels of the target points P (N, 3), point n seen through T[idx[n]] (camera ← target)."""
    from peghole.sensors.optics import distort_normalized

    pc = np.einsum("nij,nj->ni", T[idx, :3, :3], P) + T[idx, :3, 3]
    xn = distort_normalized(pc[:, :2] / pc[:, 2:3], dist5)
    return xn * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]


def station_rms(r: np.ndarray, idx: np.ndarray, n: int) -> np.ndarray:
    """RMS pixel error per station from (N, 2) residuals and each point's station."""
    s = np.bincount(idx, weights=(r ** 2).sum(axis=1), minlength=n)
    c = np.bincount(idx, minlength=n)
    return np.sqrt(s / np.maximum(c, 1))


def chain_reprojection(X: np.ndarray, Y: np.ndarray, T_base_flange: np.ndarray, image_points, object_points,
                       K: np.ndarray, dist: np.ndarray, mount: Mount) -> np.ndarray:
    """The chain's pixel error per station (RMS over its points) for a given X, Y, K, dist."""
    uv, P, idx = _stack_points(image_points, object_points)
    T = chain_target_poses(X, Y, T_base_flange, mount)
    d5 = np.concatenate([np.asarray(dist, np.float64).ravel(), np.zeros(5)])[:5]
    return station_rms(_project(T, P, idx, np.asarray(K, np.float64), d5) - uv, idx, len(T))


def refine_chain(sol: HandEyeSolution, T_base_flange: np.ndarray, image_points: Sequence[np.ndarray],
                 object_points: Sequence[np.ndarray], K: np.ndarray, dist: np.ndarray, *,
                 intrinsics: bool = False, dist_free: tuple[int, ...] = (0, 1, 4),
                 loss: str = ROBUST_LOSS, robot_sigma: tuple[float, float] | str | None = None,
                 px_sigma: float | None = None, f_scale: float | None = None, vce_iterations: int = 5,
                 vce_stop: tuple[float, float] | None = None) -> ChainFit:
    """The refinement after the closed forms: X and Y (and with ``intrinsics`` fx, fy, cx, cy and
    the distortion terms ``dist_free`` of k1 k2 p1 p2 k3) by least squares with a robust loss on
    the pixel error of every target point projected through the chain X⁻¹ G_i⁻¹ Y — no per-image
    PnP pose, so PnP's poorly measured depth gets its proper small weight.

    With ``robot_sigma`` = (σ_t m, σ_r rad) the robot's reported poses are measurements too: each
    station gets a correction δ_i (rotation vector, translation) of its flange pose, G_i exp(δ_i),
    held to the report by the residual δ_i / σ beside the pixel errors / ``px_sigma`` (default:
    the per-view PnP residual, which estimates the detector's noise) — a bundle adjustment in which
    neither the camera nor the robot is taken as exact. ``robot_sigma="auto"``: the three noise
    levels (pixels, robot translation, robot rotation) estimated from the data by variance
    component estimation (Förstner): each group's σ² rescaled by its residual sum of squares over
    its redundancy, ``vce_iterations`` times, from 0.2 mm / 0.02°; the estimates come back in
    ``ChainFit.robot_sigma`` / ``px_sigma``; ``vce_stop`` = (σ_t m, σ_r rad): stop estimating once the
    robot's noise exceeds it (the caller will not keep such a fit: the robot's error is systematic)."""
    auto = isinstance(robot_sigma, str)
    if auto and robot_sigma != "auto":
        raise CalibrationError(f"robot_sigma={robot_sigma!r}: give (σ_t m, σ_r rad), 'auto' or None")
    if auto:
        robot_sigma = (2e-4, np.radians(0.02))
    T_base_flange = np.asarray(T_base_flange, np.float64)
    G = _loop_inputs(T_base_flange, sol.mount)
    Ginv = _inverse_stack(G)
    uv, P, idx = _stack_points(image_points, object_points)
    K0 = np.asarray(K, np.float64)
    d0 = np.concatenate([np.asarray(dist, np.float64).ravel(), np.zeros(5)])[:5]
    free = list(dist_free) if intrinsics else []
    n_glob = 12 + (4 + len(free) if intrinsics else 0)
    M = len(G)
    n_par = n_glob + (6 * M if robot_sigma is not None else 0)
    if robot_sigma is not None and px_sigma is None:
        px_sigma = _pnp_px_sigma(uv, P, idx, M, K0, d0)
    W = {"px": 1.0 / px_sigma if robot_sigma is not None else 1.0, "rob": None}

    def set_robot(sig):
        W["rob"] = np.tile(np.r_[np.full(3, 1 / sig[1]), np.full(3, 1 / sig[0])], M)

    if robot_sigma is not None:
        set_robot(robot_sigma)

    def unpack(x):
        X, Y = _corrected(sol.X, x[0:6]), _corrected(sol.Y, x[6:12])
        Km, dm = K0, d0
        if intrinsics:
            f = K0[0, 0]
            Km = np.array([[K0[0, 0] * (1 + x[12]), 0, K0[0, 2] + f * x[14]],
                           [0, K0[1, 1] * (1 + x[13]), K0[1, 2] + f * x[15]], [0, 0, 1]])
            dm = d0.copy()
            dm[free] += x[16:16 + len(free)]
        return X, Y, Km, dm

    def chain_inv(x):
        if robot_sigma is None:
            return Ginv
        d = x[n_glob:].reshape(M, 6)
        D = np.zeros((M, 4, 4))
        D[:, :3, :3], D[:, :3, 3], D[:, 3, 3] = Rotation.from_rotvec(d[:, :3]).as_matrix(), d[:, 3:], 1.0
        # δ_i corrects the reported T_base_flange in the flange frame, T_base_flange exp(δ_i): in-hand
        # G_i⁻¹ becomes exp(−δ_i) G_i⁻¹; to-hand (G_i = T_flange_base) G_i⁻¹ = T_base_flange exp(δ_i)
        return _inverse_stack(D) @ Ginv if sol.mount == "in-hand" else Ginv @ D

    def fun(x):
        X, Y, Km, dm = unpack(x)
        T = spatial.invert(X) @ chain_inv(x) @ Y
        r = (_project(T, P, idx, Km, dm) - uv).ravel()
        return r if robot_sigma is None else np.concatenate([W["px"] * r, W["rob"] * x[n_glob:]])

    sparsity = None
    if robot_sigma is not None:  # station i's pixels depend on the globals and on δ_i only
        from scipy.sparse import coo_matrix

        n_r = 2 * len(idx)
        pix = np.repeat(np.arange(n_r), n_glob), np.tile(np.arange(n_glob), n_r)  # every pixel: the globals
        st_r = np.repeat(np.arange(n_r), 6)  # pixel 2n(+1) of station idx[n]: its δ
        st_c = (n_glob + 6 * np.repeat(idx, 2)[:, None] + np.arange(6)).ravel()
        rob = n_r + np.arange(6 * M), n_glob + np.arange(6 * M)  # δ's own residuals
        rows = np.concatenate([pix[0], st_r, rob[0]])
        cols = np.concatenate([pix[1], st_c, rob[1]])
        sparsity = coo_matrix((np.ones(len(rows), int), (rows, cols)), shape=(n_r + 6 * M, n_par)).tocsr()
    x0 = np.zeros(n_par)
    sig, stopped = None, False
    if auto:  # variance components: pixels, robot rotation, robot translation
        from scipy.optimize import least_squares

        n_r = 2 * len(idx)
        rot = n_r + (6 * np.arange(M)[:, None] + np.arange(3)).ravel()
        groups = {"px": np.arange(n_r), "r": rot, "t": rot + 3}
        sig = {"px": px_sigma, "t": robot_sigma[0], "r": robot_sigma[1]}
        for _ in range(vce_iterations):
            res = least_squares(fun, x0, method="trf", x_scale="jac", jac_sparsity=sparsity, tr_solver="lsmr",
                                max_nfev=30)  # the noise levels need no converged fit each round
            x0 = res.x
            J = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
            # the hat matrix's diagonal h = diag(J (JᵀJ)⁻¹ Jᵀ), by Cholesky (no SVD: pinv took 0.5 s under load)
            N = J.T @ J
            Lc = np.linalg.cholesky(N + np.eye(len(N)) * 1e-12 * np.trace(N) / len(N))
            h = (np.linalg.solve(Lc, J.T) ** 2).sum(axis=0)
            for g, rows in groups.items():
                red = len(rows) - float(h[rows].sum())
                if red > 1.0:
                    sig[g] *= float(np.sqrt((res.fun[rows] ** 2).sum() / red))
            sig["t"] = float(np.clip(sig["t"], 1e-6, 0.05))
            sig["r"] = float(np.clip(sig["r"], 1e-6, np.radians(5.0)))
            W["px"] = 1.0 / sig["px"]
            set_robot((sig["t"], sig["r"]))
            if vce_stop is not None and (sig["t"] > vce_stop[0] or sig["r"] > vce_stop[1]):
                stopped = True
                break
    if stopped:  # not to be kept: the last round's fit is the answer, no robust pass
        f = float("inf")
    else:
        res, f = _robust_fit(fun, x0, 0.05 * W["px"], loss, sparsity, f_scale)
    X, Y, Km, dm = unpack(res.x)
    r = res.fun[:2 * len(idx)].reshape(-1, 2) / W["px"]
    st = station_rms(r, idx, len(G))
    refined = HandEyeSolution(sol.mount, _refined_name(sol.method), _orthonormalize(X), _orthonormalize(Y))
    corr = cov = None
    if robot_sigma is not None:  # how far the bundle adjustment moved each robot pose
        d = res.x[n_glob:].reshape(M, 6)
        corr = np.column_stack([np.linalg.norm(d[:, 3:], axis=1), np.linalg.norm(d[:, :3], axis=1)])
        J = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
        N = J.T @ J  # whitened residuals: (JᵀJ)⁻¹ is the covariance; X, Y its first 12 rows
        cov = np.linalg.inv(N + np.eye(len(N)) * 1e-12 * np.trace(N) / len(N))[:12, :12]
    return ChainFit(refined, "reprojection", float(np.sqrt((r ** 2).sum(axis=1).mean())), st, f, Km, dm,
                    robot_sigma=None if robot_sigma is None else ((sig["t"], sig["r"]) if sig else tuple(robot_sigma)),
                    px_sigma=(sig["px"] if sig else px_sigma), station_correction=corr, cov_xy=cov)


# --- leave-one-out on top of the refinement --------------------------------------------------------
@dataclass(frozen=True)
class Removal:
    """One station dropped by the leave-one-out filter: the fit's RMS over the stations kept
    before and after (px or m, as the fit)."""

    index: int
    rms_before: float
    rms_after: float

    def reason(self, unit: str, scale: float = 1.0) -> str:
        return (f"without it the refined chain's RMS over the kept stations fell from {self.rms_before * scale:.3g} "
                f"to {self.rms_after * scale:.3g} {unit} ({100 * (self.rms_after / self.rms_before - 1):+.0f} %)")


def filter_refined(fit, n: int, first: ChainFit, *, max_removed: int = 5, min_samples: int = 8,
                   min_relative_improvement: float = 0.1,
                   candidates: int | None = 6) -> tuple[ChainFit, tuple[int, ...], tuple[Removal, ...]]:
    """Seed 002's leave-one-out filter (Fig. 4) on the refined chain instead of E: drop in turn
    each kept station, refine on the rest (``fit(keep, start) -> ChainFit``, started from the
    current fit), and remove the station whose absence lowers the RMS most if it lowers it by more
    than ``min_relative_improvement``; repeat at most ``max_removed`` times, never below
    ``min_samples``. Only the ``candidates`` stations of the largest residual under the current fit
    are tried (None: all; a station whose absence helps most is one the fit leaves far off).
    Returns the final fit (on the kept stations), the kept indices, the removals."""
    keep, cur, removals = list(range(n)), first, []
    while len(removals) < max_removed and len(keep) > min_samples:
        trials = []
        order = np.argsort(-np.asarray(cur.station))
        tried = [keep[j] for j in (order if candidates is None else order[:candidates])]
        for i in tried:
            rest = [k for k in keep if k != i]
            try:
                trials.append((fit(rest, cur), i))
            except CalibrationError:
                continue
        if not trials:
            break
        best, i_min = min(trials, key=lambda t: t[0].rms)
        if not best.rms < (1.0 - min_relative_improvement) * cur.rms:
            break
        removals.append(Removal(i_min, cur.rms, best.rms))
        keep.remove(i_min)
        cur = best
    return cur, tuple(keep), tuple(removals)
