"""Hand–eye calibration AX = XB with the leave-one-out data filtering of seed 002 (sec. 2).

Two mountings, one notation. Per sample i the robot reports ``T_base_flange[i]`` and the
camera sees the target at ``T_cam_target[i]`` (PnP). The unknowns:

=============  =================================  ==================================
mount          X (what the cell needs)            Y (the other constant)
=============  =================================  ==================================
``in-hand``    ``T_flange_cam`` (seed 000 cell)   ``T_base_target`` (target on the table)
``to-hand``    ``T_base_cam``   (seed 002 cell)   ``T_flange_target`` (target on the flange)
=============  =================================  ==================================

Closing the loop per sample: in-hand ``T_base_flange X T_cam_target = Y``; to-hand
``T_flange_base X T_cam_target = Y``. Eliminating Y between two samples gives AX = XB (eq. 1),
which OpenCV solves (``cv2.calibrateHandEye``: Tsai, Park, Horaud, Andreff, Daniilidis); the
robot-world/hand-eye form AX = ZB estimates X and Y together (``cv2.calibrateRobotWorldHandEye``:
Shah, Li).

The seed's quality figure is the *reprojection error* E (eq. 2–3): each sample maps a target point
p through the loop, p_i = Ā_i⁻¹ X B̄_i p (eq. 2, to-hand: into the flange frame; in-hand the same
loop into the base frame), and E = sqrt(Σ ‖p_i − p̄‖² / n) (eq. 3) — the spread of a point that
should not move. The data filtering (Fig. 4) drops, one at a time, the sample whose removal
lowers E most. The point-to-point check (Fig. 15–16) compares where the calibrated chain puts
target points with where they really are.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Sequence

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from peghole import spatial
from peghole.calibration.diagnostics import warn
from peghole.errors import CalibrationError

Mount = Literal["in-hand", "to-hand"]
MOUNTS: tuple[str, ...] = ("in-hand", "to-hand")
#: AX = XB methods of cv2.calibrateHandEye
AX_XB_METHODS = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
                 "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                 "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
#: AX = ZB methods of cv2.calibrateRobotWorldHandEye
AX_ZB_METHODS = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
METHODS: tuple[str, ...] = tuple(AX_XB_METHODS) + tuple(AX_ZB_METHODS)


@dataclass(frozen=True)
class HandEyeSolution:
    """X and Y of one solve (see the module table), (4, 4) float64, metres."""

    mount: str
    method: str
    X: np.ndarray
    Y: np.ndarray

    @property
    def T_flange_cam(self) -> np.ndarray:
        if self.mount != "in-hand":
            raise CalibrationError("an eye-to-hand calibration has no T_flange_cam; use T_base_cam")
        return self.X

    @property
    def T_base_cam_fixed(self) -> np.ndarray:
        if self.mount != "to-hand":
            raise CalibrationError("an eye-in-hand camera moves; use T_base_cam(T_base_flange)")
        return self.X

    def T_base_cam(self, T_base_flange: np.ndarray) -> np.ndarray:
        """Where the calibrated chain puts the camera when the flange is at ``T_base_flange``."""
        return T_base_flange @ self.X if self.mount == "in-hand" else self.X


def check_mount(mount: str) -> str:
    if mount not in MOUNTS:
        raise CalibrationError(f"mount={mount!r}; use 'in-hand' (camera on the flange) or 'to-hand' "
                               "(fixed camera, target on the flange)")
    return mount


def _stack(T: Sequence[np.ndarray] | np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"{name} must be a finite (M, 4, 4) stack of transforms, got shape {T.shape}")
    for i, Ti in enumerate(T):
        spatial.check_transform(Ti, f"{name}[{i}]")
    return T


def _loop_inputs(T_base_flange: np.ndarray, mount: str) -> np.ndarray:
    """The robot side of the loop: in-hand T_base_flange, to-hand T_flange_base."""
    return T_base_flange if mount == "in-hand" else np.array([spatial.invert(T) for T in T_base_flange])


# --- diversity -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DiversityReport:
    """How well a set of robot poses constrains AX = XB: the largest relative rotation between two
    poses (rad), and the spread of the relative-rotation axes (the second-largest eigenvalue of
    their angle-weighted scatter over the largest; 0 = all motions about one axis)."""

    n_poses: int
    max_relative_angle_rad: float
    axis_spread: float


def rotation_diversity(T_base_flange: np.ndarray) -> DiversityReport:
    R = Rotation.from_matrix(np.asarray(T_base_flange)[:, :3, :3])
    n = len(R)
    # the relative rotation of every pair of poses, as a rotation vector (the motions A_ij of eq. 1)
    rv = np.concatenate([(R[i].inv() * R[i + 1:]).as_rotvec() for i in range(n - 1)]) if n > 1 else np.zeros((0, 3))
    ang = np.linalg.norm(rv, axis=1)
    if len(ang) == 0 or ang.max() < 1e-9:
        return DiversityReport(n, 0.0, 0.0)
    S = rv.T @ rv  # angle-weighted scatter of the axes
    ev = np.sort(np.linalg.eigvalsh(S))[::-1]
    return DiversityReport(n, float(ang.max()), float(ev[1] / ev[0]))


def check_rotation_diversity(T_base_flange: np.ndarray, *, min_poses: int = 3, min_angle_deg: float = 10.0,
                             min_axis_spread: float = 0.05, names: Sequence[str] | None = None) -> DiversityReport:
    """Raise ``CalibrationError`` with an explanation when the poses cannot determine X."""
    T_base_flange = np.asarray(T_base_flange, np.float64)
    n = len(T_base_flange)
    if n < min_poses:
        raise CalibrationError(f"hand-eye calibration needs at least {min_poses} poses (3 give the 2 motions "
                               f"AX = XB needs; 15-25 are recommended), got {n}")
    rep = rotation_diversity(T_base_flange)
    if np.degrees(rep.max_relative_angle_rad) < min_angle_deg:
        raise CalibrationError(
            f"the {n} poses' rotations are too similar: the largest rotation between two poses is "
            f"{np.degrees(rep.max_relative_angle_rad):.2f}°, need ≥ {min_angle_deg:.0f}°. A pure translation "
            "leaves the rotation of X (and the translation along the axes) undetermined; tilt the flange "
            "by 15-40° about different axes between the poses")
    if rep.axis_spread < min_axis_spread:
        raise CalibrationError(
            f"the {n} poses rotate about nearly one axis (axis spread {rep.axis_spread:.3f} < {min_axis_spread}): "
            "AX = XB needs at least two motions with non-parallel rotation axes; add poses tilted about a "
            "second axis")
    # duplicated poses carry no motion: name them
    dup = []
    for i in range(n):
        for j in range(i + 1, n):
            t, r = spatial.pose_error(T_base_flange[i], T_base_flange[j])
            if t < 1e-4 and r < np.radians(0.05):
                dup.append((i, j))
    if dup:
        nm = (lambda k: names[k]) if names is not None else (lambda k: f"pose {k}")
        warn("duplicated robot poses (no motion between them): "
             + ", ".join(f"{nm(i)} = {nm(j)}" for i, j in dup))
    return rep


# --- solvers --------------------------------------------------------------------------------------
def _mean_pose(T: np.ndarray) -> np.ndarray:
    return spatial.transform_from(Rotation.from_matrix(T[:, :3, :3]).mean().as_matrix(), T[:, :3, 3].mean(axis=0))


def solve_hand_eye(T_base_flange: np.ndarray, T_cam_target: np.ndarray, mount: Mount = "in-hand",
                   method: str = "daniilidis") -> HandEyeSolution:
    """X and Y from M samples with one OpenCV method (``METHODS``)."""
    check_mount(mount)
    T_base_flange = _stack(T_base_flange, "T_base_flange")
    T_cam_target = _stack(T_cam_target, "T_cam_target")
    if len(T_base_flange) != len(T_cam_target):
        raise CalibrationError(f"{len(T_base_flange)} robot poses but {len(T_cam_target)} target poses; "
                               "each robot pose needs the target pose seen from it")
    if len(T_base_flange) < 3:
        raise CalibrationError(f"hand-eye calibration needs at least 3 samples, got {len(T_base_flange)}")
    G = _loop_inputs(T_base_flange, mount)  # in-hand: T_base_flange; to-hand: T_flange_base
    if method in AX_XB_METHODS:
        # eq. 1: A_i X = X B_i with A from G, B from T_cam_target (OpenCV's "gripper2base" / "target2cam")
        R, t = cv2.calibrateHandEye(G[:, :3, :3], G[:, :3, 3].reshape(-1, 3, 1), T_cam_target[:, :3, :3],
                                    T_cam_target[:, :3, 3].reshape(-1, 3, 1), method=AX_XB_METHODS[method])
        X = spatial.transform_from(R, t.ravel())
        if not np.all(np.isfinite(X)):
            raise CalibrationError(f"{method} gave a non-finite X; the poses are degenerate")
        X = _orthonormalize(X)  # on inconsistent data OpenCV's R may be far from a rotation
        # Y: the mean over samples of the closed loop G X T_cam_target
        Y = _mean_pose(np.array([Gi @ X @ Bi for Gi, Bi in zip(G, T_cam_target)]))
    elif method in AX_ZB_METHODS:
        # AX = ZB: T_cam_target = T_cam_G · G⁻¹ · Y per sample, with OpenCV's "world" = the target and
        # "base2gripper" = G⁻¹ (in-hand T_flange_base, to-hand T_base_flange)
        Gi = np.array([spatial.invert(g) for g in G])
        R_yw, t_yw, R_cg, t_cg = cv2.calibrateRobotWorldHandEye(
            T_cam_target[:, :3, :3], T_cam_target[:, :3, 3].reshape(-1, 3, 1), Gi[:, :3, :3],
            Gi[:, :3, 3].reshape(-1, 3, 1), method=AX_ZB_METHODS[method])
        X = spatial.invert(spatial.transform_from(R_cg, t_cg.ravel()))  # T_G_cam
        Y = spatial.invert(spatial.transform_from(R_yw, t_yw.ravel()))  # OpenCV's base2world, inverted
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(Y))):
            raise CalibrationError(f"{method} gave a non-finite X; the poses are degenerate")
    else:
        raise CalibrationError(f"unknown hand-eye method {method!r}; use one of {list(METHODS)}")
    X = _orthonormalize(X)
    return HandEyeSolution(mount, method, X, _orthonormalize(Y))


def _orthonormalize(T: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    return spatial.transform_from(R, T[:3, 3])


# --- eq. 2-3: the reprojection error E ------------------------------------------------------------
def loop_points(X: np.ndarray, T_base_flange: np.ndarray, T_cam_target: np.ndarray, mount: Mount,
                points_target: np.ndarray) -> np.ndarray:
    """eq. 2: every sample's estimate of the target points in the frame where they stay put —
    the flange frame (to-hand: Ā_i⁻¹ X B̄_i p) or the base frame (in-hand: Ā_i X B̄_i p).
    Returns (M, K, 3) metres for (K, 3) points."""
    G = _loop_inputs(np.asarray(T_base_flange, np.float64), mount)
    loops = G @ X @ np.asarray(T_cam_target, np.float64)  # (M, 4, 4)
    P = np.asarray(points_target, np.float64).reshape(-1, 3)
    return np.einsum("mij,kj->mki", loops[:, :3, :3], P) + loops[:, None, :3, 3]


def reprojection_error(X: np.ndarray, T_base_flange: np.ndarray, T_cam_target: np.ndarray, mount: Mount,
                       points_target: np.ndarray) -> tuple[float, np.ndarray]:
    """eq. 3: E = sqrt(Σ_i ‖p_i − p̄‖² / n) (metres), averaged over the K points given, and each
    sample's deviation ‖p_i − p̄‖ (M,), RMS over the points."""
    p = loop_points(X, T_base_flange, T_cam_target, mount, points_target)
    d2 = ((p - p.mean(axis=0)) ** 2).sum(axis=2)  # (M, K)
    return float(np.sqrt(d2.mean())), np.sqrt(d2.mean(axis=1))


