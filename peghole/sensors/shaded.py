"""Grayscale camera images of a triangle-mesh scene by ray casting and shading (no OpenGL).

The same path runs everywhere (CI has no EGL/OSMesa): each super-sampled pixel is undistorted
to its ray by inverting the lens model (``sensors.optics``' cached ray grid: k1, k2, p1,
p2, k3 of OpenCV — seed 001's radial model), the rays are cast into an Open3D
``RaycastingScene`` of the scene's geoms, and each hit is shaded Lambertian,
``albedo · (ambient + diffuse · max(0, n·l))`` for one directional light. Super-samples are
averaged (area anti-aliasing), then the optics blur, a global brightness gain and offset, an
uneven illumination field, sensor noise and 8-bit quantisation are applied.

Super-sampling is adaptive: one ray per pixel centre first; only pixels whose 8 neighbours do
not all see the same gray — the pixels an edge crosses — get their ss²
sub-samples. Flat shading makes a pixel inside one face exactly its centre's value, so the
image equals the full ss² grid's at a fraction of the rays (57-67 ms instead of 0.85-2.3 s per gantry view),
except where a sliver narrower than a pixel (a wall seen nearly edge-on) touches no pixel
centre: 1-7 of the 307,200 pixels of a gantry image differ from the full grid (up to 19 gray
levels at ss = 2, 10 at ss = 4). 16 samples (ss = 4) are the default: with 4 (ss = 2) an edge's position in the image is
off by up to 1/4 px, coherently along an edge near a pixel row, and that bias turned a hex
hole seen through the distorted lens and undistorted by 0.40° against the same hole seen by an
ideal pinhole (0.04° at ss = 4; docs/architecture.md, gantry cell).

``render_window`` draws a small ideal-pinhole window centred on a sub-pixel point with the same
rays and shading, without the sensor effects: the gantry cell's render-and-compare refinement.

This ray caster is the default camera everywhere (it needs no GL driver, models the lens, and
gives the same image on every machine). MuJoCo's own OpenGL renderer, where EGL is present, is
``sensors.mujoco_gray`` (the gantry cell's ``renderer="mujoco"``): the same image to 0.07 gray
levels on average in the gantry's top view.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.sensors.optics import RenderConfig, illumination_field, pixel_rays
from peghole.errors import SensorError
from peghole.sensors.camera import Intrinsics


class ShadingConfig(BaseModel):
    """Light, optics and sensor of a shaded grayscale camera."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    supersample: int = Field(4, ge=1, le=8, description="samples per pixel side at edges (adaptive)")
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


@dataclass(frozen=True)
class RayScene:
    """Meshes built once for ray casting (Open3D ``RaycastingScene``) with one albedo per mesh
    (the last entry, 0, is the background's)."""

    scene: object
    albedo: np.ndarray


def ray_scene(meshes: Sequence[Mesh]) -> RayScene:
    import open3d as o3d

    if not meshes:
        raise SensorError("render_shaded got no meshes; build the scene first")
    scene = o3d.t.geometry.RaycastingScene()
    for V, F, _a, _name in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(V, np.float32)), o3d.core.Tensor(np.asarray(F, np.uint32)))
    return RayScene(scene, np.array([m[2] for m in meshes] + [0.0], np.float64))


