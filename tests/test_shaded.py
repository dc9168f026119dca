"""The ray-cast grayscale camera: adaptive super-sampling equals the full sample grid, and the
refinement's window equals the same pixels of a full image."""

import numpy as np
import pytest

from peghole.sensors.optics import pixel_rays
from peghole.sensors import shaded
from peghole.sensors.camera import Intrinsics
from peghole.sensors.shaded import Camera, ShadingConfig, ray_scene, render_shaded, render_window
from peghole.sim.gantry import box_mesh
from peghole import spatial

FLAT = dict(gain_range=(1.0, 1.0), offset_range_gray=(0.0, 0.0), light_gradient=0.0, vignetting=0.0,
            noise_sigma_gray=0.0, blur_sigma_px=0.0)


def _scene():
    """A table, a turned box standing on it and a tilted plate: edges at all angles, three shades."""
    out = []
    for half, pos, yaw, tilt, albedo in (((0.2, 0.2, 0.01), (0.0, 0.0, -0.01), 0.0, 0.0, 0.3),
                                         ((0.012, 0.02, 0.015), (0.01, -0.005, 0.015), 0.37, 0.0, 0.9),
                                         ((0.015, 0.01, 0.002), (-0.03, 0.02, 0.01), 1.1, 0.4, 0.7)):
        V, F = box_mesh(np.array(half))
        R = spatial.rotvec_to_matrix([0.0, 0.0, yaw]) @ spatial.rotvec_to_matrix([tilt, 0.0, 0.0])
        out.append((V @ R.T + pos, F, albedo, f"b{len(out)}"))
    return out


def _camera(dist=(0.0,) * 5):
    K = Intrinsics(160, 120, 300.0, 300.0, 79.3, 60.6)
    return Camera(K, np.array(dist), spatial.look_at((0.003, 0.002, 0.25), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)))


def test_adaptive_supersampling_equals_the_full_grid():
    meshes, cam = _scene(), _camera(dist=(-0.1, 0.05, 0.0, 0.0, 0.0))
    cfg = ShadingConfig(supersample=4, **FLAT)
    img = render_shaded(meshes, cam, cfg, np.random.default_rng(0)).astype(np.float64)
    K = cam.K  # every pixel's 16 sub-samples, shaded and averaged
    xn = pixel_rays(K.width, K.height, tuple(K.K.ravel()), tuple(cam.dist), 4)
    full = shaded._cast(ray_scene(meshes), cam.T_world_cam[:3, :3], cam.T_world_cam[:3, 3], xn, cfg)
    full = full.reshape(K.height, 4, K.width, 4).mean(axis=(1, 3))
    d = np.abs(img - np.rint(full))
    assert d.max() <= 1.0, d.max()
    assert np.ptp(img) > 100  # the scene is in view


def test_render_window_equals_the_pixels_of_a_full_image():
    meshes, cam = _scene(), _camera()
    cfg = ShadingConfig(supersample=4, **dict(FLAT, blur_sigma_px=0.5))
    full = render_shaded(meshes, cam, cfg, np.random.default_rng(0)).astype(np.float64)
    u, v, h = 70, 55, 12
    win = render_window(ray_scene(meshes), cam.K, cam.T_world_cam, cfg, (u, v), h)
    assert win.shape == (2 * h + 1, 2 * h + 1)
    assert np.abs(win - full[v - h:v + h + 1, u - h:u + h + 1]).max() <= 0.51  # 8-bit rounding only
    # a sub-pixel centre: the window centred on (u + 0.4, v - 0.3) is the full image of a camera
    # whose principal point lies 0.4 px left and 0.3 px lower, at (u, v)
    K = cam.K
    shifted = Camera(Intrinsics(K.width, K.height, K.fx, K.fy, K.cx - 0.4, K.cy + 0.3), cam.dist, cam.T_world_cam)
    full2 = render_shaded(meshes, shifted, cfg, np.random.default_rng(0)).astype(np.float64)
    win2 = render_window(ray_scene(meshes), cam.K, cam.T_world_cam, cfg, (u + 0.4, v - 0.3), h)
    assert np.abs(win2 - full2[v - h:v + h + 1, u - h:u + h + 1]).max() <= 0.51
    assert np.abs(win2 - win).max() > 5  # and it is not the same window


def test_mujoco_renderer_draws_the_same_image_as_the_ray_caster():
    """Where EGL is present: the gantry scene by MuJoCo's OpenGL renderer (a centred pinhole at 2x,
    resampled through the true lens) against the ray caster, with no sensor effects. Without EGL
    the renderer must refuse with the reason, not fail later."""
    from peghole.cell.gantry_config import GantryCellConfig
    from peghole.errors import SensorError
    from peghole.sensors.mujoco_gray import MujocoGrayCamera, gl_unavailable, rig
    from peghole.sim.gantry import GantryScene, GantrySim

    cfg = GantryCellConfig()
    flat = cfg.shading.model_copy(update=FLAT)
    cams = {"top": cfg.top.camera()}
    sim = GantrySim(GantryScene.random(cfg.scene, np.random.default_rng(3)), cfg.kinematics, settle_s=0.0,
                    rig=rig(cams, flat))
    reason = gl_unavailable()
    if reason is not None:
        with pytest.raises(SensorError, match="EGL"):
            MujocoGrayCamera(sim.model)
        pytest.skip(reason)
    cam = MujocoGrayCamera(sim.model)
    try:
        a = cam.render(sim.data, "top", cams["top"], flat, np.random.default_rng(0)).astype(np.float64)
        with pytest.raises(SensorError, match="not in the model"):
            cam.render(sim.data, "side", cfg.side.camera(), flat, np.random.default_rng(0))
    finally:
        cam.close()
    b = render_shaded(sim.geoms_for_render(), cams["top"], flat, np.random.default_rng(0)).astype(np.float64)
    d = np.abs(a - b)
    assert np.median(d) <= 0.5 and d.mean() < 0.5, (np.median(d), d.mean())  # same geometry, light and lens
    assert np.percentile(d, 99) < 10  # edges: 2x2 bilinear samples against 16 exact ones