def sample_deviations(X: np.ndarray, T_base_flange: np.ndarray, T_cam_target: np.ndarray, mount: Mount,
                      points_target: np.ndarray, reference: Sequence[int] | None = None) -> np.ndarray:
    """‖p_i − p̄‖ (M,) m, RMS over the points, with p̄ the mean over the samples ``reference``
    (all by default; after filtering, the kept ones — so a removed sample shows how far off it is)."""
    p = loop_points(X, T_base_flange, T_cam_target, mount, points_target)
    ref = slice(None) if reference is None else list(reference)
    return np.sqrt(((p - p[ref].mean(axis=0)) ** 2).sum(axis=2).mean(axis=1))


def target_centre(points_target: np.ndarray) -> np.ndarray:
    """The point p of eq. 2: the centre of the target's features, (1, 3)."""
    return np.asarray(points_target, np.float64).reshape(-1, 3).mean(axis=0, keepdims=True)


# --- Fig. 4: leave-one-out data filtering ----------------------------------------------------------
@dataclass(frozen=True)
class FilterResult:
    """The filtered solution, its E (m), the samples removed (indices into the input, in removal
    order) and E before each removal and after the last (len = removed + 1)."""

    solution: HandEyeSolution
    E_m: float
    removed: tuple[int, ...]
    E_history_m: tuple[float, ...]
    kept: tuple[int, ...] = field(default=())


