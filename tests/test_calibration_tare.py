"""The depth tare (``calibration.tare``): a stereo camera's disparity offset measured on the
calibration board recovers the offset the hard world's D435 has, and takes it out exactly."""

import numpy as np
import pytest
from scipy.stats import trim_mean

from peghole import spatial
from peghole.calibration.intrinsics import target_pose
from peghole.calibration.render import render_target
from peghole.calibration.sim import SimCameraConfig
from peghole.calibration.tare import plane_depth, tare_from_board, tare_from_views, untare, view_offset_px
from peghole.calibration.targets import ChessboardTarget
from peghole.config import CameraConfig
from peghole.errors import CalibrationError
from peghole.sensors.artifacts import D435Artifacts, bias_offset_px, captured, disparity_offset
from peghole.sensors.camera import Intrinsics
from peghole.sensors.optics import RenderConfig


def test_untare_takes_a_disparity_offset_out_exactly():
    rng = np.random.default_rng(0)
    z = rng.uniform(0.3, 2.0, (40, 50))
    z[::7, ::5] = 0.0  # no return stays no return
    f, B, d0 = 337.0, 0.05, -0.0504
    biased = disparity_offset(z, f, B, d0)
    assert np.abs(biased - z).max() > 1e-3  # 3 mm at 1 m: visibly off at 2 m
    back = untare(biased, d0, f, B)
    np.testing.assert_allclose(back, z, rtol=0, atol=1e-12)
    assert untare(z, 0.0, f, B) is z


def test_plane_depth_of_a_board_square_to_the_camera():
    K = Intrinsics.from_fov(640, 480, 87.0)
    board = ChessboardTarget()
    w, h = board.size_m
    T = spatial.transform_from(p=[-w / 2, -h / 2, 0.45])  # the board's centre on the optical axis, 0.45 m out
    z = plane_depth(T, K, board.size_m)
    assert np.allclose(z[z > 0], 0.45)
    assert z[240, 320] == pytest.approx(0.45) and z[0, 0] == 0.0  # the corner of the image is off the board
    full = plane_depth(T, K)
    assert (full > 0).all()


def _board_views(n: int, bias: bool, seed: int):
    """n views of the board on the table: its image (the calibration camera), PnP on it, and the
    D435's depth frame of it with the hard world's artifacts."""
    rng = np.random.default_rng(seed)
    board = ChessboardTarget()
    cal = SimCameraConfig()
    Kc, dist = cal.intrinsics(), cal.dist()
    Kc_m = np.array([[Kc.fx, 0, Kc.cx], [0, Kc.fy, Kc.cy], [0, 0, 1.0]])
    cam = CameraConfig()
    Kd = Intrinsics.from_fov(cam.width, cam.height, cam.hfov_deg)
    art = D435Artifacts().resolved(True).model_copy(update={"depth_bias": bias})
    texture = board.texture(RenderConfig().texture_px_per_m)
    c = np.r_[0.5 * np.array(board.size_m), 0.0]
    depths, poses = [], []
    for _ in range(n):
        eye = np.r_[rng.uniform(-0.1, 0.1, 2), -rng.uniform(0.38, 0.55)]  # z into the board: the camera on its -z side
        T_board_cam = spatial.look_at(c + eye, c + np.r_[rng.uniform(-0.02, 0.02, 2), 0.0], up=[0.0, 1.0, 0.0])
        T_cam_board = spatial.invert(T_board_cam)
        det = board.detect(render_target(texture, T_cam_board, Kc, dist, RenderConfig(), rng))
        assert det is not None
        poses.append(target_pose(det, Kc_m, dist)[0])
        z = plane_depth(T_cam_board, Kd)
        cos = np.full(z.shape, 0.95)
        depths.append(captured(z, cos, Kd.fx, art, rng, lambda zz: cam.noisy(zz, cos, Kd.fx, rng)))
    return depths, poses, Kd, board, art


