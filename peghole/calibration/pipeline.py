"""Hand–eye calibration from named images and robot poses — real data and simulation alike.

1. detect the target in every image (views without it are dropped with a warning naming them);
2. intrinsics: given, or calibrated from the same images (``intrinsics.calibrate_intrinsics``);
3. PnP per view: T_cam_target (views whose PnP RMS is large are named as bad detections);
4. check the rotation diversity of the robot poses (degenerate sets: an error saying why);
5. every method of ``handeye.METHODS`` on all samples, then the seed's filtering (Fig. 4) of each;
   E (eq. 3) before and after;
6. the result (``method``):

   - ``auto`` (default): every closed form refined on the image (``handeye.refine_chain``: the
     pixel error of every target point through the chain, robust loss), the start whose refined
     chain has the lowest RMS wins — E cannot tell the closed forms apart, the refined
     reprojection does; then the leave-one-out filter on the refined chain (seed 002 Fig. 4 with
     the chain's RMS for E); then (``bundle="auto"``) the bundle adjustment that also corrects
     each robot pose within its noise, the noise levels estimated from the data by variance
     components — kept unless the robot's noise comes out beyond ``bundle_max_robot_mm/deg`` (a
     systematic error: the plain chain stays, with a warning); or with the noise stated
     (``robot_sigma_mm``/``robot_sigma_deg``);
   - ``refined``: the same from the one closed form of lowest E (faster);
   - a closed form's name: that method with the seed's filtering on E (``refine`` refines it);

   each station's residual (px) and why a station was removed are in the report; samples whose
   residual stands out are named in a warning.

Pose pairs without images (``calibrate_pose_pairs``) go the same way with the pose-loop residual
in place of the pixels, whitened by each station's modelled covariance (``loopnoise``: PnP's of a
virtual target plus the robot's, levels by maximum likelihood). ``upstream_acceptance`` is the rct
data set's own acceptance test. Figures: docs/calibration.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.calibration import handeye as he
from peghole.calibration.diagnostics import warn
from peghole.calibration.intrinsics import IntrinsicsConfig, IntrinsicsResult, calibrate_intrinsics, target_pose
from peghole.calibration.targets import Detection
from peghole.errors import CalibrationError


class HandEyeConfig(BaseModel):
    """Solvers, filtering and the thresholds of the warnings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    methods: tuple[str, ...] = he.METHODS
    method: str = Field("auto", description="auto: every closed form refined, lowest refined reprojection; "
                        "refined: the lowest-E closed form refined; or one closed form (seed's E filtering)")
    refine_intrinsics: bool = Field(False, description="refine fx, fy, cx, cy, k1, k2, k3 with X and Y")
    robot_sigma_mm: float | None = Field(None, gt=0.0, description="bundle adjustment: the robot poses' noise")
    robot_sigma_deg: float | None = Field(None, gt=0.0)
    robot_sigma_auto: bool = Field(False, description="bundle adjustment with the noise levels estimated from "
                                   "the data (variance components), kept whatever they come out")
    bundle: str = Field("auto", pattern="^(auto|off)$", description="auto and refined: after the filter, the "
                        "bundle adjustment with the noise levels estimated from the data (the robot's poses are "
                        "measurements too), kept unless the robot's noise comes out implausible (a systematic "
                        "error, not noise; then the plain chain); off: the plain chain")
    bundle_max_robot_mm: float = Field(2.0, gt=0.0, description="bundle auto: robot noise above this is systematic")
    bundle_max_robot_deg: float = Field(0.2, gt=0.0)
    filter_max_removed: int = Field(5, ge=0, description="k: at most this many samples removed (seed: 5)")
    filter_min_samples: int = Field(8, ge=3)
    filter_min_relative_improvement: float = Field(0.1, ge=0.0, lt=1.0, description="0 = the seed's E_min <= E")
    e_points: str = Field("centre", pattern="^(centre|all)$", description="p of eq. 2: the target centre or all points")
    refine: bool = Field(False, description="a named method: refine it on the image too (auto and refined always do)")
    min_rotation_deg: float = Field(10.0, ge=0.0)
    max_pnp_rms_px: float = Field(1.5, gt=0.0, description="PnP RMS above this: a bad detection (warning)")
    warn_E_mm: float = Field(1.0, gt=0.0, description="warn when the final E is above this")
    outlier_abs_mm: float = Field(1.0, gt=0.0)
    outlier_factor: float = Field(4.0, gt=1.0)