def filter_samples(T_base_flange: np.ndarray, T_cam_target: np.ndarray, mount: Mount, method: str,
                   points_target: np.ndarray, *, max_removed: int = 5, min_samples: int = 8,
                   min_relative_improvement: float = 0.1) -> FilterResult:
    """Seed 002 Fig. 4. Solve X on all M samples and compute E; remove each remaining sample in
    turn, solve X_i and E_i on the rest; if the smallest E_i beats E, drop that sample and repeat,
    at most ``max_removed`` times and never below ``min_samples``.

    "Beats" means E_min < (1 − ``min_relative_improvement``) E. The seed's rule is E_min ≤ E
    (``min_relative_improvement=0``), which on good data keeps removing good samples — dropping the
    sample farthest from p̄ always shrinks the spread a little (≈ 5 % for M = 20 Gaussian samples);
    an outlier of a few mm shrinks it by far more than 10 %.
    """
    T_base_flange = np.asarray(T_base_flange, np.float64)
    T_cam_target = np.asarray(T_cam_target, np.float64)
    keep = list(range(len(T_base_flange)))
    sol = solve_hand_eye(T_base_flange, T_cam_target, mount, method)
    E, _ = reprojection_error(sol.X, T_base_flange, T_cam_target, mount, points_target)
    removed, history = [], [E]
    while len(removed) < max_removed and len(keep) > min_samples:
        # remove one set of data in turn: X_i, E_i for each remaining i
        trials = []
        for i in keep:
            rest = [k for k in keep if k != i]
            try:
                s_i = solve_hand_eye(T_base_flange[rest], T_cam_target[rest], mount, method)
            except CalibrationError:
                continue
            E_i, _ = reprojection_error(s_i.X, T_base_flange[rest], T_cam_target[rest], mount, points_target)
            trials.append((E_i, i, s_i))
        if not trials:
            break
        E_min, i_min, s_min = min(trials, key=lambda t: t[0])
        # E_min against E: keep the removal only while it helps
        if not E_min < (1.0 - min_relative_improvement) * E:
            break
        keep.remove(i_min)
        removed.append(i_min)
        E, sol = E_min, s_min
        history.append(E)
    return FilterResult(sol, E, tuple(removed), tuple(history), tuple(keep))


# --- joint refinement on the image (what OpenCV lacks) ---------------------------------------------
@dataclass(frozen=True)
class RefineResult:
    """A solution refined on the pixel reprojection of every target point through the chain, the
    target scale it implies (1 = as specified; only when estimated), the RMS (px) overall and
    per view, and the 1-sigma uncertainty of the scale from the Gauss-Newton covariance."""

    solution: HandEyeSolution
    scale: float
    rms_px: float
    view_rms_px: np.ndarray
    scale_std: float = 0.0


def chain_target_poses(X: np.ndarray, Y: np.ndarray, T_base_flange: np.ndarray, mount: Mount) -> np.ndarray:
    """T_cam_target that the calibrated chain predicts per sample: X⁻¹ G⁻¹ Y (M, 4, 4)."""
    G = _loop_inputs(np.asarray(T_base_flange, np.float64), mount)
    Xi = spatial.invert(X)
    return np.array([Xi @ spatial.invert(g) @ Y for g in G])


