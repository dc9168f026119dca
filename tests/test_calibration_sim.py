"""Simulated calibration sessions end to end: pose plans on the FR3, rendered images, OpenCV
detection and PnP, every hand–eye method, the seed's filtering, errors against the true mount."""

import warnings

import numpy as np
import pytest

from peghole import spatial
from peghole.calibration import handeye as he
from peghole.calibration.diagnostics import CalibrationWarning
from peghole.calibration.pipeline import HandEyeConfig, calibrate_hand_eye, report_figures
from peghole.calibration.poses import LINK_FRAMES, PosePlanConfig, plan_poses
from peghole.calibration.sim import (
    NOMINAL_T_FLANGE_CAM,
    KinematicCell,
    SimCalibrationConfig,
    calibrate_in_sim,
    capture_session,
    table_target_pose,
)
from peghole.calibration.targets import ChessboardTarget
from peghole.errors import CalibrationError
from peghole.robots.fr3 import FR3Model


@pytest.fixture(scope="module")
def fr3():
    return FR3Model()


def test_pose_plan_is_reachable_diverse_and_clear_of_the_table(fr3):
    cfg = SimCalibrationConfig()
    target = cfg.target
    T_base_target = table_target_pose(target, cfg.target_xy_m, 0.0, 0.0)
    plan = plan_poses(fr3, target, T_base_target, cfg.camera.intrinsics(), "in-hand", NOMINAL_T_FLANGE_CAM,
                      PosePlanConfig(n_poses=12), np.random.default_rng(4))
    assert plan.q.shape == (12, 7)
    for q, T in zip(plan.q, plan.T_base_flange):
        assert np.abs(fr3.fk(q, "flange") - T).max() < 1e-5
        assert fr3.limits.within(q, 0.05)
        assert min(fr3.fk(q, f)[2, 3] for f in LINK_FRAMES) > 0.04
    rep = he.rotation_diversity(plan.T_base_flange)
    assert np.degrees(rep.max_relative_angle_rad) > 30 and rep.axis_spread > 0.2
    # every view sees the whole board from its front, 0.38-0.55 m away
    for T_bc in plan.T_base_cam:
        T_ct = spatial.invert(T_bc) @ T_base_target
        uv = cfg.camera.intrinsics().project(spatial.apply(T_ct, target.object_points()))
        assert uv.min() > 0 and uv[:, 0].max() < 640 and uv[:, 1].max() < 480
        assert 0.3 < np.linalg.norm(T_ct[:3, 3]) < 0.65


@pytest.mark.slow
def test_unreachable_target_is_explained(fr3):
    target = ChessboardTarget()
    far = table_target_pose(target, (1.6, 0.0), 0.0, 0.0)
    with pytest.raises(CalibrationError, match="feasible.*unreachable"):
        plan_poses(fr3, target, far, SimCalibrationConfig().camera.intrinsics(), "in-hand", NOMINAL_T_FLANGE_CAM,
                   PosePlanConfig(n_poses=10, n_candidates=60), np.random.default_rng(0))


def test_capture_session_calls_capture_from_the_true_camera_pose(fr3):
    cfg = SimCalibrationConfig()
    T_mount_true = NOMINAL_T_FLANGE_CAM @ spatial.transform_from_rotvec([0.002, 0, 0.004], [0.002, -0.001, 0.0015])
    T_bt = table_target_pose(cfg.target, cfg.target_xy_m, 0.0, 0.0)
    cell = KinematicCell(fr3, cfg.target, cfg.camera.intrinsics(), cfg.camera.dist(), cfg.render, "in-hand",
                         T_mount_true, T_bt, np.random.default_rng(0))
    plan = plan_poses(fr3, cfg.target, T_bt, cfg.camera.intrinsics(), "in-hand", NOMINAL_T_FLANGE_CAM,
                      PosePlanConfig(n_poses=3), np.random.default_rng(1))
    seen = []

    def capture(T_base_cam):  # a workcell would render its own scene here
        seen.append(T_base_cam)
        return cell.capture(T_base_cam)

    samples = capture_session(plan.q, cell.move, capture, "in-hand", T_mount_true, cell.T_base_target_now)
    for s, T in zip(samples, seen):
        assert np.allclose(T, fr3.fk(s.q, "flange") @ T_mount_true)
        assert cfg.target.detect(s.image) is not None


