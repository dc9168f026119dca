"""Grayscale camera images of a triangle-mesh scene by ray casting and shading (no OpenGL).

The same path runs everywhere (CI has no EGL/OSMesa): each super-sampled pixel is undistorted
to its ray by inverting the lens model (``calibration.render``'s cached ray grid: k1, k2, p1,
p2, k3 of OpenCV — seed 001's radial model), the rays are cast into an Open3D
``RaycastingScene`` of the scene's geoms, and each hit is shaded Lambertian,
``albedo · (ambient + diffuse · max(0, n·l))`` for one directional light. Super-samples are
averaged (area anti-aliasing), then the optics blur, a global brightness gain and offset, an
uneven illumination field, sensor noise and 8-bit quantisation are applied.

MuJoCo's offscreen renderer is not used: it needs an OpenGL context (EGL/OSMesa) that CI and
these machines lack, and it has no lens-distortion model; this ray caster is the one path.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.calibration.render import RenderConfig, _illumination, _rays
from peghole.errors import SensorError
from peghole.sensors.camera import Intrinsics


class ShadingConfig(BaseModel):
    """Light, optics and sensor of a shaded grayscale camera."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    supersample: int = Field(2, ge=1, le=4)
    light_dir: tuple[float, float, float] = Field((-0.25, -0.45, 1.0), description="towards the light, world frame")
    ambient: float = Field(0.25, ge=0, le=1)
    diffuse: float = Field(0.75, ge=0, le=1)
    background_gray: float = Field(20.0, ge=0, le=255)
    white_gray: float = Field(230.0, gt=0, le=255, description="gray of albedo 1 under full light")
    blur_sigma_px: float = Field(0.5, ge=0)
    noise_sigma_gray: float = Field(2.0, ge=0)
    gain_range: tuple[float, float] = Field((0.7, 1.25), description="global brightness gain drawn per image")
    offset_range_gray: tuple[float, float] = (-15.0, 15.0)
    light_gradient: float = Field(0.2, ge=0, lt=1)
    vignetting: float = Field(0.15, ge=0, lt=1)


@dataclass(frozen=True)
class Camera:
    """A calibrated or true camera: intrinsics, OpenCV distortion (5,), pose ``T_world_cam``."""

    K: Intrinsics
    dist: np.ndarray
    T_world_cam: np.ndarray

    def project(self, p_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 2) distorted pixels."""
        T_cam_world = np.linalg.inv(self.T_world_cam)
        p = np.asarray(p_world, np.float64) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        uv = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K.K, np.asarray(self.dist, np.float64))[0]
        return uv.reshape(-1, 2)

    def project_ideal(self, p_world: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 2) pixels of the undistorted (pinhole) image."""
        T_cam_world = np.linalg.inv(self.T_world_cam)
        p = np.asarray(p_world, np.float64) @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        return self.K.project(p)


Mesh = tuple[np.ndarray, np.ndarray, float, str]  # (vertices (V, 3) world, faces (F, 3), albedo, name)


def render_shaded(meshes: Sequence[Mesh], cam: Camera, cfg: ShadingConfig, rng: np.random.Generator,
                  roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """(H, W) uint8 image of the meshes seen by ``cam`` (true intrinsics, distortion and pose);
    ``roi`` = (u0, v0, u1, v1) renders only that window (same pixels as in the full image)."""
    import open3d as o3d

    if not meshes:
        raise SensorError("render_shaded got no meshes; build the scene first")
    K, ss = cam.K, cfg.supersample
    scene = o3d.t.geometry.RaycastingScene()
    albedo = []
    for V, F, a, _name in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(V, np.float32)), o3d.core.Tensor(np.asarray(F, np.uint32)))
        albedo.append(a)
    albedo = np.array(albedo + [0.0], np.float64)
    xn = _rays(K.width, K.height, tuple(K.K.ravel()), tuple(np.asarray(cam.dist, np.float64).ravel()), ss)
    u0, v0, u1, v1 = roi if roi is not None else (0, 0, K.width, K.height)
    if not (0 <= u0 < u1 <= K.width and 0 <= v0 < v1 <= K.height):
        raise SensorError(f"roi {roi} is outside the {K.width}x{K.height} image")
    xn = xn[v0 * ss:v1 * ss, u0 * ss:u1 * ss]
    W, H = u1 - u0, v1 - v0
    d_cam = np.concatenate([xn, np.ones(xn.shape[:2] + (1,))], axis=2).reshape(-1, 3)
    valid = np.all(np.isfinite(d_cam), axis=1)
    d_cam[~valid] = [0.0, 0.0, 1.0]
    R, t = cam.T_world_cam[:3, :3], cam.T_world_cam[:3, 3]
    d_w = d_cam @ R.T
    rays = np.concatenate([np.broadcast_to(t, d_w.shape), d_w], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays), nthreads=0)
    hit = np.isfinite(ans["t_hit"].numpy()) & valid
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    gid[~hit] = len(albedo) - 1
    n = ans["primitive_normals"].numpy().astype(np.float64)
    flip = np.sum(n * d_w, axis=1) > 0
    n[flip] *= -1
    L = np.asarray(cfg.light_dir, np.float64)
    L /= np.linalg.norm(L)
    shade = cfg.ambient + cfg.diffuse * np.clip(n @ L, 0.0, None)
    gray = np.where(hit, cfg.white_gray * albedo[gid] * shade, cfg.background_gray)
    gray = gray.reshape(H * ss, W * ss).astype(np.float32)
    if ss > 1:
        gray = gray.reshape(H, ss, W, ss).mean(axis=(1, 3))
    if cfg.blur_sigma_px > 0:
        gray = cv2.GaussianBlur(gray, (0, 0), cfg.blur_sigma_px)
    gain = rng.uniform(*cfg.gain_range)
    offset = rng.uniform(*cfg.offset_range_gray)
    light = RenderConfig(light_gradient=cfg.light_gradient, vignetting=cfg.vignetting)
    gray = gain * gray * _illumination(K.width, K.height, light, rng)[v0:v1, u0:u1] + offset
    if cfg.noise_sigma_gray > 0:
        gray = gray + rng.normal(0.0, cfg.noise_sigma_gray, gray.shape)
    return np.clip(np.rint(gray), 0, 255).astype(np.uint8)