def refine_reprojection(sol: HandEyeSolution, T_base_flange: np.ndarray, image_points: Sequence[np.ndarray],
                        object_points: Sequence[np.ndarray], K: np.ndarray, dist: np.ndarray, *,
                        estimate_scale: bool = False) -> RefineResult:
    """Refine X and Y together (and optionally one scale of the target) by least squares on the
    pixel error of every target point projected through the chain X⁻¹ G_i⁻¹ Y — the calibrated
    camera's view instead of per-image PnP poses, so depth, the worst-measured direction of PnP,
    gets its proper (small) weight. A wrong printed size shows up as a scale ≠ 1: the robot's
    translations fix the metric scale that a single image cannot."""
    from scipy.optimize import least_squares

    from peghole.sensors.optics import distort_normalized

    G = _loop_inputs(np.asarray(T_base_flange, np.float64), sol.mount)
    Ginv = np.array([spatial.invert(g) for g in G])
    uv = [np.asarray(u, np.float64).reshape(-1, 2) for u in image_points]
    P = [np.asarray(o, np.float64).reshape(-1, 3) for o in object_points]
    K = np.asarray(K, np.float64)
    dist = np.asarray(dist, np.float64).ravel()
    dist5 = np.concatenate([dist, np.zeros(5)])[:5]

    def unpack(x):
        Xm = spatial.transform_from_rotvec(x[0:3], x[3:6]) @ sol.X
        Ym = spatial.transform_from_rotvec(x[6:9], x[9:12]) @ sol.Y
        return Xm, Ym, (1.0 + x[12]) if estimate_scale else 1.0

    def residuals(x):
        Xm, Ym, sc = unpack(x)
        Xi = spatial.invert(Xm)
        out = []
        for g, u, p in zip(Ginv, uv, P):
            T = Xi @ g @ Ym
            pc = (sc * p) @ T[:3, :3].T + T[:3, 3]
            xn = distort_normalized(pc[:, :2] / pc[:, 2:3], dist5)
            out.append((xn * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]] - u).ravel())
        return np.concatenate(out)

    x0 = np.zeros(13 if estimate_scale else 12)
    # small steps: parameters are corrections (rad, m) around the closed-form solution
    res = least_squares(residuals, x0, method="lm", x_scale=np.full(len(x0), 1e-3))
    Xm, Ym, sc = unpack(res.x)
    r = res.fun.reshape(-1, 2)
    counts = np.cumsum([0] + [len(u) for u in uv])
    view = np.array([np.sqrt((r[a:b] ** 2).sum(axis=1).mean()) for a, b in zip(counts[:-1], counts[1:])])
    sc_std = 0.0
    if estimate_scale:
        dof = max(1, r.size - len(x0))
        sigma2 = float((res.fun ** 2).sum() / dof)
        cov = np.linalg.pinv(res.jac.T @ res.jac) * sigma2
        sc_std = float(np.sqrt(max(cov[12, 12], 0.0)))
    refined = HandEyeSolution(sol.mount, f"{sol.method}+reprojection", _orthonormalize(Xm), _orthonormalize(Ym))
    return RefineResult(refined, float(sc), float(np.sqrt((r ** 2).sum(axis=1).mean())), view, sc_std)


# --- Fig. 15-16: point-to-point check -------------------------------------------------------------
def point_to_point_error(T_base_cam: np.ndarray, T_cam_target: np.ndarray, points_target: np.ndarray,
                         points_base_true: np.ndarray) -> np.ndarray:
    """Distances (V, K) metres between where the calibrated chain puts K target points in V check
    views — ``T_base_cam[v] @ T_cam_target[v] @ p`` — and where they really are
    (``points_base_true`` (V, K, 3), e.g. touched by a thimble on the robot)."""
    loops = np.asarray(T_base_cam, np.float64) @ np.asarray(T_cam_target, np.float64)
    P = np.asarray(points_target, np.float64).reshape(-1, 3)
    pred = np.einsum("vij,kj->vki", loops[:, :3, :3], P) + loops[:, None, :3, 3]
    return np.linalg.norm(pred - np.asarray(points_base_true, np.float64), axis=2)


