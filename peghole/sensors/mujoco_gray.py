"""Grayscale camera images by MuJoCo's own OpenGL renderer, offscreen through EGL, where a GL
driver is present (``gl_unavailable()`` says why not); the same cameras as ``sensors.shaded``.

MuJoCo's cameras are pinholes with the principal point at the image centre and square pixels,
and no lens. So each camera of the rig is rendered as a centred pinhole at twice the image's
resolution, wide enough to hold the whole distorted image, and the image is then resampled from
it: every super-sample (2 × 2 per pixel) of the true camera is undistorted to its ray (OpenCV's
k1 k2 p1 p2 k3, the cached ray grid of ``sensors.optics``), projected into the render,
read bilinearly, and the four are averaged. Then the same sensor effects as the ray-cast camera
(``shaded.sensor_effects``: blur, gain and offset, illumination field, noise, 8 bits).

The rig (``rig``) adds to a model's spec what the render needs: the cameras, one directional
light from ``ShadingConfig.light_dir`` with its ambient and diffuse terms, no headlight, matte
materials (no specular) and faceted meshes (flat normals), so that a face's gray is
``white_gray · albedo · (ambient + diffuse · max(0, n·l))`` as in the ray caster. What is not the same: MuJoCo clears to black
where no geom is (the ray caster's ``background_gray``), and its anti-aliasing is 2 × 2
bilinear samples instead of 16 exact ones at edges.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Callable

import cv2
import numpy as np

from peghole.sensors.optics import pixel_rays
from peghole.errors import SensorError
from peghole.sensors.shaded import Camera, ShadingConfig, sensor_effects

SS = 2  # render at this many times the image's resolution


@lru_cache(maxsize=1)
def _gl(width: int = 2048, height: int = 2048):
    """One EGL context per process (made current once)."""
    from mujoco import egl

    ctx = egl.GLContext(width, height)
    ctx.make_current()
    return ctx


def gl_unavailable() -> str | None:
    """None where MuJoCo can render offscreen here; else the reason."""
    try:
        _gl()
    except Exception as e:  # no libEGL, no device, no driver: all mean the same to the caller
        return f"MuJoCo's offscreen renderer needs an EGL driver: {type(e).__name__}: {e}"
    return None


def _render_pinhole(cam: Camera) -> tuple[int, int, float, float]:
    """(width, height, fovy degrees, focal px) of the centred pinhole that holds the distorted image."""
    K = cam.K
    xn = pixel_rays(K.width, K.height, tuple(K.K.ravel()), tuple(np.asarray(cam.dist, np.float64).ravel()), 1)
    W, H = SS * K.width, SS * K.height
    x_max, y_max = np.nanmax(np.abs(xn[..., 0])), np.nanmax(np.abs(xn[..., 1]))
    f = min((0.5 * W - 2.0) / x_max, (0.5 * H - 2.0) / y_max)
    return W, H, float(np.degrees(2.0 * np.arctan(0.5 * H / f))), float(f)


def rig(cams: dict[str, Camera], cfg: ShadingConfig) -> Callable:
    """A function that adds the cameras ``cams`` (name -> true camera), the light and matte
    materials to an ``mujoco.MjSpec`` before it is compiled."""

    def apply(spec) -> None:
        import mujoco

        spec.visual.headlight.active = 0
        L = np.asarray(cfg.light_dir, np.float64)
        light = spec.worldbody.add_light()
        light.type = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
        light.dir = -L / np.linalg.norm(L)
        light.diffuse, light.ambient, light.specular = [cfg.diffuse] * 3, [cfg.ambient] * 3, [0.0] * 3
        light.castshadow = False
        w_max = h_max = 0
        for name, cam in cams.items():
            W, H, fovy, _ = _render_pinhole(cam)
            c = spec.worldbody.add_camera()
            c.name, c.fovy = name, fovy
            c.pos = cam.T_world_cam[:3, 3]
            R = cam.T_world_cam[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # OpenCV (z ahead, y down) -> MuJoCo (-z, y up)
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, R.ravel())
            c.quat = q
            w_max, h_max = max(w_max, W), max(h_max, H)
        spec.visual.global_.offwidth, spec.visual.global_.offheight = w_max, h_max
        for mesh in spec.meshes:
            _facet(mesh)
        mats: dict[tuple, str] = {}
        for g in spec.geoms:
            key = tuple(np.round(np.asarray(g.rgba, np.float64), 4))
            if key not in mats:
                m = spec.add_material()
                m.name = f"matte{len(mats)}"
                m.rgba, m.specular, m.shininess, m.reflectance = list(key), 0.0, 0.0, 0.0
                mats[key] = m.name
            g.material = mats[key]

    return apply


def _facet(mesh) -> None:
    """Flat shading for a convex mesh given by its vertices only: its hull's faces, each with
    its own three vertices and its own normal. MuJoCo otherwise averages the normals of faces
    that meet at moderate angles, and a hex peg's side walls shaded as a gradient (hex peg angle
    p95 0.38° over 20 trials against the ray-cast views of the refinement)."""
    from scipy.spatial import ConvexHull

    V = np.asarray(mesh.uservert, np.float64).reshape(-1, 3)
    if len(V) < 4 or len(mesh.userface):
        return
    hull = ConvexHull(V)
    F = hull.simplices.copy()
    n = hull.equations[:, :3]
    flip = np.einsum("ij,ij->i", np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), n) < 0
    F[flip] = F[flip][:, ::-1]  # counter-clockwise seen from outside
    mesh.uservert = V[F].reshape(-1).tolist()
    mesh.usernormal = np.repeat(n, 3, axis=0).reshape(-1).tolist()
    mesh.userface = np.arange(3 * len(F)).tolist()


class MujocoGrayCamera:
    """Renders the rig's cameras of one compiled model (``close()`` frees its GL resources)."""

    def __init__(self, model) -> None:
        import mujoco

        reason = gl_unavailable()
        if reason is not None:
            raise SensorError(reason + "; use the ray-cast camera (renderer 'raycast')")
        self._mj, self.model = mujoco, model
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        self._scn = mujoco.MjvScene(model, maxgeom=2000)
        self._opt, self._pert = mujoco.MjvOption(), mujoco.MjvPerturb()

    def close(self) -> None:
        self._con.free()

    def render(self, data, name: str, cam: Camera, cfg: ShadingConfig, rng: np.random.Generator) -> np.ndarray:
        """(H, W) uint8 image of camera ``name`` (added by ``rig`` for the true camera ``cam``)."""
        mj = self._mj
        cid = mj.mj_name2id(self.model, mj.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            raise SensorError(f"camera {name!r} is not in the model; build it with sensors.mujoco_gray.rig")
        W, H, _, f = _render_pinhole(cam)
        vcam = mj.MjvCamera()
        vcam.type, vcam.fixedcamid = mj.mjtCamera.mjCAMERA_FIXED, cid
        mj.mjv_updateScene(self.model, data, self._opt, self._pert, vcam, mj.mjtCatBit.mjCAT_ALL, self._scn)
        vp = mj.MjrRect(0, 0, W, H)
        mj.mjr_setBuffer(mj.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        mj.mjr_render(vp, self._scn, self._con)
        rgb = np.zeros((H, W, 3), np.uint8)
        mj.mjr_readPixels(rgb, None, vp, self._con)
        big = np.flipud(rgb).astype(np.float32).mean(axis=2) * (cfg.white_gray / 255.0)
        K = cam.K
        xn = pixel_rays(K.width, K.height, tuple(K.K.ravel()), tuple(np.asarray(cam.dist, np.float64).ravel()), SS)
        mx = (f * xn[..., 0] + 0.5 * W - 0.5).astype(np.float32)
        my = (f * xn[..., 1] + 0.5 * H - 0.5).astype(np.float32)
        fine = cv2.remap(big, np.nan_to_num(mx, nan=-10.0), np.nan_to_num(my, nan=-10.0), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        gray = fine.reshape(K.height, SS, K.width, SS).mean(axis=(1, 3))
        return sensor_effects(gray, K, cfg, rng)
