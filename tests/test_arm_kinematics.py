"""The arm's geometry calibrated with the hand-eye (``calibration.arm_kinematics``): on board images
taken by an arm whose joint zeros and links are off, it recovers the observable joint offsets, and
the camera it then poses is nearer the truth than the nominal arm's; the controller's model takes
the calibrated geometry exactly."""

import numpy as np
import pytest

from peghole import spatial
from peghole.calibration.arm_kinematics import calibrate_kinematics
from peghole.calibration.chain import _project
from peghole.calibration.handeye import solve_hand_eye
from peghole.calibration.poses import plan_poses
from peghole.calibration.sim import SimCalibrationConfig, nominal_mount, table_target_pose
from peghole.config import KinematicErrors
from peghole.errors import CalibrationError, RobotError
from peghole.robots.fr3 import FR3Model
from peghole.robots.kinematic_errors import ArmKinematics, chain_fk, chain_fk_many, perturbed_kinematics


def _arm(seed: int) -> ArmKinematics:
    return perturbed_kinematics(ArmKinematics.nominal(), np.random.default_rng(seed), KinematicErrors())


def test_the_controller_model_takes_a_calibrated_geometry_exactly():
    kin = perturbed_kinematics(ArmKinematics.nominal(), np.random.default_rng(3),
                               KinematicErrors(joint_offset_deg=0.5, link_offset_m=0.002))
    model, nominal = FR3Model(kinematics=kin), FR3Model()
    qs = np.random.default_rng(4).uniform(-1.5, 1.5, (6, 7))
    for q in qs:
        assert spatial.pose_error(model.fk(q, "flange"), chain_fk(kin, q))[0] < 1e-12
        assert spatial.pose_error(model.fk(q, "flange"), nominal.fk(q, "flange"))[0] > 5e-3  # visibly another arm
    np.testing.assert_allclose(chain_fk_many(kin, qs), np.array([chain_fk(kin, q) for q in qs]), atol=1e-15)
    with pytest.raises(RobotError, match="ArmKinematics"):
        FR3Model(kinematics=np.zeros(7))


def _session(kin: ArmKinematics, n: int, seed: int, px_noise: float = 0.03):
    """Board image points at n planned stations of the eye-in-hand camera on an arm ``kin``
    (readings q, images by the true chain, detector noise ``px_noise``); the hand-eye X, Y of the
    nominal arm from PnP poses; the true mount."""
    import cv2

    rng = np.random.default_rng(seed)
    cfg = SimCalibrationConfig()
    K = cfg.camera.intrinsics()
    Km = np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1.0]])
    d5 = np.zeros(5)
    Y_true = table_target_pose(cfg.target, cfg.target_xy_m, cfg.target_yaw_deg, cfg.table_z_m)
    X_true = nominal_mount("in-hand") @ spatial.transform_from_rotvec([0.002, -0.003, 0.001], [0.002, -0.001, 0.003])
    plan = plan_poses(FR3Model(), cfg.target, Y_true, K, "in-hand", nominal_mount("in-hand"),
                      cfg.poses.model_copy(update={"n_poses": n}), rng)
    P = cfg.target.object_points()
    T_true = spatial.invert(X_true) @ np.array([spatial.invert(T) for T in chain_fk_many(kin, plan.q)]) @ Y_true
    uv = [_project(T_true[i][None], P, np.zeros(len(P), int), Km, d5) + rng.normal(0, px_noise, (len(P), 2))
          for i in range(n)]
    B = []
    for u in uv:  # PnP per view, the hand-eye's input
        _, rv, tv = cv2.solvePnP(P, u, Km, d5, flags=cv2.SOLVEPNP_IPPE)
        B.append(spatial.transform_from_rotvec(rv.ravel(), tv.ravel()))
    G = chain_fk_many(ArmKinematics.nominal(), plan.q)  # what the nominal arm reports
    sol = solve_hand_eye(G, np.array(B), "in-hand", "shah")
    return plan.q, uv, [P] * n, Km, d5, sol, X_true


