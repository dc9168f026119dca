"""Camera intrinsics by OpenCV's calibration: the distortion model of seed 001 (sec. 3.2, 4.1).

Seed 001 models the lens by radial coefficients k1, k2, k3 and a principal-point correction,
found by nonlinear least squares on the reprojection of the target points — what
``cv2.calibrateCamera`` does (Zhang's homography initialisation, then Levenberg–Marquardt).
``distortion="k1k2k3"`` is the seed's model (tangential p1 = p2 = 0); ``"k1k2k3p1p2"`` frees the
tangential terms, ``"k1k2"`` fixes k3 = 0 (narrow lenses, few views).

The loop: calibrate on every view where the target was found, look at the per-view RMS
reprojection error, reject the worst view when it stands out (above ``max_view_error_px`` *and*
``reject_factor`` × the median), and calibrate again — until no view stands out or
``min_views`` remain.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Mapping, Sequence

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.calibration.diagnostics import warn
from peghole.calibration.targets import Detection
from peghole.errors import CalibrationError
from peghole.sensors.camera import Intrinsics

_FLAGS = {
    "k1k2k3": cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2k3p1p2": 0,
    "k1k2": cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3,
}


class IntrinsicsConfig(BaseModel):
    """How intrinsics are calibrated and which views are rejected."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    distortion: Literal["k1k2k3", "k1k2k3p1p2", "k1k2"] = "k1k2k3"
    fix_aspect_ratio: bool = False
    max_view_error_px: float = Field(0.5, gt=0, description="a view above this RMS may be rejected ...")
    reject_factor: float = Field(3.0, gt=1, description="... when it is also this many times the median")
    min_views: int = Field(5, ge=3)
    min_points_per_view: int = Field(6, ge=4)
    warn_rms_px: float = Field(1.0, gt=0, description="warn when the final RMS is above this")


@dataclass
class IntrinsicsResult:
    """A calibrated camera. ``dist`` = (k1, k2, p1, p2, k3); per-view RMS errors and the pose of
    the target in each used view (``T_cam_target``) keyed by view name."""

    intrinsics: Intrinsics
    dist: np.ndarray
    rms_px: float
    view_rms_px: dict[str, float]
    T_cam_target: dict[str, np.ndarray]
    rejected: dict[str, str] = field(default_factory=dict)
    std_fx_fy_cx_cy_px: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return self.intrinsics.K


def calibrate_intrinsics(detections: Mapping[str, Detection | None], image_size: tuple[int, int],
                         cfg: IntrinsicsConfig = IntrinsicsConfig(),
                         K_guess: np.ndarray | None = None) -> IntrinsicsResult:
    """Calibrate from named detections (``None``: target not found in that image).
    ``image_size`` = (width, height) pixels."""
    width, height = int(image_size[0]), int(image_size[1])
    rejected: dict[str, str] = {}
    views: dict[str, Detection] = {}
    for name, det in detections.items():
        if det is None:
            rejected[name] = "target not found"
        elif len(det) < cfg.min_points_per_view:
            rejected[name] = f"only {len(det)} target points found (< {cfg.min_points_per_view})"
        else:
            views[name] = det
    if rejected:
        warn("intrinsics: target not usable in " + ", ".join(f"{n} ({r})" for n, r in rejected.items()))
    if len(views) < cfg.min_views:
        raise CalibrationError(f"intrinsics need at least {cfg.min_views} views with the target, got {len(views)} "
                               f"({sorted(views)}); unusable: {rejected or 'none'}. Take more images, the "
                               "target filling a good part of the image and tilted 20-45° in varied directions")
    while True:
        result = _calibrate(views, width, height, cfg, K_guess)
        errs = result.view_rms_px
        worst = max(errs, key=errs.get)
        med = float(np.median(list(errs.values())))
        if (errs[worst] > cfg.max_view_error_px and errs[worst] > cfg.reject_factor * med
                and len(views) > cfg.min_views):
            rejected[worst] = f"reprojection RMS {errs[worst]:.2f} px (median {med:.2f} px)"
            del views[worst]
            continue
        break
    result.rejected = rejected
    if result.rms_px > cfg.warn_rms_px:
        top = sorted(errs, key=errs.get, reverse=True)[:3]
        warn(f"intrinsics RMS {result.rms_px:.2f} px is above {cfg.warn_rms_px} px; worst views: "
             + ", ".join(f"{n} ({errs[n]:.2f} px)" for n in top) + " — check the target size and the focus")
    return result


def _calibrate(views: Mapping[str, Detection], width: int, height: int, cfg: IntrinsicsConfig,
               K_guess: np.ndarray | None) -> IntrinsicsResult:
    names = list(views)
    obj = [views[n].object_points.astype(np.float32) for n in names]
    img = [views[n].image_points.astype(np.float32).reshape(-1, 1, 2) for n in names]
    flags = _FLAGS[cfg.distortion]
    if cfg.fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    K0 = None
    if K_guess is not None:
        K0 = np.asarray(K_guess, np.float64).copy()
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    elif cfg.fix_aspect_ratio:
        K0 = np.eye(3)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rvecs, tvecs, std_in, _, per_view = cv2.calibrateCameraExtended(
        obj, img, (width, height), K0, np.zeros(5), flags=flags, criteria=crit)
    dist = np.asarray(dist, np.float64).ravel()[:5]
    poses = {n: spatial.transform_from(cv2.Rodrigues(r)[0], t.ravel()) for n, r, t in zip(names, rvecs, tvecs)}
    std = np.asarray(std_in, np.float64).ravel()
    intr = Intrinsics(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    return IntrinsicsResult(intr, dist, float(rms), {n: float(e) for n, e in zip(names, np.ravel(per_view))},
                            poses, {}, tuple(float(x) for x in std[:4]))


def target_pose(det: Detection, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, float]:
    """T_cam_target by PnP (IPPE for the planar target, then Levenberg–Marquardt) and the RMS
    reprojection error in pixels."""
    obj = det.object_points.astype(np.float64)
    img = det.image_points.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError("PnP failed on a detection; the target points may be collinear")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj = cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2)
    rms = float(np.sqrt(((proj - img) ** 2).sum(axis=1).mean()))
    return spatial.transform_from(cv2.Rodrigues(rvec)[0], tvec.ravel()), rms


def detect_all(target, images: Mapping[str, np.ndarray]) -> dict[str, Detection | None]:
    """Run the target's detector on every named image."""
    return {name: target.detect(img) for name, img in images.items()}


def image_size_of(images: Mapping[str, np.ndarray] | Sequence[np.ndarray]) -> tuple[int, int]:
    """(width, height) shared by all images; a mix of sizes is an error naming the odd ones."""
    items = images.items() if isinstance(images, Mapping) else enumerate(images)
    sizes = {name: (img.shape[1], img.shape[0]) for name, img in items}
    if not sizes:
        raise CalibrationError("no images given")
    common = max(set(sizes.values()), key=list(sizes.values()).count)
    odd = [str(n) for n, s in sizes.items() if s != common]
    if odd:
        raise CalibrationError(f"images differ in size: {', '.join(odd)} are not {common[0]}x{common[1]}")
    return common