def mount_error(X_est: np.ndarray, X_true: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error rad) of an estimated mount against the truth."""
    return spatial.pose_error(X_est, X_true)


# --- residual diagnostics -------------------------------------------------------------------------
def flag_bad_samples(deviation_m: np.ndarray, names: Sequence[str], *, abs_threshold_m: float = 0.002,
                     factor: float = 4.0) -> list[str]:
    """Names of samples whose deviation ‖p_i − p̄‖ exceeds both ``abs_threshold_m`` and ``factor``
    times the median: the images and poses to re-take or drop."""
    med = float(np.median(deviation_m))
    return [names[i] for i, d in enumerate(deviation_m) if d > abs_threshold_m and d > factor * med]


# --- the chain refinement after the closed forms ---------------------------------------------------
#: the loss of the refinements (scipy.optimize.least_squares): soft_l1 = sqrt(1 + r²) − 1, quadratic
#: below f_scale and linear above, so that a bad station pulls with a constant force
ROBUST_LOSS = "soft_l1"
#: pose-loop refinement: an angle error θ counts as θ · L metres, the displacement of a point L from
#: the target origin (about half a target's size)
LOOP_LENGTH_SCALE_M = 0.1


@dataclass(frozen=True)
class ChainFit:
    """X and Y refined through the chain X⁻¹ G_i⁻¹ Y on every station.

    ``kind`` ``"reprojection"``: the pixel error of every target point (``rms`` and ``station`` in
    px, RMS over the station's points; ``K``/``dist`` the intrinsics used, refined when asked);
    ``"pose-loop"``: the chain's target pose against the measured one per station (``rms`` and
    ``station`` in metres: translation and L·angle together, ``station_t_m``/``station_r_rad`` apart).
    ``f_scale`` is where the robust loss turns linear (px or m)."""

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


def chain_residuals(X: np.ndarray, Y: np.ndarray, T_base_flange: np.ndarray, T_cam_target: np.ndarray,
                    mount: Mount) -> tuple[np.ndarray, np.ndarray]:
    """Per station the chain's target pose C_i = X⁻¹ G_i⁻¹ Y against the measured T_cam_target:
    the target origin's offset t_C − t_B (M, 3) m in the camera frame, and the rotation vector of
    R_C R_Bᵀ (M, 3) rad."""
    C = chain_target_poses(X, Y, T_base_flange, mount)
    B = np.asarray(T_cam_target, np.float64)
    dR = C[:, :3, :3] @ np.transpose(B[:, :3, :3], (0, 2, 1))
    return C[:, :3, 3] - B[:, :3, 3], Rotation.from_matrix(dR).as_rotvec()


def refine_pose_loop(sol: HandEyeSolution, T_base_flange: np.ndarray, T_cam_target: np.ndarray, *,
                     length_scale_m: float = LOOP_LENGTH_SCALE_M, loss: str = ROBUST_LOSS,
                     f_scale: float | None = None, residual: str = "pose",
                     centre_target: np.ndarray | None = None) -> ChainFit:
    """Pose pairs without image points: refine X and Y on the pose loop with a robust loss.

    ``residual="pose"``: per station (t_C − t_B, L · rotvec(R_C R_Bᵀ)) in metres
    (``chain_residuals``), every direction alike. ``"points"``: a virtual target instead — the
    centre (``centre_target``, default ``viewed_centre``: where the cameras look) and four corners ±L of a square, seen
    through the chain and through the measured pose, compared in the image (normalized
    coordinates × the measured depth, metres): the weighting of a reprojection error, with PnP's
    poorly measured depth and tilt counting little."""
    if residual not in ("pose", "points"):
        raise CalibrationError(f"residual {residual!r}; use pose or points")
    T_base_flange = np.asarray(T_base_flange, np.float64)
    B = np.asarray(T_cam_target, np.float64)
    Ginv = _inverse_stack(_loop_inputs(T_base_flange, sol.mount))
    RBt = np.transpose(B[:, :3, :3], (0, 2, 1))
    c0 = viewed_centre(B) if centre_target is None else np.asarray(centre_target, np.float64).reshape(3)
    L = length_scale_m
    Pv = c0 + np.array([[0, 0, 0], [L, L, 0], [L, -L, 0], [-L, L, 0], [-L, -L, 0]])
    pb = np.einsum("mij,kj->mki", B[:, :3, :3], Pv) + B[:, None, :3, 3]

    def unpack(x):
        return _corrected(sol.X, x[0:6]), _corrected(sol.Y, x[6:12])

    def fun(x):
        X, Y = unpack(x)
        C = spatial.invert(X) @ Ginv @ Y
        if residual == "points":
            pc = np.einsum("mij,kj->mki", C[:, :3, :3], Pv) + C[:, None, :3, 3]
            return ((pc[..., :2] / pc[..., 2:] - pb[..., :2] / pb[..., 2:]) * pb[..., 2:]).ravel()
        dr = Rotation.from_matrix(C[:, :3, :3] @ RBt).as_rotvec()
        return np.hstack([C[:, :3, 3] - B[:, :3, 3], length_scale_m * dr]).ravel()

    res, f = _robust_fit(fun, np.zeros(12), 1e-5, loss, f_scale=f_scale)
    X, Y = unpack(res.x)
    dt, dr = chain_residuals(X, Y, T_base_flange, B, sol.mount)
    if residual == "points":
        st = np.sqrt((res.fun.reshape(len(B), -1) ** 2).sum(axis=1) / len(Pv))  # RMS over the virtual points
    else:
        st = np.sqrt((dt ** 2).sum(axis=1) + (length_scale_m ** 2) * (dr ** 2).sum(axis=1))
    refined = HandEyeSolution(sol.mount, _refined_name(sol.method), _orthonormalize(X), _orthonormalize(Y))
    return ChainFit(refined, "pose-loop", float(np.sqrt((st ** 2).mean())), st, f,
                    station_t_m=np.linalg.norm(dt, axis=1), station_r_rad=np.linalg.norm(dr, axis=1),
                    length_scale_m=length_scale_m)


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
                 px_sigma: float | None = None, f_scale: float | None = None, vce_iterations: int = 5) -> ChainFit:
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
    ``ChainFit.robot_sigma`` / ``px_sigma``."""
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
        D = np.array([spatial.transform_from_rotvec(di[:3], di[3:]) for di in d])
        return np.array([spatial.invert(Di) for Di in D]) @ Ginv  # (G_i exp(δ_i))⁻¹

    def fun(x):
        X, Y, Km, dm = unpack(x)
        T = spatial.invert(X) @ chain_inv(x) @ Y
        r = (_project(T, P, idx, Km, dm) - uv).ravel()
        return r if robot_sigma is None else np.concatenate([W["px"] * r, W["rob"] * x[n_glob:]])

    sparsity = None
    if robot_sigma is not None:  # station i's pixels depend on the globals and on δ_i only
        from scipy.sparse import lil_matrix

        n_r = 2 * len(idx)
        sparsity = lil_matrix((n_r + 6 * M, n_par), dtype=int)
        sparsity[:n_r, :n_glob] = 1
        for i in range(M):
            pts = np.flatnonzero(idx == i)
            rr = np.concatenate([2 * pts, 2 * pts + 1])
            sparsity[rr[:, None], n_glob + 6 * i + np.arange(6)] = 1
        sparsity[n_r:, n_glob:] = np.eye(6 * M, dtype=int)
    x0 = np.zeros(n_par)
    sig = None
    if auto:  # variance components: pixels, robot rotation, robot translation
        from scipy.optimize import least_squares

        n_r = 2 * len(idx)
        rot = n_r + (6 * np.arange(M)[:, None] + np.arange(3)).ravel()
        groups = {"px": np.arange(n_r), "r": rot, "t": rot + 3}
        sig = {"px": px_sigma, "t": robot_sigma[0], "r": robot_sigma[1]}
        for _ in range(vce_iterations):
            res = least_squares(fun, x0, method="trf", x_scale="jac", jac_sparsity=sparsity, tr_solver="lsmr")
            x0 = res.x
            J = res.jac.toarray() if hasattr(res.jac, "toarray") else np.asarray(res.jac)
            Ninv = np.linalg.pinv(J.T @ J)
            h = np.einsum("ij,jk,ik->i", J, Ninv, J)  # the hat matrix's diagonal
            for g, rows in groups.items():
                red = len(rows) - float(h[rows].sum())
                if red > 1.0:
                    sig[g] *= float(np.sqrt((res.fun[rows] ** 2).sum() / red))
            sig["t"] = float(np.clip(sig["t"], 1e-6, 0.05))
            sig["r"] = float(np.clip(sig["r"], 1e-6, np.radians(5.0)))
            W["px"] = 1.0 / sig["px"]
            set_robot((sig["t"], sig["r"]))
    res, f = _robust_fit(fun, x0, 0.05 * W["px"], loss, sparsity, f_scale)
    X, Y, Km, dm = unpack(res.x)
    r = res.fun[:2 * len(idx)].reshape(-1, 2) / W["px"]
    st = station_rms(r, idx, len(G))
    refined = HandEyeSolution(sol.mount, _refined_name(sol.method), _orthonormalize(X), _orthonormalize(Y))
    return ChainFit(refined, "reprojection", float(np.sqrt((r ** 2).sum(axis=1).mean())), st, f, Km, dm,
                    robot_sigma=None if robot_sigma is None else ((sig["t"], sig["r"]) if sig else tuple(robot_sigma)),
                    px_sigma=(sig["px"] if sig else px_sigma))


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


