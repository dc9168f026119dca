"""The plug cell's sensor noise profiles and the seed's pose pipeline as published (issue #22)."""

import numpy as np
import pytest

from peghole import spatial
from peghole.errors import ConfigError
from peghole.sensors.plug_sensor import PlugSensorConfig, noisy_depth, on_stride

F_CELL = 2232.0  # the plug camera's focal length, px (1280 px over 32 deg)


def test_d435_profile_has_the_d435s_depth_noise_in_metres_on_the_finer_grid():
    """A flat wall at 0.45 m facing the camera: the D435 profile's spread is its own
    sigma_z = z^2 sigma_d / (f B) = 0.2025 * 0.08 / (675 * 0.05) = 0.48 mm, whatever the grid
    (the structured light's is 0.04 mm); the ToF's is its 3.1 mm/m (1.4 mm) plus its 4 mm bias."""
    rng = np.random.default_rng(0)
    z = np.full((256, 320), 0.45)
    cos = np.ones_like(z)
    d = noisy_depth(z, cos, F_CELL, PlugSensorConfig(noise="d435"), rng)
    ok = d > 0
    assert ok.mean() > 0.98
    assert np.std(d[ok] - 0.45) == pytest.approx(0.2025 * 0.08 / (675 * 0.05), rel=0.1)
    coarse = noisy_depth(z, cos, 675.0, PlugSensorConfig(noise="d435"), rng)  # on the D435's own grid: the same
    assert np.std(coarse[coarse > 0] - 0.45) == pytest.approx(np.std(d[ok] - 0.45), rel=0.1)
    t = noisy_depth(z, cos, F_CELL, PlugSensorConfig(noise="tof"), rng)
    assert np.std(t[t > 0] - 0.45) > 2 * np.std(d[ok] - 0.45)
    assert on_stride((6, 6), 3).sum() == 4 and on_stride((6, 6), 3)[1, 1]
    assert PlugSensorConfig(noise="d435").stride() == 3 and PlugSensorConfig().stride() == 1
    with pytest.raises(ConfigError, match="d435"):
        PlugSensorConfig(noise="tof", world="hard")


def test_hard_world_adds_the_d435_artifacts():
    """A step (a 20 mm box on the table): the hard world's IR shadow and flying pixels leave
    more holes and off-surface depths near the step than the nominal D435 profile."""
    z = np.full((128, 160), 0.45)
    z[40:90, 60:100] = 0.43
    cos = np.ones_like(z)
    nom = noisy_depth(z, cos, F_CELL / 8, PlugSensorConfig(noise="d435"), np.random.default_rng(1))
    hard = noisy_depth(z, cos, F_CELL / 8, PlugSensorConfig(noise="d435", world="hard"), np.random.default_rng(1))
    assert (hard == 0).sum() > (nom == 0).sum() + 20


@pytest.fixture(scope="module")
def scene_450():
    from peghole.perception.segment.dataset import render_sample
    from peghole.perception.segment.scene import PlugSceneConfig

    out = {}
    for noise in ("structured_light", "d435"):
        cfg = PlugSceneConfig(sensor=PlugSensorConfig(noise=noise))
        depth, label, T_cam_part, _ = render_sample(cfg, 0, 450, 1)
        out[noise] = (cfg, depth, label, T_cam_part)
    return out


def _pose(cfg, depth, label, pose_cfg):
    from peghole.perception.plug_pose import estimate_pose, table_plane_in_camera
    from peghole.sensors.camera import points_from_depth

    d = np.where(on_stride(depth.shape, cfg.sensor.stride()) & (label > 0), depth, 0.0)
    pts, _ = points_from_depth(d, cfg.camera.intrinsics())
    return estimate_pose(pts, pose_cfg, table_plane_cam=table_plane_in_camera(cfg.T_base_cam())), len(pts)


@pytest.mark.slow
def test_the_noise_profile_changes_the_pose_error_measurably(scene_450):
    """Test scene 450, B's true mask, our pipeline. Measured: structured light 0.002 mm / 0.004
    deg on 23k points; D435 noise at the D435's density 0.050 mm / 0.152 deg on 2.7k points."""
    from peghole.perception.plug_pose import PoseConfig

    err = {}
    for noise, (cfg, depth, label, T_cam_part) in scene_450.items():
        r, n = _pose(cfg, depth, label, PoseConfig())
        t, a = spatial.pose_error(T_cam_part, r.T_cam_part)
        err[noise] = (t * 1e3, np.degrees(a), n)
    sl, d4 = err["structured_light"], err["d435"]
    assert sl[2] > 7 * d4[2]  # every 3rd pixel in u and v
    assert d4[1] > 5 * sl[1] and d4[0] > 5 * sl[0]  # the D435's noise shows in the pose
    assert d4[0] < 0.5 and d4[1] < 0.5  # and still within the target


@pytest.mark.slow
def test_the_seed_pipeline_as_published_recovers_a_known_pose():
    """The seed's pipeline (SOR eq. 5 two-sided 1 sigma on the raw points, voxel grid, FPFH,
    SAC-IA, point-to-point ICP eq. 8) on points sampled from B's upper part (what a camera above
    sees; no noise) under a known camera pose. Measured: 0.0007 mm / 0.04 deg (ours: 0.0007 mm /
    0.003 deg); of three poses tried the seed's pipeline recovered two (0.005 mm / 0.03 deg) and
    flipped the third by 178 deg (B's near half-turn symmetry: no hops, no retry in the seed)."""
    from peghole.perception.plug_pose import PoseConfig, _model, _pcd, estimate_pose, seed_as_published

    cfg = seed_as_published()
    assert cfg.sor_before_voxel and cfg.sor_two_sided and cfg.sor_std_ratio == 1.0 and cfg.method == "sac_ia"
    assert cfg.fine_icp == "point_to_point" and cfg.coarse_icp == "none" and cfg.hop_deg == () and cfg.retries == 0
    dense, _, _, _ = _model("plug_b", 40000, 0.0015, 0.0075, 0.003)
    P = np.asarray(dense.points)
    P = P[P[:, 2] > 0.004]  # what a camera above sees: the housing's upper part, the collar and the bore
    T_cam_part = spatial.transform_from_rotvec([2.9, 0.2, 0.4], [0.01, -0.02, 0.45])
    Q = spatial.apply(T_cam_part, P[::4])
    assert len(_pcd(Q).points) > 1000
    r = estimate_pose(Q, PoseConfig(pipeline="seed"))
    t, a = spatial.pose_error(T_cam_part, r.T_cam_part)
    assert t < 0.1e-3 and np.degrees(a) < 0.5, (t, np.degrees(a))


@pytest.mark.slow
def test_segment_eval_without_data_renders_a_fresh_held_out_split(tmp_path):
    """``peghole segment eval`` without --data: 2 scenes of seed 1 rendered now, the geometric
    segmenter (no torch needed) scored on them; seed 0 (the training set) is refused.
    Measured: accuracy 0.996 on seed 1's first 2 scenes."""
    import json

    from typer.testing import CliRunner

    from peghole.cli import app

    out = tmp_path / "eval.json"
    r = CliRunner().invoke(app, ["segment", "eval", "--n", "2", "--segmenter", "geometric", "--json", str(out)])
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert rep["images"] == 2 and rep["split"].startswith("fresh (seed 1") and rep["accuracy"] > 0.98
    r = CliRunner().invoke(app, ["segment", "eval", "--n", "2", "--seed", "0"])
    assert r.exit_code != 0 and "training" in " ".join(r.output.split())