def test_calibrated_arm_recovers_its_joint_offsets_and_poses_the_camera_better():
    """Four drawn arms: the observable joint zeros within 0.004 deg, the pixel error down to the
    detector's noise, and the camera's pose at four held-out stations nearer the truth on every
    arm, by more than half on average (what stays is the unobservable part: joint 1, link 1)."""
    before, after = [], []
    for seed in (1, 2, 3, 4):
        kin = _arm(seed)
        q, uv, P, Km, d5, sol, X_true = _session(kin, 24, seed)
        n = 20  # the first 20 stations calibrate, the last 4 check
        fit = calibrate_kinematics(sol.X, sol.Y, q[:n], uv[:n], P[:n], Km, d5, joint_sigma_deg=0.03,
                                   link_sigma_m=0.00012)
        true_deg = np.degrees(kin.joint_ref)
        # joints 2-6 are seen by the board; joint 1 (a turn of the board about base z) and joint 7
        # (a turn of the camera about the flange axis, which X takes) are not and stay at the prior's 0
        assert np.abs(fit.joint_offset_deg[1:6] - true_deg[1:6]).max() < 0.004
        assert fit.sigma_joint_deg[1:6].max() < 0.01 and fit.sigma_joint_deg[[0, 6]].min() > 0.025
        assert fit.rms_px < 1.3 * 0.03 < fit.rms_px_nominal  # down to the detector's noise
        assert fit.px_sigma == pytest.approx(0.03, rel=0.25)

        def camera_error_mm(k, X):  # points 0.45 m in front of the camera at the check stations
            p = np.array([[0.0, 0.0, 0.45], [0.1, 0.08, 0.45]])
            e = [spatial.apply(chain_fk(k, qi) @ X, p) - spatial.apply(chain_fk(kin, qi) @ X_true, p) for qi in q[n:]]
            return float(np.sqrt(np.mean(np.sum(np.square(e), axis=-1)))) * 1e3

        before.append(camera_error_mm(ArmKinematics.nominal(), sol.X))
        after.append(camera_error_mm(fit.kinematics, fit.X))
    assert all(a < 0.9 * b for a, b in zip(after, before)), (before, after)
    assert np.mean(after) < 0.5 * np.mean(before), (before, after)


def test_arm_kinematics_refuses_what_it_cannot_fit():
    q, uv, P, Km, d5, sol, _ = _session(_arm(0), 10, 0)
    with pytest.raises(CalibrationError, match="at least 8"):
        calibrate_kinematics(sol.X, sol.Y, q[:5], uv[:5], P[:5], Km, d5, joint_sigma_deg=0.03, link_sigma_m=1e-4)
    with pytest.raises(CalibrationError, match="one row per station"):
        calibrate_kinematics(sol.X, sol.Y, q[:9], uv, P, Km, d5, joint_sigma_deg=0.03, link_sigma_m=1e-4)
    with pytest.raises(CalibrationError, match="prior"):
        calibrate_kinematics(sol.X, sol.Y, q, uv, P, Km, d5, joint_sigma_deg=0.0, link_sigma_m=1e-4)


def test_a_calibration_file_carries_the_arm_geometry_and_joint_readings(tmp_path):
    from peghole.calibration import io

    kin = _arm(5)
    path = io.save_calibration(tmp_path / "cal.yaml", intrinsics=None, dist=None, mount="in-hand", method="x",
                               X=np.eye(4), arm_kinematics=kin, arm_figures={"rms_px": 0.02})
    back = io.load_calibration(path).arm_kinematics
    np.testing.assert_allclose(back.joint_ref, kin.joint_ref, atol=1e-15)
    np.testing.assert_allclose(back.body_pos, kin.body_pos, atol=1e-15)
    assert io.load_calibration(io.save_calibration(tmp_path / "b.yaml", intrinsics=None, dist=None, mount="in-hand",
                                                   method="x", X=np.eye(4))).arm_kinematics is None
    # a file whose offsets no FR3 calibration gives is refused with the figure
    import yaml

    doc = yaml.safe_load(path.read_text())
    doc["arm_kinematics"]["joint_zero_offset_deg"][2] = 5.0
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(doc))
    with pytest.raises(CalibrationError, match="beyond any FR3"):
        io.load_calibration(tmp_path / "bad.yaml")
    # joint readings ride in the robot-pose YAML
    poses = {"a.png": np.eye(4), "b.png": np.eye(4)}
    q = {"a.png": np.full(7, 0.1), "b.png": np.full(7, -0.2)}
    f = io.save_robot_poses(tmp_path / "poses.yaml", poses, q)
    got = io.load_joint_readings(f)
    assert set(got) == set(q) and np.allclose(got["b.png"], -0.2)
    assert set(io.load_robot_poses(f)) == set(poses)  # the poses read as before
    with pytest.raises(CalibrationError, match="no joints_rad"):
        io.load_joint_readings(io.save_robot_poses(tmp_path / "nq.yaml", poses))


