"""The refinements that beat the closed forms, on synthetic stations with a known X and Z
(``synthetic.synthetic_stations``; the robot's report off by 0.1 mm / 0.01° per axis):

* images: the default's bundle adjustment (noise levels by variance components) against every
  closed form;
* pose pairs: the loop whitened by its modelled per-station covariance (PnP of a virtual target +
  the robot), in a world where T_cam_target comes from PnP (depth error ≫ lateral) and in one
  with isotropic pose noise, where the closed forms are already near the ML estimate;
* outliers removed by the leave-one-out filter with their reasons, and unit (mm given as m) and
  convention (inverted poses) mistakes named by the loop residual, both mounts.
"""

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from peghole import spatial
from peghole.calibration import chain as ch
from peghole.calibration import handeye as he
from peghole.calibration import loopnoise
from peghole.calibration.pipeline import calibrate_hand_eye, calibrate_pose_pairs
from peghole.calibration.readings import check_loop_readings
from peghole.calibration.synthetic import synthetic_stations
from peghole.calibration.targets import Detection
from peghole.errors import CalibrationError

NAMES = [f"st{i:02d}" for i in range(20)]
ROBOT = dict(robot_t_sigma_m=1e-4, robot_r_sigma_rad=np.radians(0.01))
FAR = dict(px_sigma=0.3, grid=(10, 10), pitch_m=0.0254, distance_m=(0.6, 1.0))  # rct-like, PnP depth 0.5 mm


def _err(T, T_true):
    t, r = he.mount_error(T, T_true)
    return t * 1e3, float(np.degrees(r))


def _closed_forms(s, mount):
    """Mean-free summary: each closed form's (X mm, X °, Z mm, Z °)."""
    return np.array([[*_err(x.X, s.X), *_err(x.Y, s.Y)] for x in
                     (he.solve_hand_eye(s.T_base_flange, s.T_cam_target, mount, m) for m in he.METHODS)])


def test_pnp_noise_is_anisotropic_and_the_model_says_so():
    """PnP's error in the synthetic stations: depth along the optical axis 5x the lateral error,
    tilt 3x the roll (measured over 10 x 20 stations: 0.48 vs 0.09 mm, 0.13° vs 0.03°); the
    virtual-target model of ``loopnoise`` has the same shape."""
    err = []
    for seed in range(10):
        s = synthetic_stations(np.random.default_rng(seed), n=20, **FAR, **ROBOT)
        for B, Bt in zip(s.T_cam_target, s.T_cam_target_true):
            d = B @ spatial.invert(Bt)  # a left error in the camera frame
            err.append(np.r_[B[:3, 3] - Bt[:3, 3], Rotation.from_matrix(d[:3, :3]).as_rotvec()])
    sd = np.std(err, axis=0)
    assert sd[2] > 4 * max(sd[0], sd[1]) and min(sd[3], sd[4]) > 2.5 * sd[5], sd
    shapes = loopnoise.pnp_shapes(s.T_cam_target, ch.viewed_centre(s.T_cam_target), 0.1)
    sd_model = np.sqrt(np.diagonal(shapes, axis1=1, axis2=2)).mean(axis=0)
    assert sd_model[2] > 4 * max(sd_model[:2]) and min(sd_model[3:5]) > 2.5 * sd_model[5], sd_model


@pytest.mark.slow
@pytest.mark.parametrize("mount", he.MOUNTS)
def test_pose_loop_with_the_noise_model_halves_the_closed_forms(mount):
    """rct-like PnP poses, 5 seeds: the modelled covariance (the pose-pair default) at most half
    the median closed form's error in X and Z, translation and rotation (measured ratios in-hand
    0.23 / 0.51 / 0.29 / 0.50 over 8 seeds); the isotropic loop does not get the rotation (0.7-0.9)."""
    cf, model, iso = [], [], []
    for seed in range(5):
        s = synthetic_stations(np.random.default_rng(1000 + seed), mount=mount, n=20, **FAR, **ROBOT)
        cf.append(_closed_forms(s, mount))
        rep = calibrate_pose_pairs(s.T_base_flange, s.T_cam_target, NAMES, mount)
        model.append([*_err(rep.result.X, s.X), *_err(rep.result.Y, s.Y)])
        f = ch.refine_pose_loop(rep.methods["park"].solution, s.T_base_flange, s.T_cam_target)
        iso.append([*_err(f.solution.X, s.X), *_err(f.solution.Y, s.Y)])
    med = np.median(np.mean(cf, axis=0), axis=0)
    r_model, r_iso = np.mean(model, axis=0) / med, np.mean(iso, axis=0) / med
    assert np.all(r_model < 0.6) and r_model.mean() < 0.45, (r_model, r_iso)
    assert r_model[1] < r_iso[1] and r_model[3] < r_iso[3]
    assert rep.fit.noise is not None and rep.method.endswith("+refined")
    # the estimated levels: the robot's 0.01° rotation within a factor 3 (its 0.1 mm translation is
    # not separable from PnP's lateral error at these levels: it comes out near 0, PnP's level takes it)
    assert np.radians(0.01) / 3 < rep.fit.noise["robot_r_rad"] < 3 * np.radians(0.01), rep.fit.noise