@dataclass
class MethodResult:
    """One method: X on all samples and after filtering, E (m) both ways, the samples removed."""

    method: str
    solution: he.HandEyeSolution
    E_m: float
    filtered: he.HandEyeSolution
    E_filtered_m: float
    removed: tuple[str, ...]
    E_history_m: tuple[float, ...]


@dataclass
class HandEyeReport:
    """Everything one calibration produced. ``result`` is the chosen solution."""

    mount: str
    names: list[str]
    T_base_flange: np.ndarray
    T_cam_target: np.ndarray
    intrinsics: IntrinsicsResult | None
    K: np.ndarray
    dist: np.ndarray
    pnp_rms_px: dict[str, float]
    methods: dict[str, MethodResult]
    method: str
    result: he.HandEyeSolution
    E_m: float
    removed: tuple[str, ...]
    deviation_m: dict[str, float]
    diversity: he.DiversityReport
    dropped: dict[str, str] = field(default_factory=dict)
    refine: he.RefineResult | None = None
    detections: dict[str, Detection] = field(default_factory=dict)
    refined: dict[str, he.ChainFit] = field(default_factory=dict)  # per closed-form start
    fit: he.ChainFit | None = None  # the chosen refined chain, on the kept stations
    station_px: dict[str, float] = field(default_factory=dict)  # the result's chain RMS per station
    removal_reasons: dict[str, str] = field(default_factory=dict)
    flipped: tuple[str, ...] = ()  # symmetric target: views whose labeling was turned by 180°
    bundle: he.ChainFit | None = None  # the bundle adjustment tried (its noise estimates), kept or not
    bundle_note: str = ""  # why it was not kept
    kept_names: tuple[str, ...] = ()

    @property
    def station_correction_m_rad(self) -> dict[str, tuple[float, float]]:
        """The kept bundle adjustment's correction of each kept station's robot pose (m, rad)."""
        b = self.bundle
        if b is None or self.bundle_note or b.station_correction is None:
            return {}
        return {n: (float(c[0]), float(c[1])) for n, c in zip(self.kept_names, b.station_correction)}


