"""Hand-eye from recorded pose pairs without images: the robot's T_base_flange and the camera's
T_cam_target per station. The files' convention is applied (``apply_convention``), the loop
residual must not say it is another (``readings.check_loop_readings``), every closed form (AX = XB
or AX = ZB) is refined on the pose loop — by default whitened by each station's modelled
covariance (``loopnoise``), the maximum-likelihood estimate — and the leave-one-out filter runs on
the refined loop. Figures: docs/calibration.md."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole.calibration import handeye as he
from peghole.calibration.diagnostics import warn
from peghole.errors import CalibrationError

ROBOT_CONVENTIONS = ("base-flange", "flange-base")  # the file holds T_base_flange / T_flange_base
TARGET_CONVENTIONS = ("cam-target", "target-cam")  # the file holds T_cam_target (solvePnP) / T_target_cam


def apply_convention(T: np.ndarray, convention: str, allowed: tuple[str, ...], what: str) -> np.ndarray:
    """The poses in the first convention of ``allowed``: as given, or each inverted."""
    from peghole import spatial

    if convention not in allowed:
        raise CalibrationError(f"{what} convention {convention!r}; use {' or '.join(allowed)}")
    T = np.asarray(T, np.float64)
    return T if convention == allowed[0] else np.array([spatial.invert(t) for t in T])


@dataclass
class PosePairMethod:
    """One closed form on pose pairs: its X and Y and the loop residual it leaves (RMS, m and rad)."""

    method: str
    solution: he.HandEyeSolution
    t_rms_m: float
    r_rms_rad: float


@dataclass
class PosePairReport:
    """A hand-eye calibration from recorded pose pairs. ``result`` is the chosen solution, ``fit``
    its pose-loop refinement on the ``kept`` stations (None for a closed form alone); per station
    the loop residual of the result (``station_t_m``, ``station_r_rad``) and why a station was
    removed (``removal_reasons``)."""

    mount: str
    names: list[str]
    T_base_flange: np.ndarray
    T_cam_target: np.ndarray
    methods: dict[str, PosePairMethod]
    refined: dict[str, he.ChainFit]
    method: str
    result: he.HandEyeSolution
    fit: he.ChainFit | None
    kept: list[str]
    removal_reasons: dict[str, str]
    station_t_m: dict[str, float]
    station_r_rad: dict[str, float]
    readings: list[he.LoopHypothesis]
    length_scale_m: float
    diversity: he.DiversityReport


def _loop_rms(sol: he.HandEyeSolution, A: np.ndarray, B: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    dt, dr = he.chain_residuals(sol.X, sol.Y, A, B, sol.mount)
    t, r = np.linalg.norm(dt, axis=1), np.linalg.norm(dr, axis=1)
    return float(np.sqrt((t ** 2).mean())), float(np.sqrt((r ** 2).mean())), t, r


def calibrate_pose_pairs(T_base_flange: np.ndarray, T_cam_target: np.ndarray, names: list[str], mount: he.Mount, *,
                         robot_world: bool = False, method: str = "auto",
                         length_scale_m: float = he.LOOP_LENGTH_SCALE_M, max_removed: int = 5, min_samples: int = 8,
                         min_relative_improvement: float = 0.1, check_readings: bool = True,
                         residual: str = "pose", weighting: str = "model",
                         robot_file: str = "the robot poses", target_file: str = "the target poses") -> PosePairReport:
    """Hand-eye from pose pairs (the robot's T_base_flange and the camera's T_cam_target per
    station, metres). Closed forms: AX = XB (Tsai, Park, Horaud, Andreff, Daniilidis; Y as the mean
    loop) or with ``robot_world`` AX = ZB (Shah, Li: X and Z together). ``method`` ``auto``: each
    closed form refined on the pose loop (``chain.refine_pose_loop``, robust loss): ``weighting``
    ``model`` (default) whitens each station's residual by its modelled covariance — PnP's of a
    virtual target ±``length_scale_m`` plus the robot's noise, levels by maximum likelihood
    (``loopnoise``): the ML estimate; ``covariance``: one pooled covariance; ``isotropic``:
    translation in metres and angle × ``length_scale_m`` (``residual="points"``: a virtual
    target's points compared in the image instead); the lowest refined residual wins, then the
    leave-one-out filter on the refined loop (the first fit's noise model kept in its trials); ``refined``: only the lowest closed form refined; a
    method's name: that closed form alone. First (``check_readings``) the loop residual must not
    say that the files' convention or unit is another (``handeye.check_loop_readings``)."""
    he.check_mount(mount)
    A = np.asarray(T_base_flange, np.float64)
    B = np.asarray(T_cam_target, np.float64)
    if len(A) != len(B):
        raise CalibrationError(f"{len(A)} robot poses but {len(B)} target poses")
    div = he.check_rotation_diversity(A, names=names)
    readings = he.check_loop_readings(A, B, mount, robot_file=robot_file, target_file=target_file) \
        if check_readings else []
    closed = he.AX_ZB_METHODS if robot_world else he.AX_XB_METHODS
    methods: dict[str, PosePairMethod] = {}
    for m in closed:
        sol = he.solve_hand_eye(A, B, mount, m)
        t, r, _, _ = _loop_rms(sol, A, B)
        methods[m] = PosePairMethod(m, sol, t, r)
    score = {m: float(np.hypot(p.t_rms_m, length_scale_m * p.r_rms_rad)) for m, p in methods.items()}
    refined: dict[str, he.ChainFit] = {}
    reasons: dict[str, str] = {}
    kept = list(range(len(names)))
    fit = None
    if method in ("auto", "refined"):
        starts = list(methods) if method == "auto" else [min(score, key=score.get)]
        w = weighting if residual == "pose" else "isotropic"
        for m in starts:
            refined[m] = he.refine_pose_loop(methods[m].solution, A, B, length_scale_m=length_scale_m,
                                             residual=residual, weighting=w)
        m_best = min(refined, key=lambda m: refined[m].rms)
        cov = refined[m_best].covariance  # the leave-one-out trials keep the first fit's noise model

        def refit(keep, start):
            c = None if cov is None else (cov[keep] if cov.ndim == 3 else cov)
            return he.refine_pose_loop(start.solution, A[keep], B[keep], length_scale_m=length_scale_m,
                                       f_scale=start.f_scale, residual=residual,
                                       weighting="isotropic" if c is None else "covariance", covariance=c)

        fit, kept_t, removals = he.filter_refined(refit, len(names), refined[m_best], max_removed=max_removed,
                                                  min_samples=min_samples,
                                                  min_relative_improvement=min_relative_improvement)
        kept = list(kept_t)
        unit, scale = fit.unit
        reasons = {names[r.index]: r.reason(unit, scale) for r in removals}
        if removals and w != "isotropic":  # the noise model again, on the kept stations alone
            fit = he.refine_pose_loop(fit.solution, A[kept], B[kept], length_scale_m=length_scale_m, weighting=w)
        result = fit.solution
    elif method in methods:
        result = methods[method].solution
    else:
        raise CalibrationError(f"method {method!r}; use auto, refined or one of {list(methods)}"
                               + ("" if robot_world else " (shah and li with --robot-world)"))
    swap = he.swapped_roles(result)
    if swap:
        warn(swap)
    _, _, t, r = _loop_rms(result, A, B)
    return PosePairReport(mount, list(names), A, B, methods, refined, result.method, result, fit,
                          [names[i] for i in kept], reasons, dict(zip(names, t.tolist())),
                          dict(zip(names, r.tolist())), readings, length_scale_m, div)
