import numpy as np
import pytest
import trimesh

from peghole import spatial
from peghole.errors import SensorError
from peghole.sensors.camera import Intrinsics, points_from_depth
from peghole.sensors.noise import DepthNoise, apply_depth_noise
from peghole.sensors.render import RaycastScene


def test_d435_intrinsics_field_of_view():
    K = Intrinsics.from_fov(640, 480, 87.0)
    assert np.degrees(2 * np.arctan(0.5 * K.width / K.fx)) == pytest.approx(87.0)
    assert (K.cx, K.cy) == (319.5, 239.5)


def _plane_scene(z: float):
    rs = RaycastScene()
    box = trimesh.creation.box((3.0, 3.0, 0.01))
    rs.add(box.vertices, box.faces, spatial.transform_from(p=[0, 0, -0.005]), "table")
    T_world_cam = spatial.look_at([0.0, 0.0, z], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])
    return rs, T_world_cam


def test_render_is_z_depth_through_pixel_centres():
    K = Intrinsics.from_fov(64, 48, 87.0)
    rs, T = _plane_scene(0.5)
    depth, cos, gid = rs.render(T, K)
    assert np.allclose(depth, 0.5, atol=1e-6)  # z-depth, not range, on a fronto-parallel plane
    assert (gid == 0).all() and cos.min() > 0.5
    # back-projected points land on the plane z = 0 in the world, at the pixel-centre rays
    p_world = spatial.apply(T, points_from_depth(depth, K)[0])
    assert np.abs(p_world[:, 2]).max() < 1e-6
    u = K.project(spatial.apply(spatial.invert(T), p_world))
    v_idx, u_idx = np.divmod(np.arange(K.width * K.height), K.width)
    assert np.abs(u[:, 0] - u_idx).max() < 1e-6 and np.abs(u[:, 1] - v_idx).max() < 1e-6


def test_depth_noise_grows_with_square_of_range():
    K = Intrinsics.from_fov(320, 240, 87.0)
    noise = DepthNoise(dropout_base=0.0, dropout_grazing=0.0, disparity_step_px=0.0)
    stds = []
    for z in (0.5, 1.0):
        rs, T = _plane_scene(z)
        depth, cos, _ = rs.render(T, K)
        d = apply_depth_noise(depth, cos, K.fx, noise, np.random.default_rng(0))
        c = d[60:180, 80:240]
        stds.append(np.std(c[c > 0]))
        expected = z**2 * noise.sigma_disparity_px / (K.fx * noise.baseline_m)
        assert stds[-1] == pytest.approx(expected, rel=0.1)
    assert stds[1] / stds[0] == pytest.approx(4.0, rel=0.15)


def test_dropouts_at_grazing_angles_and_light_presets():
    K = Intrinsics.from_fov(64, 48, 87.0)
    z = np.full((48, 64), 0.6)
    cos = np.ones_like(z)
    cos[:, :32] = 0.1  # grazing on the left half
    d = apply_depth_noise(z, cos, K.fx, DepthNoise(), np.random.default_rng(1))
    assert (d[:, :32] == 0).mean() > 0.3 > (d[:, 32:] == 0).mean()
    assert DepthNoise.for_light("dim").sigma_disparity_px > DepthNoise.for_light("normal").sigma_disparity_px


def test_points_from_depth_rejects_wrong_shape():
    K = Intrinsics.from_fov(64, 48, 87.0)
    with pytest.raises(SensorError, match="shape"):
        points_from_depth(np.zeros((10, 10)), K)


def test_tof_noise_reproduces_the_real_scans_figures():
    """The ToF preset (issue #9: fed back from the SICK scan): 2.15 mm of pixel noise at 0.7 m, a
    4 mm slowly varying bias, 3.7 % missing returns, and mixed pixels between fore- and background
    on a depth edge (the scan's streaks), none away from it."""
    from peghole.sensors.noise import TofNoise, apply_tof_noise

    rng = np.random.default_rng(0)
    z = np.full((144, 176), 0.7)
    z[:, 100:] = 0.8  # a 10 cm step: a depth edge at column 100
    out = apply_tof_noise(z, TofNoise(), rng)
    ok = out > 0
    assert abs((~ok).mean() - 0.037) < 0.01
    flat = out[:, 10:90]
    both = (flat[:, 1:] > 0) & (flat[:, :-1] > 0)
    pixel_noise = np.std((flat[:, 1:] - flat[:, :-1])[both]) / np.sqrt(2)
    assert 0.0018 < pixel_noise < 0.0026  # 2.17 mm at 0.7 m
    dev = (flat - 0.7)[flat > 0]
    assert 0.0035 < np.std(dev) < 0.0056  # sqrt(4^2 + 2.2^2) mm: the bias dominates
    between = ok & (out > 0.735) & (out < 0.765)
    cols = np.nonzero(between)[1]
    assert between.sum() > 20 and set(cols.tolist()) <= {99, 100}


def test_camera_config_uses_the_tof_model_when_given():
    from peghole.config import CameraConfig
    from peghole.sensors.noise import TofNoise

    z = np.full((48, 64), 0.7)
    cam = CameraConfig(width=64, height=48, tof=TofNoise(bias_std_m=0.0, dropout_base=0.0))
    out = cam.noisy(z, np.ones_like(z), 50.0, np.random.default_rng(1))
    assert np.all(out > 0) and 0.0015 < np.std(out - 0.7) < 0.003