def _cast(rs: RayScene, R: np.ndarray, t: np.ndarray, xn: np.ndarray, cfg: ShadingConfig):
    """Gray of the rays through normalized image points ``xn`` (..., 2) (NaN: no ray, background),
    of the same leading shape. Column arithmetic in float32, not BLAS products: a threaded BLAS's
    workers spin on for ~0.1 s after tall products and took a core from whatever ran next (the
    matcher measured twice its own CPU time)."""
    import open3d as o3d

    shape = xn.shape[:-1]
    x, y = xn[..., 0].ravel(), xn[..., 1].ravel()
    valid = np.isfinite(x) & np.isfinite(y)
    x, y = np.where(valid, x, 0.0).astype(np.float32), np.where(valid, y, 0.0).astype(np.float32)
    R = np.asarray(R, np.float32)
    rays = np.empty((len(x), 6), np.float32)
    rays[:, :3] = np.asarray(t, np.float32)
    for k in range(3):  # world direction R · (x, y, 1)
        rays[:, 3 + k] = R[k, 0] * x + R[k, 1] * y + R[k, 2]
    ans = rs.scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=0)
    hit = np.isfinite(ans["t_hit"].numpy()) & valid
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    gid[~hit] = len(rs.albedo) - 1
    n = ans["primitive_normals"].numpy()
    L = np.asarray(cfg.light_dir, np.float64)
    L = (L / np.linalg.norm(L)).astype(np.float32)
    towards = n[:, 0] * rays[:, 3] + n[:, 1] * rays[:, 4] + n[:, 2] * rays[:, 5]
    nl = (n[:, 0] * L[0] + n[:, 1] * L[1] + n[:, 2] * L[2]) * np.where(towards > 0, -1.0, 1.0)  # the face seen
    shade = cfg.ambient + cfg.diffuse * np.clip(nl, 0.0, None)
    gray = np.where(hit, cfg.white_gray * rs.albedo[gid] * shade, cfg.background_gray)
    return gray.reshape(shape)


def _edge_pixels(gray: np.ndarray, border: bool = True) -> np.ndarray:
    """(H, W) bool: pixels with an 8-neighbour of another gray, and (``border``) the border,
    whose outer neighbours are unknown. Flat shading
    gives every face one gray, so a pixel whose neighbours' centres all see its own gray lies in
    one face (or in faces that look alike: coplanar boxes of a hole module); a straight edge
    through a pixel always leaves one of its 8 neighbours' centres on the other side."""
    H, W = gray.shape
    pad = np.pad(gray, 1, mode="edge")
    edge = np.zeros((H, W), bool)
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            if du or dv:
                edge |= np.abs(pad[1 + dv:1 + dv + H, 1 + du:1 + du + W] - gray) > 1e-6
    if border:
        edge[[0, -1], :] = True
        edge[:, [0, -1]] = True
    return edge


def _adaptive(rs: RayScene, R, t, centres: np.ndarray, subs, cfg: ShadingConfig, border: bool = True) -> np.ndarray:
    """(H, W) gray: one ray per pixel centre (``centres`` (H, W, 2) normalized), the mean of the
    ss² sub-sample rays ``subs(rows, cols)`` -> (k, ss², 2) at the pixels an edge crosses (and at
    the border unless ``border`` is False: a block whose margin is cut away after the blur)."""
    gray = _cast(rs, R, t, centres, cfg)
    if cfg.supersample > 1:
        rows, cols = np.nonzero(_edge_pixels(gray, border))
        if len(rows):
            gray[rows, cols] = _cast(rs, R, t, subs(rows, cols), cfg).mean(axis=1)
    return gray.astype(np.float32)