def calibrate_hand_eye(detections: Mapping[str, Detection | None], T_base_flange: Mapping[str, np.ndarray],
                       mount: he.Mount, *, image_size: tuple[int, int] | None = None,
                       K: np.ndarray | None = None, dist: np.ndarray | None = None,
                       intrinsics_cfg: IntrinsicsConfig = IntrinsicsConfig(),
                       cfg: HandEyeConfig = HandEyeConfig(), points_target: np.ndarray | None = None) -> HandEyeReport:
    """Hand–eye calibration from per-image detections and the robot's flange poses, both keyed by
    image name. Without ``K``/``dist`` the intrinsics are calibrated from the same detections
    (``image_size`` = (width, height) is then required)."""
    he.check_mount(mount)
    missing_pose = sorted(set(detections) - set(T_base_flange))
    missing_img = sorted(set(T_base_flange) - set(detections))
    if missing_pose or missing_img:
        raise CalibrationError(
            f"{len(detections)} images but {len(T_base_flange)} robot poses; images without a pose: "
            f"{missing_pose or 'none'}; poses without an image: {missing_img or 'none'}")
    dropped = {n: "target not found" for n, d in detections.items() if d is None}
    if dropped:
        warn(f"target not found in {len(dropped)} image(s): {', '.join(sorted(dropped))}; their poses are skipped")
    intr = None
    if K is None:
        if image_size is None:
            raise CalibrationError("give the intrinsics (K, dist) or the image size to calibrate them")
        intr = calibrate_intrinsics(detections, image_size, intrinsics_cfg)
        K, dist = intr.K, intr.dist
        for n, why in intr.rejected.items():
            dropped.setdefault(n, f"intrinsics rejected the view: {why}")
    K = np.asarray(K, np.float64)
    dist = np.zeros(5) if dist is None else np.asarray(dist, np.float64)
    names = [n for n in detections if n not in dropped]
    dets = {n: detections[n] for n in names}
    poses, rms = {}, {}
    for n in names:
        poses[n], rms[n] = target_pose(dets[n], K, dist)
    flipped: tuple[str, ...] = ()
    amb = [dets[n].symmetry is not None for n in names]
    if any(amb):  # a 180°-symmetric target: each view's labeling from the robot's motions
        F = dets[names[amb.index(True)]].symmetry
        flip = he.resolve_flips(np.array([T_base_flange[n] for n in names]), np.array([poses[n] for n in names]),
                                F, mount, amb)
        flipped = tuple(n for n, f in zip(names, flip) if f)
        for n in flipped:
            dets[n] = dets[n].flipped()
            poses[n], rms[n] = target_pose(dets[n], K, dist)
    bad = [n for n in names if rms[n] > cfg.max_pnp_rms_px]
    if bad:
        warn("bad detections (PnP RMS above %.1f px): " % cfg.max_pnp_rms_px
             + ", ".join(f"{n} ({rms[n]:.2f} px)" for n in bad))
    A = np.array([np.asarray(T_base_flange[n], np.float64) for n in names])
    B = np.array([poses[n] for n in names])
    div = he.check_rotation_diversity(A, min_angle_deg=cfg.min_rotation_deg, names=names)
    obj = next(iter(dets.values())).object_points if points_target is None else points_target
    P = he.target_centre(obj) if cfg.e_points == "centre" else np.asarray(obj)
    results: dict[str, MethodResult] = {}
    for m in cfg.methods:
        sol = he.solve_hand_eye(A, B, mount, m)
        E, _ = he.reprojection_error(sol.X, A, B, mount, P)
        f = he.filter_samples(A, B, mount, m, P, max_removed=cfg.filter_max_removed,
                              min_samples=cfg.filter_min_samples,
                              min_relative_improvement=cfg.filter_min_relative_improvement)
        results[m] = MethodResult(m, sol, E, f.solution, f.E_m, tuple(names[i] for i in f.removed), f.E_history_m)
    # the method: lowest E of its filtered X, all compared on the samples every method kept (a
    # method that removed more samples would otherwise look better on less data)
    common = [i for i, n in enumerate(names) if not any(n in r.removed for r in results.values())]
    score = {m: he.reprojection_error(r.filtered.X, A[common], B[common], mount, P)[0] for m, r in results.items()}
    uvs = [dets[n].image_points for n in names]
    objs = [dets[n].object_points for n in names]
    refined: dict[str, he.ChainFit] = {}
    fit = bundle_fit = None
    bundle_note = ""
    reasons: dict[str, str] = {}
    if cfg.method in ("auto", "refined"):
        starts = list(results) if cfg.method == "auto" else [min(score, key=score.get)]
        for m in starts:
            refined[m] = he.refine_chain(results[m].solution, A, uvs, objs, K, dist, intrinsics=cfg.refine_intrinsics)
        m_best = min(refined, key=lambda m: refined[m].rms)
        best = results[m_best]

        def refit(keep, start):
            return he.refine_chain(start.solution, A[keep], [uvs[i] for i in keep], [objs[i] for i in keep],
                                   start.K, start.dist, intrinsics=cfg.refine_intrinsics, f_scale=start.f_scale)

        fit, kept_t, removals = he.filter_refined(refit, len(names), refined[m_best],
                                                  max_removed=cfg.filter_max_removed,
                                                  min_samples=cfg.filter_min_samples,
                                                  min_relative_improvement=cfg.filter_min_relative_improvement)
        kept = list(kept_t)
        given = cfg.robot_sigma_auto or cfg.robot_sigma_mm is not None or cfg.robot_sigma_deg is not None
        if given or cfg.bundle == "auto":
            sig = ((cfg.robot_sigma_mm or 0.1) * 1e-3, np.radians(cfg.robot_sigma_deg or 0.01)) \
                if given and not cfg.robot_sigma_auto else "auto"
            ba = he.refine_chain(fit.solution, A[kept], [uvs[i] for i in kept], [objs[i] for i in kept], fit.K,
                                 fit.dist, intrinsics=cfg.refine_intrinsics, robot_sigma=sig,
                                 vce_stop=None if given else (cfg.bundle_max_robot_mm * 1e-3,
                                                              np.radians(cfg.bundle_max_robot_deg)))
            st_m, sr_rad = ba.robot_sigma
            if given or (st_m <= cfg.bundle_max_robot_mm * 1e-3 and sr_rad <= np.radians(cfg.bundle_max_robot_deg)):
                fit = replace(ba, solution=he.HandEyeSolution(mount, f"{fit.solution.method}+BA", ba.solution.X,
                                                              ba.solution.Y))
            else:  # the stations would float: a systematic error the noise model does not hold
                bundle_note = (f"the bundle adjustment's estimate of the robot's noise passed {cfg.bundle_max_robot_mm} "
                               f"mm / {cfg.bundle_max_robot_deg}° per axis (at {st_m * 1e3:.2f} mm / "
                               f"{np.degrees(sr_rad):.3f}° it stopped; pixels {ba.px_sigma:.3f} px): a systematic "
                               "disagreement between the robot's poses and the images (target size, intrinsics, "
                               "kinematics), not noise; the plain chain is kept")
                warn(bundle_note)
            bundle_fit = ba
        chosen = fit.solution
        K, dist = fit.K, fit.dist
        removed_names = tuple(names[r.index] for r in removals)
        reasons = {names[r.index]: r.reason("px") for r in removals}
        E_best, _ = he.reprojection_error(chosen.X, A[kept], B[kept], mount, P)
    elif cfg.method in results:
        best = results[cfg.method]
        chosen, E_best = best.filtered, best.E_filtered_m
        kept = [i for i, n in enumerate(names) if n not in best.removed]
        removed_names = best.removed
        if cfg.refine:
            fit = he.refine_chain(chosen, A[kept], [uvs[i] for i in kept], [objs[i] for i in kept], K, dist,
                                  intrinsics=cfg.refine_intrinsics)
            chosen, K, dist = fit.solution, fit.K, fit.dist
            E_best, _ = he.reprojection_error(chosen.X, A[kept], B[kept], mount, P)
    else:
        raise CalibrationError(f"method {cfg.method!r} is not among the methods run {list(results)}; use 'auto', "
                               f"'refined' or one of {list(he.METHODS)}")
    if cfg.method not in ("auto", "refined"):
        for n in removed_names:
            reasons[n] = f"the seed's filtering on E ({best.method}): without it E fell by more than " \
                         f"{100 * cfg.filter_min_relative_improvement:.0f} %"
    ref = None
    station_px = he.chain_reprojection(chosen.X, chosen.Y, A, uvs, objs, K, dist, mount)
    dev = he.sample_deviations(chosen.X, A, B, mount, P, reference=kept)
    deviation = {n: float(d) for n, d in zip(names, dev)}
    if removed_names:
        warn(f"data filtering removed {len(removed_names)} sample(s) ({chosen.method}): "
             + ", ".join(f"{n} (chain {station_px[names.index(n)]:.2f} px, deviation {deviation[n] * 1e3:.2f} mm)"
                         for n in removed_names)
             + " — check these images and robot poses")
    flagged = he.flag_bad_samples(dev[kept], [names[i] for i in kept], abs_threshold_m=cfg.outlier_abs_mm * 1e-3,
                                  factor=cfg.outlier_factor)
    if flagged:
        warn("large hand-eye residuals at " + ", ".join(f"{n} ({deviation[n] * 1e3:.2f} mm)" for n in flagged)
             + "; re-take these images and poses")
    if E_best > cfg.warn_E_mm * 1e-3:
        worst = sorted(kept, key=lambda i: -dev[i])[:3]
        warn(f"hand-eye reprojection error E = {E_best * 1e3:.2f} mm is above {cfg.warn_E_mm} mm; largest "
             "deviations: " + ", ".join(f"{names[i]} ({dev[i] * 1e3:.2f} mm)" for i in worst))
    return HandEyeReport(mount, names, A, B, intr, K, dist, rms, results, chosen.method, chosen, E_best,
                         removed_names, deviation, div, dropped, ref, dets, refined, fit,
                         {n: float(v) for n, v in zip(names, station_px)}, reasons, flipped, bundle_fit,
                         bundle_note, tuple(names[i] for i in kept))


