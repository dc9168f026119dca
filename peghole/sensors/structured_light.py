"""A fixed (eye-to-hand) structured-light 3D camera: resolution, noise and projector shadows.

Seed 002 uses a binocular structured-light camera (point resolution "up to 0.02 mm"). It
triangulates like a stereo pair, so the depth error still grows with z^2,
sigma_z = z^2 sigma_d / (f B), but with a 1280 x 1024 sensor (f ~ 2230 px at 32 deg), a 120 mm
camera-projector baseline and phase-decoding noise of ~0.05 px the error at 0.45 m is ~0.04 mm
(the D435-like model of ``sensors.noise`` gives ~0.55 mm there: 14x more). No disparity
quantisation (phase decoding is sub-pixel). Pixels the projector cannot light (its shadow,
found with a shadow map rendered from the projector) return nothing, and so do a few pixels at
grazing incidence and on depth edges.

``render_depth`` renders at the sensor resolution or, with ``downsample=k``, at 1/k of it (the
same field of view; the noise stays the physical sensor's), which is what the segmentation net
sees.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

from peghole import spatial
from peghole.sensors.camera import Intrinsics
from peghole.sensors.render import RaycastScene


class StructuredLightConfig(BaseModel):
    """The camera and its noise (SI units)."""

    model_config = ConfigDict(extra="forbid")

    width_px: int = Field(1280, ge=16)
    height_px: int = Field(1024, ge=16)
    hfov_deg: float = Field(32.0, gt=1.0, lt=120.0)
    baseline_m: float = Field(0.12, gt=0.0, description="camera to projector, along the camera's +x")
    sigma_disparity_px: float = Field(0.05, ge=0.0, description="phase-decoding noise (px of the full sensor)")
    dropout_base: float = Field(0.002, ge=0.0, le=1.0)
    dropout_grazing: float = Field(0.5, ge=0.0, le=1.0, description="extra dropout probability at 90 deg")
    grazing_start_deg: float = Field(75.0, gt=0.0, lt=90.0)
    edge_jump_m: float = Field(0.005, gt=0.0)
    dropout_edge: float = Field(0.15, ge=0.0, le=1.0)
    shadow_tolerance_m: float = Field(0.002, gt=0.0, description="depth slack of the projector shadow test")
    min_range_m: float = Field(0.25, ge=0.0)
    max_range_m: float = Field(1.2, gt=0.0)

    def intrinsics(self, downsample: int = 1) -> Intrinsics:
        """The sensor's pinhole (principal point at the centre); ``downsample`` k gives the image
        of 1/k the size over the same field of view (pixel i covers sensor pixels k i .. k i + k - 1)."""
        full = Intrinsics.from_fov(self.width_px, self.height_px, self.hfov_deg)
        if downsample == 1:
            return full
        k = int(downsample)
        if self.width_px % k or self.height_px % k:
            from peghole.errors import ConfigError

            raise ConfigError(f"downsample {k} does not divide the {self.width_px}x{self.height_px} sensor")
        return Intrinsics(self.width_px // k, self.height_px // k, full.fx / k, full.fy / k,
                          (full.cx + 0.5) / k - 0.5, (full.cy + 0.5) / k - 0.5)

    def sigma_z(self, z: np.ndarray) -> np.ndarray:
        """Depth noise standard deviation (m) at z-depth z (m)."""
        f = self.intrinsics().fx
        return np.asarray(z) ** 2 * self.sigma_disparity_px / (f * self.baseline_m)


def downsample_depth(depth: np.ndarray, k: int) -> np.ndarray:
    """A full-resolution image (H, W) sampled at one pixel per k x k block (the block's centre
    pixel k i + k // 2; within 1/(2k) px of ``intrinsics(k)``)."""
    return np.ascontiguousarray(depth[k // 2::k, k // 2::k])


def render_depth(scene: RaycastScene, T_world_cam: np.ndarray, cfg: StructuredLightConfig, rng: np.random.Generator,
                 downsample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(noisy z-depth (H, W) in metres with 0 = no return, geometry id (H, W), -1 = nothing) of
    the scene seen from ``T_world_cam`` (optical frame: z forward, x right, y down)."""
    K = cfg.intrinsics(downsample)
    depth, cos, gid = scene.render(T_world_cam, K)
    z = np.where(np.isfinite(depth), depth, 0.0)
    valid = (z >= cfg.min_range_m) & (z <= cfg.max_range_m)
    lit = _projector_lit(scene, T_world_cam, K, z, valid, cfg)
    zmax = ndimage.maximum_filter(np.where(valid, z, 1e3), size=3)
    zmin = ndimage.minimum_filter(np.where(valid, z, 0.0), size=3)
    edge = valid & ((zmax - z > cfg.edge_jump_m) | (z - zmin > cfg.edge_jump_m))
    c0 = np.cos(np.radians(cfg.grazing_start_deg))
    g = np.clip((c0 - cos) / c0, 0.0, 1.0)
    p_drop = cfg.dropout_base + cfg.dropout_grazing * g + cfg.dropout_edge * edge
    keep = valid & lit & (rng.random(z.shape) >= p_drop)
    noisy = z + rng.normal(size=z.shape) * cfg.sigma_z(z)
    out = np.where(keep, noisy, 0.0)
    gid = np.where(np.isfinite(depth), gid, -1)
    return out, gid


def _projector_lit(scene: RaycastScene, T_world_cam: np.ndarray, K: Intrinsics, z: np.ndarray, valid: np.ndarray,
                   cfg: StructuredLightConfig) -> np.ndarray:
    """Shadow map: True where the projector (at +baseline along the camera's x, same
    orientation) sees the surface point of the pixel."""
    T_cam_proj = spatial.transform_from(p=[cfg.baseline_m, 0.0, 0.0])
    # the projector sees the camera's points shifted by -f B / z in u: widen its image to the left
    extra = int(np.ceil(K.fx * cfg.baseline_m / max(cfg.min_range_m, 1e-3)))
    Kp = Intrinsics(K.width + extra, K.height, K.fx, K.fy, K.cx + extra, K.cy)
    dp, _, _ = scene.render(T_world_cam @ T_cam_proj, Kp)
    dp = ndimage.maximum_filter(np.where(np.isfinite(dp), dp, np.inf), size=3)
    v, u = np.nonzero(valid)
    zz = z[v, u]
    p_cam = np.column_stack([(u - K.cx) * zz / K.fx, (v - K.cy) * zz / K.fy, zz])
    p_proj = p_cam - np.array([cfg.baseline_m, 0.0, 0.0])
    uv = Kp.project(p_proj)
    ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    inside = (ui >= 0) & (ui < Kp.width) & (vi >= 0) & (vi < Kp.height)
    lit = np.zeros_like(valid)
    ok = np.zeros(len(zz), bool)
    ok[inside] = p_proj[inside, 2] <= dp[vi[inside], ui[inside]] + cfg.shadow_tolerance_m
    lit[v, u] = ok
    return lit