def render_shaded(meshes: Sequence[Mesh], cam: Camera, cfg: ShadingConfig, rng: np.random.Generator,
                  roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """(H, W) uint8 image of the meshes seen by ``cam`` (true intrinsics, distortion and pose);
    ``roi`` = (u0, v0, u1, v1) renders only that window (same pixels as in the full image)."""
    K, ss = cam.K, cfg.supersample
    u0, v0, u1, v1 = roi if roi is not None else (0, 0, K.width, K.height)
    if not (0 <= u0 < u1 <= K.width and 0 <= v0 < v1 <= K.height):
        raise SensorError(f"roi {roi} is outside the {K.width}x{K.height} image")
    rs = ray_scene(meshes)
    kk, dd = tuple(K.K.ravel()), tuple(np.asarray(cam.dist, np.float64).ravel())
    centres = pixel_rays(K.width, K.height, kk, dd, 1)[v0:v1, u0:u1]
    fine = pixel_rays(K.width, K.height, kk, dd, ss) if ss > 1 else None

    def subs(rows, cols):
        i = (rows + v0)[:, None] * ss + np.arange(ss)[None, :]
        j = (cols + u0)[:, None] * ss + np.arange(ss)[None, :]
        return fine[i[:, :, None], j[:, None, :]].reshape(len(rows), ss * ss, 2)

    gray = _adaptive(rs, cam.T_world_cam[:3, :3], cam.T_world_cam[:3, 3], centres, subs, cfg)
    return sensor_effects(gray, K, cfg, rng, (u0, v0, u1, v1))


def sensor_effects(gray: np.ndarray, K: Intrinsics, cfg: ShadingConfig, rng: np.random.Generator,
                   roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """The optics and the sensor on a float gray image (or its ``roi`` of the full frame): blur,
    a global gain and offset, the illumination field, noise, 8 bits (the draws in that order)."""
    u0, v0, u1, v1 = roi if roi is not None else (0, 0, K.width, K.height)
    gray = np.asarray(gray, np.float32)
    if cfg.blur_sigma_px > 0:
        gray = cv2.GaussianBlur(gray, (0, 0), cfg.blur_sigma_px)
    gain = rng.uniform(*cfg.gain_range)
    offset = rng.uniform(*cfg.offset_range_gray)
    light = RenderConfig(light_gradient=cfg.light_gradient, vignetting=cfg.vignetting)
    gray = gain * gray * illumination_field(K.width, K.height, light, rng)[v0:v1, u0:u1] + offset
    if cfg.noise_sigma_gray > 0:
        gray = gray + rng.normal(0.0, cfg.noise_sigma_gray, gray.shape)
    return np.clip(np.rint(gray), 0, 255).astype(np.uint8)


def render_window(rs: RayScene, K: Intrinsics, T_scene_cam: np.ndarray, cfg: ShadingConfig,
                  centre_px: Sequence[float], half: int, margin: int = 3) -> np.ndarray:
    """(2 half + 1)² float32 window of a built scene in the ideal-pinhole image of a camera
    (``K`` at ``T_scene_cam``, no distortion: the undistorted image), its middle pixel on the
    sub-pixel point ``centre_px``: light (``cfg.light_dir`` in the scene's frame),
    super-sampling and blur as ``cfg``; no gain, illumination field or noise. Rendered
    ``margin`` px larger, so that the blur sees real pixels at the window's border. (Drawing it
    through the lens and resampling it as the image is undistorted was tried: over 50 gantry
    trials no angle p95 moved by more than 0.04°, and matching took 73 ms per image, not 64.)"""
    ss, n, big = cfg.supersample, 2 * half + 1, 2 * (half + margin) + 1
    u0, v0 = float(centre_px[0]) - half - margin, float(centre_px[1]) - half - margin  # the block's top-left pixel
    grid = np.arange(big, dtype=np.float64)
    U, V = np.meshgrid((grid + u0 - K.cx) / K.fx, (grid + v0 - K.cy) / K.fy)
    off = (np.arange(ss) + 0.5) / ss - 0.5

    def subs(rows, cols):
        x = (cols[:, None, None] + u0 + off[None, None, :] - K.cx) / K.fx  # (k, 1, ss): along a row
        y = (rows[:, None, None] + v0 + off[None, :, None] - K.cy) / K.fy  # (k, ss, 1): down a column
        return np.stack(np.broadcast_arrays(x, y), axis=-1).reshape(len(rows), ss * ss, 2)

    gray = _adaptive(rs, T_scene_cam[:3, :3], T_scene_cam[:3, 3], np.stack([U, V], axis=-1), subs, cfg, border=False)
    if cfg.blur_sigma_px > 0:
        gray = cv2.GaussianBlur(gray, (0, 0), cfg.blur_sigma_px)
    return np.ascontiguousarray(gray[margin:margin + n, margin:margin + n])