# --- 180°-symmetric targets: the flip per view from the robot's motions ----------------------------
def resolve_flips(T_base_flange: np.ndarray, T_cam_target: np.ndarray, F: np.ndarray, mount: Mount,
                  ambiguous: Sequence[bool] | None = None, sweeps: int = 5) -> np.ndarray:
    """For a target whose detection is fixed only up to a symmetry F (T_cam_target or
    T_cam_target · F, e.g. a chessboard with an even count of inner corners, turned by 180°):
    choose per view, (M,) bool, whether to apply F so that the camera's motions match the robot's.
    AX = XB makes the rotation angle of every relative camera motion B_i B_j⁻¹ equal that of the
    robot's G_i⁻¹ G_j, whatever X; each view takes the choice that agrees best with all others,
    in sweeps from view 0 (the target frame of view 0 is kept; which of the two frames is the
    target's is a convention the user's board print decides)."""
    G = _loop_inputs(np.asarray(T_base_flange, np.float64), mount)
    B = np.asarray(T_cam_target, np.float64)
    M = len(B)
    amb = np.ones(M, bool) if ambiguous is None else np.asarray(ambiguous, bool)
    Rg = Rotation.from_matrix(G[:, :3, :3])
    ang_g = np.array([[(Rg[i].inv() * Rg[j]).magnitude() for j in range(M)] for i in range(M)])
    Rb = [Rotation.from_matrix(B[:, :3, :3]), Rotation.from_matrix((B @ F)[:, :3, :3])]

    def mismatch(i, si, j, sj):
        return abs((Rb[si][i] * Rb[sj][j].inv()).magnitude() - ang_g[i, j])

    first = int(np.argmin(amb))  # a view with a fixed order if there is one, else view 0
    # start: each view against the first alone, then sweeps against all
    flip = np.array([bool(amb[j]) and j != first and mismatch(first, 0, j, 1) < mismatch(first, 0, j, 0)
                     for j in range(M)])
    for _ in range(sweeps):
        changed = False
        for j in range(M):
            if not amb[j] or j == first:
                continue
            cost = [sum(mismatch(i, int(flip[i]), j, s) for i in range(M) if i != j) for s in (0, 1)]
            new = cost[1] < cost[0]
            changed |= new != flip[j]
            flip[j] = new
        if not changed:
            break
    return flip


# --- is the file's convention (and unit) plausible? The loop residual tells -----------------------
@dataclass(frozen=True)
class LoopHypothesis:
    """One reading of the two pose files: robot/target poses inverted or not, translations
    rescaled or not, and the closed-form loop residual it leaves (RMS over the stations)."""

    invert_robot: bool
    invert_target: bool
    robot_scale: float
    target_scale: float
    t_rms_m: float
    r_rms_rad: float
    length_scale_m: float = LOOP_LENGTH_SCALE_M
    mount_m: float = 0.0  # how far the solution puts the mount (in-hand X, to-hand Y) from the flange
    other_m: float = 0.0  # ... and the other constant from its origin

    @property
    def plausible_sizes(self) -> bool:
        """The mount near the flange (within 0.5 m, or nearer than the other constant)."""
        return self.mount_m <= 0.5 or self.mount_m <= self.other_m

    @property
    def score_m(self) -> float:
        return float(np.hypot(self.t_rms_m, self.length_scale_m * self.r_rms_rad))

    def describe(self) -> str:
        return f"{self.t_rms_m * 1e3:.3g} mm / {np.degrees(self.r_rms_rad):.3g}°"


def _apply_reading(T: np.ndarray, invert: bool, scale: float) -> np.ndarray:
    T = np.array(T, np.float64)
    T[:, :3, 3] *= scale
    return np.array([spatial.invert(t) for t in T]) if invert else T


