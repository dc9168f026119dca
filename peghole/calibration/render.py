"""Grayscale camera images of a planar target seen from a pose, for the simulator.

The image is formed as a real camera forms it, backwards from each pixel, so that OpenCV's own
detectors have to find the features (nothing hands the corner positions over):

1. every (super-sampled) pixel (u, v) is undistorted to its normalized ray (x_n, y_n, 1) by
   inverting the lens model (k1, k2, p1, p2, k3; OpenCV's, the seed-001 radial k1..k3 model);
2. the ray meets the target plane: (X, Y, 1) ~ [r1 r2 t]⁻¹ (x_n, y_n, 1) — the plane-to-image
   homography H = K [r1 r2 t] of seed 001 sec. 3.2 with K applied by step 1;
3. the printed texture is sampled there (bilinear), rays that miss the board see the background;
4. super-samples are averaged to pixels (area anti-aliasing), then the optics blur (Gaussian),
   an uneven illumination (linear gradient × vignetting), sensor noise and 8-bit quantisation.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.calibration.targets import Texture
from peghole.errors import CalibrationError
from peghole.sensors.camera import Intrinsics


class RenderConfig(BaseModel):
    """How the simulated calibration camera images a printed target."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    supersample: int = Field(3, ge=1, le=6, description="samples per pixel side")
    texture_px_per_m: float = Field(6000.0, gt=100.0, description="resolution of the printed target")
    blur_sigma_px: float = Field(0.6, ge=0.0, description="optics blur (Gaussian), pixels")
    noise_sigma_gray: float = Field(2.0, ge=0.0, description="sensor noise, 8-bit gray levels")
    black_gray: float = Field(35.0, ge=0.0, le=255.0, description="gray level of the black print")
    white_gray: float = Field(215.0, ge=0.0, le=255.0, description="gray level of the white paper")
    background_gray: float = Field(90.0, ge=0.0, le=255.0)
    light_gradient: float = Field(0.25, ge=0.0, lt=1.0, description="illumination change across the image (fraction)")
    vignetting: float = Field(0.25, ge=0.0, lt=1.0, description="illumination loss at the image corners (fraction)")


@lru_cache(maxsize=8)
def _rays(width: int, height: int, K_key: tuple, dist_key: tuple, ss: int) -> np.ndarray:
    """Normalized rays (H·ss, W·ss, 2) of the super-sampled pixel grid (step 1), cached per camera.

    The lens model is inverted exactly at every pixel centre (and a one-pixel border), then
    bilinearly interpolated to the sub-samples, whose centres u + (k + 0.5)/ss − 0.5 are exactly
    where ``cv2.resize`` samples (error ≲ 1e-4 px for ordinary lenses)."""
    K = np.array(K_key, np.float64).reshape(3, 3)
    dist = np.array(dist_key, np.float64)
    U, V = np.meshgrid(np.arange(-1, width + 1, dtype=np.float64), np.arange(-1, height + 1, dtype=np.float64))
    xd = (U.ravel() - K[0, 2]) / K[0, 0]
    yd = (V.ravel() - K[1, 2]) / K[1, 1]
    xy_d = np.column_stack([xd, yd])
    xn = undistort_normalized(xy_d, dist) if np.any(dist) else xy_d
    xn = xn.reshape(height + 2, width + 2, 2)
    if ss > 1:
        xn = cv2.resize(xn, ((width + 2) * ss, (height + 2) * ss), interpolation=cv2.INTER_LINEAR)
    return xn[ss:ss + height * ss, ss:ss + width * ss].copy()


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """OpenCV's lens model on (N, 2) normalized points: radial k1, k2, k3 and tangential p1, p2."""
    k1, k2, p1, p2, k3 = np.asarray(dist, np.float64).ravel()[:5]
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return np.column_stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y])


