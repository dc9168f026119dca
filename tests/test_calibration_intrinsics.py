"""Intrinsics from rendered images of the simulated eye-in-hand camera (seed 001's k1, k2, k3 +
principal point model), view rejection, and the bad-input messages."""

import numpy as np
import pytest

from peghole.calibration.diagnostics import CalibrationWarning
from peghole.calibration.intrinsics import IntrinsicsConfig, calibrate_intrinsics, image_size_of, target_pose
from peghole.calibration.sim import SimCalibrationConfig, simulate_intrinsics
from peghole.calibration.targets import ChessboardTarget, Detection
from peghole.errors import CalibrationError


@pytest.fixture(scope="module")
def session():
    cfg = SimCalibrationConfig(target=ChessboardTarget())
    samples, K, dist = simulate_intrinsics(cfg, np.random.default_rng(1), n_views=20)
    dets = {s.name: cfg.target.detect(s.image) for s in samples}
    return samples, K, dist, dets


def _radial_px(dist, r, f):
    """Radial distortion displacement (px) at normalized radius r."""
    return f * r * (dist[0] * r**2 + dist[1] * r**4 + dist[4] * r**6)


@pytest.mark.slow
def test_rendered_images_recover_K_and_distortion(session):
    samples, K, dist, dets = session
    assert all(d is not None for d in dets.values())
    res = calibrate_intrinsics(dets, (K.width, K.height))
    assert res.rejected == {}
    assert res.rms_px < 0.08
    est = np.array([res.intrinsics.fx, res.intrinsics.fy, res.intrinsics.cx, res.intrinsics.cy])
    true = np.array([K.fx, K.fy, K.cx, K.cy])
    assert np.all(np.abs(est - true) / true < 0.005)  # within 0.5 %
    assert np.all(np.abs(est - true) < 0.5)  # and within half a pixel
    # the lens: the distortion field (k1, k2, k3 trade off against each other) within 0.5 % of its
    # largest value over the image radii the target covered; tangential terms fixed at 0
    pts = np.vstack([d.image_points for d in dets.values()])
    r_cov = np.hypot((pts[:, 0] - K.cx) / K.fx, (pts[:, 1] - K.cy) / K.fy).max()
    r = np.linspace(0, r_cov, 200)
    err = np.abs(_radial_px(res.dist, r, K.fx) - _radial_px(dist, r, K.fx)).max()
    assert err < 0.005 * np.abs(_radial_px(dist, r, K.fx)).max()
    assert res.dist[0] == pytest.approx(dist[0], rel=0.05)
    assert res.dist[2] == 0 and res.dist[3] == 0


@pytest.mark.slow
def test_pnp_pose_of_each_view_matches_the_truth(session):
    samples, K, dist, dets = session
    from peghole import spatial

    s = samples[3]
    T_est, rms = target_pose(dets[s.name], K.K, dist)
    t, r = spatial.pose_error(T_est, spatial.invert(s.T_base_cam_true) @ s.T_base_target_true)
    assert rms < 0.1 and t < 0.5e-3 and np.degrees(r) < 0.05


@pytest.mark.slow
def test_bad_view_is_rejected_by_name(session):
    samples, K, dist, dets = session
    rng = np.random.default_rng(7)
    bad = dict(dets)
    d = dets["view_05"]
    bad["view_05"] = Detection(d.ids, d.image_points + rng.normal(0, 2.0, d.image_points.shape), d.object_points)
    res = calibrate_intrinsics(bad, (K.width, K.height))
    assert list(res.rejected) == ["view_05"]
    assert "reprojection RMS" in res.rejected["view_05"]
    assert abs(res.intrinsics.fx - K.fx) / K.fx < 0.005


@pytest.mark.slow
def test_missing_target_warns_and_too_few_views_raise(session):
    samples, K, dist, dets = session
    some = {n: dets[n] for n in list(dets)[:6]}
    some["view_03"] = None
    with pytest.warns(CalibrationWarning, match="view_03 \\(target not found\\)"):
        res = calibrate_intrinsics(some, (K.width, K.height), IntrinsicsConfig(min_views=5))
    assert "view_03" in res.rejected
    with pytest.raises(CalibrationError, match="at least 5 views"):
        with pytest.warns(CalibrationWarning):
            calibrate_intrinsics({n: dets[n] for n in list(dets)[:4]} | {"x.png": None}, (K.width, K.height))


def test_images_of_mixed_sizes_are_named():
    imgs = {"a.png": np.zeros((480, 640), np.uint8), "b.png": np.zeros((480, 640), np.uint8),
            "c.png": np.zeros((720, 1280), np.uint8)}
    with pytest.raises(CalibrationError, match="c.png are not 640x480"):
        image_size_of(imgs)