def loop_hypothesis(T_robot: np.ndarray, T_target: np.ndarray, mount: Mount, invert_robot: bool = False,
                    invert_target: bool = False, robot_scale: float = 1.0, target_scale: float = 1.0,
                    methods: Sequence[str] = ("park", "shah")) -> LoopHypothesis:
    """The loop residual (``chain_residuals``) of the best of ``methods`` with the poses read so."""
    A = _apply_reading(T_robot, invert_robot, robot_scale)
    B = _apply_reading(T_target, invert_target, target_scale)
    best = (np.inf, np.inf, 0.0, 0.0)
    for m in methods:
        try:
            s = solve_hand_eye(A, B, mount, m)
        except (CalibrationError, ValueError, cv2.error):
            continue
        dt, dr = chain_residuals(s.X, s.Y, A, B, mount)
        small, big = (s.X, s.Y) if mount == "in-hand" else (s.Y, s.X)
        cand = (float(np.sqrt((dt ** 2).sum(axis=1).mean())), float(np.sqrt((dr ** 2).sum(axis=1).mean())),
                float(np.linalg.norm(small[:3, 3])), float(np.linalg.norm(big[:3, 3])))
        if np.hypot(cand[0], LOOP_LENGTH_SCALE_M * cand[1]) < np.hypot(best[0], LOOP_LENGTH_SCALE_M * best[1]):
            best = cand
    return LoopHypothesis(invert_robot, invert_target, robot_scale, target_scale, best[0], best[1],
                          mount_m=best[2], other_m=best[3])


def _plausible_scales(T: np.ndarray) -> list[float]:
    """1, and the unit fixes (× 1e-3, × 1e3) that keep the median translation within 5 mm – 5 m."""
    med = float(np.median(np.linalg.norm(np.asarray(T)[:, :3, 3], axis=1)))
    return [1.0] + [s for s in (1e-3, 1e3) if 0.005 <= med * s <= 5.0]


def check_loop_readings(T_robot: np.ndarray, T_target: np.ndarray, mount: Mount, *, ratio: float = 3.0,
                        min_residual_m: float = 0.002,
                        robot_file: str = "the robot poses",
                        target_file: str = "the target poses") -> list[LoopHypothesis]:
    """Refuse a reading of the pose files that another reading explains far better: the loop
    residual as given against the robot or target poses inverted (A→B vs B→A) and the translations
    of one file rescaled by 1000 (mm vs m). Raises ``CalibrationError`` saying which reading fits
    when it leaves a residual ``ratio`` times smaller than as given (and as given is above
    ``min_residual_m``). Returns every hypothesis tried, as given first."""
    # (both files inverted fits exactly as well as neither, with X and Y swapped: the loop cannot
    # tell those two apart; ``swapped_roles`` looks at the sizes instead)
    hyps = [loop_hypothesis(T_robot, T_target, mount)]
    for ir, it in ((True, False), (False, True)):
        hyps.append(loop_hypothesis(T_robot, T_target, mount, ir, it))
    for s in _plausible_scales(T_robot)[1:]:
        hyps.append(loop_hypothesis(T_robot, T_target, mount, robot_scale=s))
    for s in _plausible_scales(T_target)[1:]:
        hyps.append(loop_hypothesis(T_robot, T_target, mount, target_scale=s))
    given = hyps[0]
    # near-ties (a wrong robot reading fits as well by inverting the target: X and Y swap) go to
    # the reading whose mount is near the flange
    lo = min(h.score_m for h in hyps[1:])
    best = min((h for h in hyps[1:] if h.score_m <= 2.0 * lo), key=lambda h: (not h.plausible_sizes, h.score_m))
    if given.score_m > min_residual_m and best.score_m * ratio < given.score_m:
        raise CalibrationError(f"loop residual {given.describe()} with the poses as given, {best.describe()} "
                               f"{_reading_text(best, mount, robot_file, target_file)}")
    return hyps


def swapped_roles(sol: HandEyeSolution, max_mount_m: float = 0.5) -> str | None:
    """Both pose files inverted give a loop as consistent as the right reading, with X and Y
    swapped. The sizes tell: a mount (in-hand X = T_flange_cam, to-hand Y = T_flange_target) is
    within ``max_mount_m`` of the flange, the other constant usually farther. A warning text or None."""
    small, big = (sol.X, sol.Y) if sol.mount == "in-hand" else (sol.Y, sol.X)
    ns, nb = float(np.linalg.norm(small[:3, 3])), float(np.linalg.norm(big[:3, 3]))
    if ns > max_mount_m and nb < ns:
        what = "T_flange_cam" if sol.mount == "in-hand" else "T_flange_target"
        return (f"{what} comes out {ns:.2f} m from the flange and the other constant {nb:.2f} m: both pose files "
                "may be inverted (that reading closes the loop as well, with the two swapped); check --robot-convention "
                "and --target-convention")
    return None


def _reading_text(h: LoopHypothesis, mount: str, robot_file: str, target_file: str) -> str:
    parts = []
    if h.invert_robot:
        other = "to-hand" if mount == "in-hand" else "in-hand"
        parts.append(f"with the robot poses inverted: {robot_file} look like T_flange_base (the base in the flange "
                     f"frame), not T_base_flange; pass --robot-convention flange-base (or, if the camera is "
                     f"{'fixed and the target on the flange' if other == 'to-hand' else 'on the flange'}, "
                     f"--mount {other})")
    if h.invert_target:
        parts.append(f"{'and' if parts else 'with'} the target poses inverted: {target_file} look like T_target_cam "
                     "(the camera in the target frame), not T_cam_target; pass --target-convention target-cam")
    if h.robot_scale != 1.0:
        parts.append(f"with the robot translations × {h.robot_scale:g}: {robot_file} look like "
                     f"{'millimetres' if h.robot_scale < 1 else 'metres'}; pass --robot-units "
                     f"{'mm' if h.robot_scale < 1 else 'm'}")
    if h.target_scale != 1.0:
        parts.append(f"with the target translations × {h.target_scale:g}: {target_file} look like "
                     f"{'millimetres' if h.target_scale < 1 else 'metres'}; pass --target-units "
                     f"{'mm' if h.target_scale < 1 else 'm'}")
    return " ".join(parts)