def undistort_normalized(xy_d: np.ndarray, dist: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Invert ``distort_normalized`` by Newton's method, (N, 2) -> (N, 2); NaN where it does not
    converge to 1e-10 (beyond the region where the lens model is one-to-one)."""
    k1, k2, p1, p2, k3 = np.asarray(dist, np.float64).ravel()[:5]
    xy = np.array(xy_d, np.float64)
    for _ in range(iterations):
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dR = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r²
        f = distort_normalized(xy, dist) - xy_d
        if np.nanmax(np.abs(f)) < 1e-13:
            break
        a = radial + 2 * x * x * dR + 2 * p1 * y + 6 * p2 * x
        b = 2 * x * y * dR + 2 * p1 * x + 2 * p2 * y
        d = radial + 2 * y * y * dR + 6 * p1 * y + 2 * p2 * x
        det = a * d - b * b
        xy = xy - np.column_stack([d * f[:, 0] - b * f[:, 1], a * f[:, 1] - b * f[:, 0]]) / det[:, None]
    resid = np.linalg.norm(distort_normalized(xy, dist) - xy_d, axis=1)
    xy[~(resid < 1e-10)] = np.nan
    return xy


def render_target(texture: Texture, T_cam_target: np.ndarray, K: Intrinsics, dist: np.ndarray | None,
                  cfg: RenderConfig, rng: np.random.Generator) -> np.ndarray:
    """(H, W) uint8 image of ``texture`` lying on the target frame's z = 0 plane, seen by a camera
    with intrinsics ``K`` and OpenCV distortion ``dist`` (5,) from pose ``T_cam_target``."""
    T_cam_target = spatial.check_transform(T_cam_target, "T_cam_target")
    dist = np.zeros(5) if dist is None else np.asarray(dist, np.float64).ravel()
    ss = cfg.supersample
    xn = _rays(K.width, K.height, tuple(K.K.ravel()), tuple(dist), ss)
    # step 2: ray-plane intersection through the plane homography [r1 r2 t]
    M = np.column_stack([T_cam_target[:3, 0], T_cam_target[:3, 1], T_cam_target[:3, 3]])
    if abs(np.linalg.det(M)) < 1e-12:
        raise CalibrationError("the camera lies in the target plane; the target is seen edge-on")
    Minv = np.linalg.inv(M)
    x, y = xn[..., 0], xn[..., 1]
    q0, q1, q2 = (Minv[i, 0] * x + Minv[i, 1] * y + Minv[i, 2] for i in range(3))  # (X, Y, 1) / λ
    with np.errstate(invalid="ignore", divide="ignore"):
        X, Y = q0 / q2, q1 / q2
        in_front = q2 > 0  # λ > 0: the plane point is in front of the camera
    # step 3: texture look-up (texture pixel = board metres · ppm + origin − 0.5)
    tu = (X * texture.px_per_m + texture.origin_px[0] - 0.5).astype(np.float32)
    tv = (Y * texture.px_per_m + texture.origin_px[1] - 0.5).astype(np.float32)
    bad = ~in_front | ~np.isfinite(tu) | ~np.isfinite(tv)
    tu[bad], tv[bad] = -1e6, -1e6
    albedo = cv2.remap(texture.image, tu, tv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    # seen from behind, the board shows its blank back
    if T_cam_target[:3, 2] @ T_cam_target[:3, 3] < 0:
        albedo = np.where(albedo >= 0, 1.0, albedo)
    gray = np.where(albedo < 0, cfg.background_gray,
                    cfg.black_gray + (cfg.white_gray - cfg.black_gray) * np.clip(albedo, 0, 1)).astype(np.float32)
    # step 4: area average of the super-samples, blur, light, noise, quantisation
    if ss > 1:
        gray = gray.reshape(K.height, ss, K.width, ss).mean(axis=(1, 3))
    if cfg.blur_sigma_px > 0:
        gray = cv2.GaussianBlur(gray, (0, 0), cfg.blur_sigma_px)
    gray = gray * _illumination(K.width, K.height, cfg, rng)
    if cfg.noise_sigma_gray > 0:
        gray = gray + rng.normal(0.0, cfg.noise_sigma_gray, gray.shape)
    return np.clip(np.rint(gray), 0, 255).astype(np.uint8)


def _illumination(width: int, height: int, cfg: RenderConfig, rng: np.random.Generator) -> np.ndarray:
    """A smooth gain field (H, W): a linear gradient in a random direction times a radial falloff."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    x = (u - 0.5 * width) / (0.5 * width)
    y = (v - 0.5 * height) / (0.5 * height)
    a = rng.uniform(0, 2 * np.pi)
    grad = 1.0 + 0.5 * cfg.light_gradient * (np.cos(a) * x + np.sin(a) * y) / np.sqrt(2.0)
    vign = 1.0 - cfg.vignetting * (x**2 + y**2) / 2.0
    return (grad * vign).astype(np.float32)


def project_target(points_target: np.ndarray, T_cam_target: np.ndarray, K: Intrinsics,
                   dist: np.ndarray | None) -> np.ndarray:
    """(N, 2) pixel images of (N, 3) target points (the ground truth a detector should find)."""
    R = T_cam_target[:3, :3]
    rvec = cv2.Rodrigues(R)[0]
    uv = cv2.projectPoints(np.asarray(points_target, np.float64), rvec, T_cam_target[:3, 3], K.K,
                           np.zeros(5) if dist is None else np.asarray(dist, np.float64))[0]
    return uv.reshape(-1, 2)