def report_figures(rep: HandEyeReport) -> dict:
    """The numbers of a hand-eye calibration, in mm / deg / px, for the YAML file and ``--json``."""
    chosen = rep.methods[rep.method.split("+")[0]]
    agree_m, agree_rad, _ = pnp_agreement(rep)
    return {
        "pnp_agreement_mm": agree_m * 1e3,
        "pnp_agreement_deg": float(np.degrees(agree_rad)),
        "method": rep.method,
        "reprojection_error_mm": rep.E_m * 1e3,
        "reprojection_error_unfiltered_mm": chosen.E_m * 1e3,
        "removed_samples": list(rep.removed),
        "deviation_mm": {n: d * 1e3 for n, d in rep.deviation_m.items()},
        "pnp_rms_px": dict(rep.pnp_rms_px),
        "dropped_images": dict(rep.dropped),
        "max_relative_rotation_deg": float(np.degrees(rep.diversity.max_relative_angle_rad)),
        "rotation_axis_spread": rep.diversity.axis_spread,
        "methods": {m: {"reprojection_error_mm": r.E_m * 1e3, "filtered_reprojection_error_mm": r.E_filtered_m * 1e3,
                        "removed_samples": list(r.removed)} for m, r in rep.methods.items()},
        **({"chain_reprojection_rms_px": rep.fit.rms} if rep.fit is not None else {}),
        "station_chain_px": dict(rep.station_px),
        "removal_reasons": dict(rep.removal_reasons),
        "refined_chain_rms_px": {m: f.rms for m, f in rep.refined.items()},
        "flipped_views": list(rep.flipped),
        "station_robot_correction": {n: {"mm": c[0] * 1e3, "deg": float(np.degrees(c[1]))}
                                     for n, c in rep.station_correction_m_rad.items()},
        "bundle": None if rep.bundle is None else {
            "kept": not rep.bundle_note, "note": rep.bundle_note, "px_sigma": rep.bundle.px_sigma,
            "robot_sigma_mm": rep.bundle.robot_sigma[0] * 1e3,
            "robot_sigma_deg": float(np.degrees(rep.bundle.robot_sigma[1]))},
    }