# --- synthetic stations with a known X and Y (tests, benchmarks) ------------------------------------
@dataclass(frozen=True)
class SyntheticStations:
    """Stations of a simulated calibration without images: the truth ``X``, ``Y``; what a user
    would record: ``T_base_flange`` (the robot's report, noisy; corrupted at ``outliers``),
    ``image_points`` (noisy pixels of ``object_points``) and ``T_cam_target`` (PnP on them)."""

    mount: str
    X: np.ndarray
    Y: np.ndarray
    T_base_flange: np.ndarray
    T_cam_target: np.ndarray
    image_points: list
    object_points: np.ndarray
    K: np.ndarray
    outliers: tuple[int, ...]


def _default_truth(mount: str) -> tuple[np.ndarray, np.ndarray]:
    if mount == "in-hand":  # T_flange_cam, T_base_target (board face up on the table)
        return (spatial.transform_from(Rotation.from_euler("xyz", [4, -6, 92], degrees=True).as_matrix(),
                                       [0.032, -0.051, 0.064]),
                spatial.transform_from(Rotation.from_euler("xyz", [180, 0, 8], degrees=True).as_matrix(),
                                       [0.52, 0.08, 0.012]))
    return (spatial.look_at([1.1, 0.2, 0.7], [0.5, 0.0, 0.35]),  # T_base_cam, T_flange_target
            spatial.transform_from(Rotation.from_euler("xyz", [0, 0, 30], degrees=True).as_matrix(),
                                   [0.01, -0.02, 0.04]))


def synthetic_stations(rng: np.random.Generator, *, mount: Mount = "in-hand", n: int = 20,
                       truth: tuple[np.ndarray, np.ndarray] | None = None, grid: tuple[int, int] = (9, 6),
                       pitch_m: float = 0.025, distance_m: tuple[float, float] = (0.35, 0.6),
                       tilt_deg: tuple[float, float] = (5.0, 35.0), px_sigma: float = 0.2,
                       robot_t_sigma_m: float = 2e-4, robot_r_sigma_rad: float = np.radians(0.02),
                       outliers: int = 0, outlier_t_m: float = 0.005,
                       outlier_r_rad: float = np.radians(1.0)) -> SyntheticStations:
    """``n`` stations seeing a ``grid`` of points ``pitch_m`` apart from ``distance_m`` at a tilt
    of ``tilt_deg`` off the board's normal (random azimuth, ±40° roll), a 640x480 camera of 600 px
    focal length: pixels with ``px_sigma`` noise, the robot's reported pose with Gaussian
    ``robot_*_sigma`` noise, and ``outliers`` stations whose robot pose is off by exactly
    ``outlier_t_m`` and ``outlier_r_rad`` in random directions."""
    check_mount(mount)
    X, Y = truth if truth is not None else _default_truth(mount)
    K = np.array([[600.0, 0, 320.0], [0, 600.0, 240.0], [0, 0, 1]])
    c, r = np.meshgrid(np.arange(grid[0]), np.arange(grid[1]))
    P = np.column_stack([c.ravel() * pitch_m, r.ravel() * pitch_m, np.zeros(c.size)])
    centre = P.mean(axis=0)
    bad = tuple(sorted(rng.choice(n, size=outliers, replace=False).tolist())) if outliers else ()
    G_rep, B_meas, uvs = [], [], []
    while len(B_meas) < n:
        th, ph = np.radians(rng.uniform(*tilt_deg)), rng.uniform(0, 2 * np.pi)
        d = rng.uniform(*distance_m)
        eye = centre + d * np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])
        T_target_cam = spatial.look_at(eye, centre + rng.normal(scale=0.02, size=3), up=[0.0, 1.0, 0.0])
        T_target_cam = T_target_cam @ spatial.transform_from(
            Rotation.from_rotvec([0, 0, np.radians(rng.uniform(-40, 40))]).as_matrix())
        B = spatial.invert(T_target_cam)
        pc = P @ B[:3, :3].T + B[:3, 3]
        uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        if not (np.all(uv > 5) and np.all(uv < [635, 475])):
            continue  # the whole board in view
        uv = uv + rng.normal(scale=px_sigma, size=uv.shape)
        ok, rv, tv = cv2.solvePnP(P, uv, K, None, flags=cv2.SOLVEPNP_IPPE)
        rv, tv = cv2.solvePnPRefineLM(P, uv, K, None, rv, tv)
        B_meas.append(spatial.transform_from(cv2.Rodrigues(rv)[0], tv.ravel()))
        uvs.append(uv)
        loop = Y @ T_target_cam @ spatial.invert(X)  # in-hand T_base_flange; to-hand T_flange_base
        T_bf = loop if mount == "in-hand" else spatial.invert(loop)
        i = len(B_meas) - 1
        if i in bad:
            u, w = rng.normal(size=3), rng.normal(size=3)
            T_bf = T_bf @ spatial.transform_from_rotvec(w / np.linalg.norm(w) * outlier_r_rad,
                                                        u / np.linalg.norm(u) * outlier_t_m)
        else:
            T_bf = spatial.perturb(T_bf, rng, robot_t_sigma_m, robot_r_sigma_rad)
        G_rep.append(T_bf)
    return SyntheticStations(mount, X, Y, np.array(G_rep), np.array(B_meas), uvs, P, K, bad)