@pytest.mark.slow
@pytest.mark.parametrize("mount", ["in-hand", "to-hand"])
def test_corrupted_session_meets_the_accuracy_targets_after_filtering(mount, fr3):
    """M = 20 poses, 15 % corrupted (robot pose off by mm/deg, or an image taken while moving),
    intrinsics calibrated from the same images: the filter removes the bad samples and X lands
    within 0.3 mm / 0.05° of the true mount (nominal is 3 mm / 0.3° off)."""
    cfg = SimCalibrationConfig(mount=mount, corrupt_fraction=0.15)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rep, data, truth = calibrate_in_sim(cfg, np.random.default_rng(11), model=fr3)
    assert len(data.corrupted) == 3
    assert set(data.corrupted) <= set(rep.removed)
    assert len(rep.removed) <= 5
    assert any(issubclass(w.category, CalibrationWarning) and "filtering removed" in str(w.message) for w in caught)
    assert truth["translation_error_mm"] < 0.3 and truth["rotation_error_deg"] < 0.05
    assert truth["nominal_translation_error_mm"] == pytest.approx(3.0)
    assert rep.E_m < 0.1e-3
    # without filtering the corrupted samples pull every method off by far more
    assert "+refined" in rep.method  # the default: every closed form refined on the image
    start = rep.method.split("+")[0]
    raw = truth["methods"][start]
    assert raw["translation_error_mm"] > 3 * truth["translation_error_mm"]
    assert rep.methods[start].E_m > 10 * rep.E_m
    assert all(n in rep.removal_reasons for n in data.corrupted)  # each removal with its reason
    assert truth["point_to_point_error_mm"]["mean"] < 0.3
    fig = report_figures(rep)
    assert fig["reprojection_error_mm"] == pytest.approx(rep.E_m * 1e3)
    assert set(fig["methods"]) == set(he.METHODS)


def test_pose_and_image_counts_must_match():
    msg = "images without a pose: \\['b.png'\\].*poses without an image: \\['c.png'\\]"
    with pytest.raises(CalibrationError, match=msg):
        calibrate_hand_eye({"a.png": None, "b.png": None}, {"a.png": np.eye(4), "c.png": np.eye(4)}, "in-hand",
                           K=np.eye(3))


@pytest.mark.slow
def test_large_residuals_name_the_sample(fr3):
    """No filtering, one robot pose 5 mm off: the warning names that view."""
    cfg = SimCalibrationConfig(poses=PosePlanConfig(n_poses=12), n_check_views=0)
    from peghole.calibration.sim import simulate_hand_eye

    data = simulate_hand_eye(cfg, np.random.default_rng(5), fr3)
    dets = {s.name: cfg.target.detect(s.image) for s in data.samples}
    poses = {s.name: s.T_base_flange for s in data.samples}
    poses["view_04"] = spatial.transform_from(p=[0.005, 0, 0]) @ poses["view_04"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rep = calibrate_hand_eye(dets, poses, "in-hand", K=data.K_true.K, dist=data.dist_true,
                                 cfg=HandEyeConfig(filter_max_removed=0, methods=("tsai",)))
    msgs = [str(w.message) for w in caught if issubclass(w.category, CalibrationWarning)]
    assert any(m.startswith("large hand-eye residuals at view_04") for m in msgs)
    assert any("E = " in m and "largest deviations: view_04" in m for m in msgs)
    assert rep.removed == () and rep.deviation_m["view_04"] > 2e-3


@pytest.mark.slow
def test_eye_to_hand_session_through_the_mujoco_arm_clears_the_table():
    """Seed 0's 20-pose eye-to-hand plan once swung the Franka Hand's fingertips into the table
    (the plan checked only link origins): now the fingertips keep the clearance too, and the
    session through the MuJoCo arm recovers the camera."""
    from peghole.calibration.poses import PosePlanConfig
    from peghole.calibration.sim import SimCalibrationConfig, calibrate_in_sim
    from peghole.cell.calibrate_arm import sim_arm_drive

    cfg = SimCalibrationConfig(mount="to-hand", poses=PosePlanConfig(n_poses=20))
    rep, data, truth = calibrate_in_sim(cfg, np.random.default_rng(0), drive=sim_arm_drive("mujoco", 0))
    assert truth["translation_error_mm"] < 0.5 and truth["rotation_error_deg"] < 0.05
