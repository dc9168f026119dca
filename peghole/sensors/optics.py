"""Camera optics shared by the simulated grayscale cameras: OpenCV's lens model (k1 k2 p1 p2 k3)
and its inverse, the cached grid of normalized pixel rays, and the sensor's imaging settings
(blur, illumination field, noise, gray levels).

Used by ``calibration.render`` (target images), ``sensors.shaded`` (ray-cast scenes) and
``sensors.mujoco_gray`` (MuJoCo renders resampled through the lens).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field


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
def pixel_rays(width: int, height: int, K_key: tuple, dist_key: tuple, ss: int) -> np.ndarray:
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


def illumination_field(width: int, height: int, cfg: RenderConfig, rng: np.random.Generator) -> np.ndarray:
    """A smooth gain field (H, W): a linear gradient in a random direction times a radial falloff."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    x = (u - 0.5 * width) / (0.5 * width)
    y = (v - 0.5 * height) / (0.5 * height)
    a = rng.uniform(0, 2 * np.pi)
    grad = 1.0 + 0.5 * cfg.light_gradient * (np.cos(a) * x + np.sin(a) * y) / np.sqrt(2.0)
    vign = 1.0 - cfg.vignetting * (x**2 + y**2) / 2.0
    return (grad * vign).astype(np.float32)