@pytest.mark.slow
def test_cli_calibrates_an_uncalibrated_arm_and_the_real_data_path_gives_the_same(tmp_path):
    """``peghole calibrate hand-eye --sim --arm mujoco --arm-errors --arm-kinematics``: the MuJoCo FR3
    with the hard world's joint zero and link errors; the calibrated arm explains the images down
    to the detector's noise and puts X nearer the true mount; the saved images, poses and joint
    readings through the real-data path give the same geometry; the file carries it."""
    import json

    from typer.testing import CliRunner

    from peghole.calibration import io
    from peghole.calibration.cli import calibrate_app

    runner = CliRunner()
    data = tmp_path / "session"
    r = runner.invoke(calibrate_app, ["hand-eye", "--sim", "--arm", "mujoco", "--arm-errors", "--arm-kinematics",
                                      "--poses", "16", "--seed", "1", "--save-images", str(data),
                                      "--out", str(tmp_path / "cal.yaml"), "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "r.json").read_text())
    k = doc["arm_kinematics"]
    assert k["rms_px"] < 1.3 * k["px_sigma"] and k["rms_px_nominal"] > 2 * k["rms_px"]
    assert k["translation_error_mm"] < doc["translation_error_mm"]  # X nearer the truth with the arm's geometry
    true, est = np.array(k["true_joint_offset_deg"]), np.array(k["joint_offset_deg"])
    sigma = np.array(k["sigma_joint_deg"])  # the posterior's own figure: the errors within 3 sigma of it
    assert (np.abs(est[1:6] - true[1:6]) < 3 * sigma[1:6]).all() and sigma[1:6].max() < 0.01
    cal = io.load_calibration(tmp_path / "cal.yaml")
    np.testing.assert_allclose(np.degrees(cal.arm_kinematics.joint_ref), est, atol=1e-3)
    r2 = runner.invoke(calibrate_app, ["hand-eye", "--images", str(data), "--robot-poses", str(data / "robot_poses.yaml"),
                                       "--arm-kinematics", "--json", str(tmp_path / "r2.json")])
    assert r2.exit_code == 0, r2.output
    k2 = json.loads((tmp_path / "r2.json").read_text())["arm_kinematics"]
    np.testing.assert_allclose(k2["joint_offset_deg"], est, atol=2e-4)
    # poses without joint readings: the error says what is missing
    io.save_robot_poses(tmp_path / "nq.yaml", io.load_robot_poses(data / "robot_poses.yaml"))
    r3 = runner.invoke(calibrate_app, ["hand-eye", "--images", str(data), "--robot-poses", str(tmp_path / "nq.yaml"),
                                       "--arm-kinematics"])
    assert r3.exit_code == 2 and "joints_rad" in r3.output


def test_a_cell_that_believes_a_calibrated_arm_moves_and_poses_its_camera_with_it():
    from peghole.cad import load_workpiece
    from peghole.calibration.sim import NOMINAL_T_FLANGE_CAM
    from peghole.cell.cycle_arms import SimArm
    from peghole.cell.cycle_config import CycleJob

    kin = _arm(6)
    arm = SimArm(CycleJob(scene={"workpiece": "plate"}), load_workpiece("plate"),
                 spatial.transform_from(p=[3.0, 0.0, -1.0]), np.random.default_rng(1), np.random.default_rng(2),
                 kinematics=kin)
    before = arm.capture(NOMINAL_T_FLANGE_CAM).T_base_cam
    arm.believe_kinematics(kin)
    q = arm.q
    view = arm.capture(NOMINAL_T_FLANGE_CAM)
    np.testing.assert_allclose(view.T_base_cam, chain_fk(kin, q) @ NOMINAL_T_FLANGE_CAM, atol=1e-9)
    # the believed camera is now where the arm really holds it (the simulated arm is this arm)
    T_true = arm.cell.true_flange_pose() @ NOMINAL_T_FLANGE_CAM
    assert spatial.pose_error(view.T_base_cam, T_true)[0] < 1e-5 < spatial.pose_error(before, T_true)[0]
    assert arm.controller_model(np.eye(4)).geometry is kin and arm.model_free.geometry is kin


def test_what_the_board_cannot_see_is_one_motion_of_the_base():
    from peghole.robots.kinematic_errors import unseen_base_motion

    true = _arm(7)
    believed = ArmKinematics(true.body_pos.copy(), true.body_quat.copy(), true.joint_ref.copy())
    believed.body_pos[0], believed.joint_ref[0] = ArmKinematics.nominal().body_pos[0], 0.0  # link 1, joint 1 unseen
    G = unseen_base_motion(true, believed)
    assert spatial.pose_error(G, np.eye(4))[0] > 1e-5  # a real motion
    for q in np.random.default_rng(8).uniform(-1.5, 1.5, (5, 7)):
        assert spatial.pose_error(chain_fk(true, q), G @ chain_fk(believed, q))[0] < 1e-12
