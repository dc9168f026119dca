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


# --- the chain's target pose against the measured one ----------------------------------------------
#: the target origin (about half a target's size)
LOOP_LENGTH_SCALE_M = 0.1


def chain_residuals(X: np.ndarray, Y: np.ndarray, T_base_flange: np.ndarray, T_cam_target: np.ndarray,
                    mount: Mount) -> tuple[np.ndarray, np.ndarray]:
    """Per station the chain's target pose C_i = X⁻¹ G_i⁻¹ Y against the measured T_cam_target:
    the target origin's offset t_C − t_B (M, 3) m in the camera frame, and the rotation vector of
    R_C R_Bᵀ (M, 3) rad."""
    C = chain_target_poses(X, Y, T_base_flange, mount)
    B = np.asarray(T_cam_target, np.float64)
    dR = C[:, :3, :3] @ np.transpose(B[:, :3, :3], (0, 2, 1))
    return C[:, :3, 3] - B[:, :3, 3], Rotation.from_matrix(dR).as_rotvec()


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


# --- names that moved to the refinement, reading-check and synthetic modules -----------------------
_MOVED = {"chain": ("ROBUST_LOSS", "ChainFit", "refine_chain", "refine_pose_loop", "filter_refined", "Removal",
                    "station_rms", "chain_reprojection", "viewed_centre", "estimate_loop_covariance"),
          "readings": ("LoopHypothesis", "loop_hypothesis", "check_loop_readings", "swapped_roles"),
          "synthetic": ("SyntheticStations", "synthetic_stations")}


def __getattr__(name: str):
    """``handeye.refine_chain`` etc. keep working: the moved names load lazily (PEP 562)."""
    import importlib

    for mod, names in _MOVED.items():
        if name in names:
            return getattr(importlib.import_module(f"peghole.calibration.{mod}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