def test_tare_recovers_the_hard_worlds_depth_bias_on_the_board():
    depths, poses, K, board, art = _board_views(8, bias=True, seed=1)
    tare = tare_from_board(depths, poses, K, board.size_m, art.baseline_m)
    true = bias_offset_px(art.bias_at_1m_m, K.fx, art.baseline_m)  # -0.050 px: +0.75 mm at 0.5 m
    assert len(tare.per_view_px) == 8
    assert tare.offset_px == pytest.approx(true, abs=0.015)  # within 30 % of the bias (8 views; the cell uses 20)
    assert abs(tare.offset_px - true) < 4 * tare.spread_px + 0.004  # the stated std is honest
    assert tare.depth_offset_m(0.5, K.fx, art.baseline_m) == pytest.approx(
        0.003 * 0.25 * tare.offset_px / true, rel=0.02)
    # a unit without the bias measures about nothing
    depths0, poses0, *_ = _board_views(8, bias=False, seed=1)
    assert abs(tare_from_board(depths0, poses0, K, board.size_m, art.baseline_m).offset_px) < 0.015


def test_tare_refuses_too_few_views_with_depth():
    assert view_offset_px(np.zeros((48, 64)), np.full((48, 64), 0.5), 337.0, 0.05) is None
    with pytest.raises(CalibrationError, match="1 view"):
        tare_from_views([None, -0.05, None])


def test_the_cell_measures_its_tare_on_the_hand_eye_board_and_takes_it_out_of_its_frames():
    """The arm cycle's tare (``cell.cycle.measure_tare``) on the simulated hand-eye session, the
    hard world's D435 with its 3 mm-at-1-m bias (its temporal noise off: one frame's whole-frame
    offset, 0.4 mm at 0.6 m, would hide what the check looks at): the offset comes out near the
    unit's, and a capture of the table with it taken out reads the table's true depth."""
    from peghole.cad import load_workpiece
    from peghole.calibration.sim import NOMINAL_T_FLANGE_CAM
    from peghole.cell.cycle import believed_hand_eye, measure_tare, true_hand_eye
    from peghole.cell.cycle_arms import SimArm
    from peghole.cell.cycle_config import CycleJob

    job = CycleJob.model_validate({"scene": {"workpiece": "plate"}, "world": {"profile": "hard", "camera": {"temporal_noise": False}},
                                   "hand_eye": {"mode": "calibrate"}})
    rng = np.random.default_rng(4)
    T_true = true_hand_eye(NOMINAL_T_FLANGE_CAM, job.hand_eye, rng)
    _, _, session = believed_hand_eye(T_true, job.hand_eye, rng)
    arm = SimArm(job, load_workpiece("plate"), spatial.transform_from(p=[3.0, 0.0, -1.0]), np.random.default_rng(1),
                 np.random.default_rng(2))
    offset, info = measure_tare(arm, session, np.random.default_rng(5))
    assert info["true_offset_px"] == pytest.approx(-0.0504, abs=5e-4)
    assert info["views"] >= 15
    # within 30 %: PnP's distance follows the calibrated focal length (0.035 % off: 0.15 mm at 0.45 m)
    assert offset == pytest.approx(info["true_offset_px"], abs=0.015)
    assert info["depth_mm_at_0.5m"] == pytest.approx(0.75, abs=0.25)

    # the table seen from the arm's pose now, with and without the tare taken out, in disparity
    # (the offset's own space: in depth the stereo noise is skewed; a trimmed mean: the disparity is
    # quantised, and a median snaps to a step)
    disparity = {}
    for tare in (0.0, offset):
        arm.tare_px = tare
        view = arm.capture(arm.T_flange_cam_true)
        scene, K = arm._camera
        z_ideal = scene.render(arm.cell.true_flange_pose() @ arm.T_flange_cam_true, K)[0]
        ok = (view.depth > 0) & np.isfinite(z_ideal) & (z_ideal > 0)
        fB = K.fx * 0.05
        disparity[tare] = float(trim_mean(fB / view.depth[ok] - fB / z_ideal[ok], 0.1))
    assert disparity[0.0] == pytest.approx(info["true_offset_px"], abs=0.004)  # the unit's offset, as it is
    assert disparity[offset] == pytest.approx(info["true_offset_px"] - offset, abs=0.004)  # taken out


def test_tare_refuses_an_offset_no_unit_drifts_to():
    with pytest.raises(CalibrationError, match=r"\+0\.800 px"):
        tare_from_views([0.8, 0.8, 0.81])
    # the board measured at twice its size reads far nearer than its plane: refused, not applied
    z = np.full((48, 64), 0.25)
    d = view_offset_px(z, np.full((48, 64), 0.5), 337.0, 0.05)
    assert d == pytest.approx(16.85 * 2)
    with pytest.raises(CalibrationError, match="board's size"):
        tare_from_views([d] * 3)