def pnp_agreement(rep: HandEyeReport) -> tuple[float, float, np.ndarray]:
    """How well the calibrated chain explains each view: the target pose it predicts,
    X⁻¹ G_i⁻¹ Y, against the view's own PnP pose. Returns the mean position difference (m), the
    mean orientation difference (rad) and the per-view (M, 2) differences."""
    chain = he.chain_target_poses(rep.result.X, rep.result.Y, rep.T_base_flange, rep.mount)
    d = np.array([spatial_pose_error(a, b) for a, b in zip(chain, rep.T_cam_target)])
    return float(d[:, 0].mean()), float(d[:, 1].mean()), d


#: ROS-Industrial industrial_calibration's acceptance of its eye-in-hand "test_set_10x10"
#: (test/extrinsic_hand_eye.cpp): √(final cost / residuals) < 1.5 px with ceres' cost ½ Σ r² over
#: the pixel coordinates, and the calibrated camera-to-target pose vs per-image PnP < 2 cm and < 3°
#: (means over the observations)
UPSTREAM_RMS_PX, UPSTREAM_POS_M, UPSTREAM_ORI_DEG = 1.5, 0.02, 3.0


def upstream_acceptance(rep: HandEyeReport) -> dict:
    """rct's acceptance test on a calibration: the chain's reprojection with the reported robot
    poses (2-D RMS per point, RMS per coordinate, and upstream's √(½ Σ r² / N) = per-coordinate RMS
    / √2) and the chain vs per-image PnP pose, each against upstream's bound."""
    uvs = [rep.detections[n].image_points for n in rep.names]
    objs = [rep.detections[n].object_points for n in rep.names]
    st = he.chain_reprojection(rep.result.X, rep.result.Y, rep.T_base_flange, uvs, objs, rep.K, rep.dist, rep.mount)
    w = np.array([len(u) for u in uvs], float)
    rms2d = float(np.sqrt((w * st ** 2).sum() / w.sum()))
    t, r, _ = pnp_agreement(rep)
    up = rms2d / 2.0  # per coordinate rms2d / √2, and ceres' ½ another 1 / √2
    return {"chain_rms_px_2d": rms2d, "chain_rms_px_per_coordinate": rms2d / np.sqrt(2.0), "upstream_rms_px": up,
            "pnp_position_mm": t * 1e3, "pnp_orientation_deg": float(np.degrees(r)),
            "passes": bool(up < UPSTREAM_RMS_PX and t < UPSTREAM_POS_M and np.degrees(r) < UPSTREAM_ORI_DEG),
            "passes_per_coordinate": bool(rms2d / np.sqrt(2.0) < UPSTREAM_RMS_PX)}