def test_isotropic_pose_noise_leaves_the_closed_forms_near_ml():
    """T_cam_target with isotropic noise (0.2 mm / 0.02° per axis), 4 seeds: the closed forms are
    already near the ML estimate; the model refinement stays within 0.75-1.15 of the median closed
    form (measured 0.87 / 0.92 / 0.94 / 0.96 over 10 seeds) — it cannot halve here."""
    cf, model = [], []
    for seed in range(4):
        s = synthetic_stations(np.random.default_rng(1000 + seed), n=20, target_noise="isotropic",
                               target_t_sigma_m=2e-4, target_r_sigma_rad=np.radians(0.02), **ROBOT)
        cf.append(_closed_forms(s, "in-hand"))
        f = ch.refine_pose_loop(he.solve_hand_eye(s.T_base_flange, s.T_cam_target, "in-hand", "park"),
                                s.T_base_flange, s.T_cam_target, weighting="model")
        model.append([*_err(f.solution.X, s.X), *_err(f.solution.Y, s.Y)])
    r = np.mean(model, axis=0) / np.median(np.mean(cf, axis=0), axis=0)
    assert np.all(r > 0.6) and np.all(r < 1.2), r


@pytest.mark.slow
def test_image_default_bundle_adjustment_halves_the_closed_forms():
    """Pixels 0.15 px, 4 seeds, in-hand: the default's bundle adjustment (X and Z with every robot
    pose corrected within its estimated noise) at most ~half the median closed form in X and Z
    (measured 0.36 / 0.49 / 0.35 / 0.43 over 8 seeds, the plain chain 0.67 / 0.84 / 0.44 / 0.65)."""
    cf, ba = [], []
    for seed in range(4):
        s = synthetic_stations(np.random.default_rng(1000 + seed), n=20, px_sigma=0.15, **ROBOT)
        cf.append(_closed_forms(s, "in-hand"))
        f = ch.refine_chain(he.solve_hand_eye(s.T_base_flange, s.T_cam_target, "in-hand", "park"), s.T_base_flange,
                            s.image_points, [s.object_points] * 20, s.K, np.zeros(5), robot_sigma="auto")
        ba.append([*_err(f.solution.X, s.X), *_err(f.solution.Y, s.Y)])
    r = np.mean(ba, axis=0) / np.median(np.mean(cf, axis=0), axis=0)
    assert np.all(r < 0.6) and r.mean() < 0.5, r
    assert 0.1 < f.px_sigma < 0.2 and 5e-5 < f.robot_sigma[0] < 2e-4, (f.px_sigma, f.robot_sigma)
    assert f.station_correction.shape == (20, 2) and np.median(f.station_correction[:, 0]) < 3e-4


@pytest.mark.slow
@pytest.mark.parametrize("mount", he.MOUNTS)
def test_image_default_removes_the_outliers_and_reports_each_station(mount):
    """2 of 20 stations with the robot pose 5 mm / 1° off: the default's leave-one-out filter on
    the refined chain removes both (at most one more), says why, and the bundle adjustment on the
    rest lands X within 0.3 mm / 0.05° (measured in-hand 0.10 mm / 0.015°)."""
    s = synthetic_stations(np.random.default_rng(7), mount=mount, n=20, px_sigma=0.15, outliers=2, **ROBOT)
    dets = {n: Detection(np.arange(len(s.object_points)), uv, s.object_points) for n, uv in zip(NAMES, s.image_points)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep = calibrate_hand_eye(dets, dict(zip(NAMES, s.T_base_flange)), mount, K=s.K, dist=np.zeros(5))
    bad = {NAMES[i] for i in s.outliers}
    assert bad <= set(rep.removed) and len(rep.removed) <= 3, (rep.removed, bad)
    assert all("fell from" in rep.removal_reasons[n] and " px " in rep.removal_reasons[n] for n in rep.removed)
    assert rep.method.endswith("+BA") and not rep.bundle_note
    t, r = _err(rep.result.X, s.X)
    assert t < 0.3 and r < 0.05, (t, r)
    good = [rep.station_px[n] for n in rep.names if n not in rep.removed]
    assert all(rep.station_px[n] > 3 * np.median(good) for n in bad)  # the outliers stand out per station
    assert set(rep.station_correction_m_rad) == set(rep.names) - set(rep.removed)


def _inv(Ts):
    return np.array([spatial.invert(T) for T in Ts])


@pytest.mark.parametrize("mount", he.MOUNTS)
@pytest.mark.parametrize("mistake, fix", [
    ("robot inverted", "--robot-convention flange-base"),
    ("target inverted", "--target-convention target-cam"),
    ("robot in mm", "--robot-units mm"),
    ("target in mm", "--target-units mm"),
])
def test_unit_and_convention_mistakes_are_named(mount, mistake, fix):
    """Each mistake leaves a loop residual far above the right reading's (measured ≥ 40x); the
    error names the fix. The right reading passes."""
    s = synthetic_stations(np.random.default_rng(5), mount=mount, n=20, **ROBOT)
    A, B = s.T_base_flange.copy(), s.T_cam_target.copy()
    if mistake == "robot inverted":
        A = _inv(A)
    elif mistake == "target inverted":
        B = _inv(B)
    elif mistake == "robot in mm":
        A[:, :3, 3] *= 1e3
    else:
        B[:, :3, 3] *= 1e3
    hyps = check_loop_readings(s.T_base_flange, s.T_cam_target, mount)  # as given: no error
    assert hyps[0].t_rms_m < 2e-3
    with pytest.raises(CalibrationError) as e:
        check_loop_readings(A, B, mount)
    msg = str(e.value)
    assert fix in msg, msg
    given, fixed = [float(x) for x in __import__("re").findall(r"([\d.e+-]+) mm /", msg)[:2]]
    assert given > 20 * fixed, msg
