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

import cv2
import numpy as np

from peghole import spatial
from peghole.calibration.targets import Texture
from peghole.errors import CalibrationError
from peghole.sensors.camera import Intrinsics
from peghole.sensors.optics import RenderConfig, illumination_field, pixel_rays


def render_target(texture: Texture, T_cam_target: np.ndarray, K: Intrinsics, dist: np.ndarray | None,
                  cfg: RenderConfig, rng: np.random.Generator) -> np.ndarray:
    """(H, W) uint8 image of ``texture`` lying on the target frame's z = 0 plane, seen by a camera
    with intrinsics ``K`` and OpenCV distortion ``dist`` (5,) from pose ``T_cam_target``."""
    T_cam_target = spatial.check_transform(T_cam_target, "T_cam_target")
    dist = np.zeros(5) if dist is None else np.asarray(dist, np.float64).ravel()
    ss = cfg.supersample
    xn = pixel_rays(K.width, K.height, tuple(K.K.ravel()), tuple(dist), ss)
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
    gray = gray * illumination_field(K.width, K.height, cfg, rng)
    if cfg.noise_sigma_gray > 0:
        gray = gray + rng.normal(0.0, cfg.noise_sigma_gray, gray.shape)
    return np.clip(np.rint(gray), 0, 255).astype(np.uint8)


def project_target(points_target: np.ndarray, T_cam_target: np.ndarray, K: Intrinsics,
                   dist: np.ndarray | None) -> np.ndarray:
    """(N, 2) pixel images of (N, 3) target points (the ground truth a detector should find)."""
    R = T_cam_target[:3, :3]
    rvec = cv2.Rodrigues(R)[0]
    uv = cv2.projectPoints(np.asarray(points_target, np.float64), rvec, T_cam_target[:3, 3], K.K,
                           np.zeros(5) if dist is None else np.asarray(dist, np.float64))[0]
    return uv.reshape(-1, 2)