def spatial_pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    from peghole import spatial

    return spatial.pose_error(a, b)


def check_target_scale(rep: HandEyeReport) -> he.RefineResult:
    """Refine X, Y and one scale of the target on the image through the chain (all kept samples):
    a scale ≠ 1 beyond its uncertainty means the target's printed size is not the specified one
    (the robot's translations carry the metric scale)."""
    kept = [i for i, n in enumerate(rep.names) if n not in rep.removed]
    dets = [rep.detections[rep.names[i]] for i in kept]
    return he.refine_reprojection(rep.result, rep.T_base_flange[kept], [d.image_points for d in dets],
                                  [d.object_points for d in dets], rep.K, rep.dist, estimate_scale=True)


def hand_eye_at_pitches(images: Mapping[str, np.ndarray], T_base_flange: Mapping[str, np.ndarray], target,
                        pitches: tuple[float, ...], image_size: tuple[int, int],
                        cfg: "HandEyeConfig | None" = None) -> dict[float, "HandEyeReport"]:
    """Eye-in-hand calibration of the same images with the circle grid's pitch set to each
    candidate (dots scaled with it): the right scale is the one whose hand-eye loop closes."""
    import warnings

    out = {}
    for pitch in pitches:
        t = target.model_copy(update={"pitch_m": pitch, "dot_diameter_m": pitch / 2, "origin_dot_diameter_m": pitch})
        dets = {n: t.detect(im) for n, im in images.items()}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out[pitch] = calibrate_hand_eye(dets, T_base_flange, "in-hand", image_size=image_size, cfg=cfg or HandEyeConfig())
    return out


# pose pairs without images: in posepairs.py, re-exported here
from peghole.calibration.posepairs import (  # noqa: E402, F401
    ROBOT_CONVENTIONS,
    TARGET_CONVENTIONS,
    PosePairMethod,
    PosePairReport,
    apply_convention,
    calibrate_pose_pairs,
)
