"""Targets and the renderer: OpenCV's detectors must find the features in rendered images, at the
projections of the true points, in the target frame's order whatever the board's orientation."""

import numpy as np
import pytest

from peghole import spatial
from peghole.calibration.render import project_target, render_target
from peghole.calibration.targets import CharucoTarget, ChessboardTarget, CircleGridTarget, make_target
from peghole.errors import CalibrationError
from peghole.sensors.camera import Intrinsics
from peghole.sensors.optics import RenderConfig, distort_normalized, undistort_normalized

K = Intrinsics(640, 480, 600.0, 602.0, 318.0, 243.0)
DIST = np.array([-0.12, 0.09, 0.001, -0.0005, -0.02])
TARGETS = [ChessboardTarget(), CharucoTarget(),
           CircleGridTarget(pitch_m=0.02, dot_diameter_m=0.01, origin_dot_diameter_m=0.02)]


def _view(target, roll, tilt_axis, distance=0.42):
    """T_cam_target of a camera looking at the target centre from ``distance``, tilted ~20°."""
    c = np.r_[0.5 * np.array(target.size_m), 0.0]
    eye = c + distance * np.array([0.35 * np.cos(tilt_axis), 0.35 * np.sin(tilt_axis), -1.0]) / np.sqrt(1.1225)
    T_target_cam = spatial.look_at(eye, c, up=[0, -1, 0]) @ spatial.transform_from(spatial.rotvec_to_matrix([0, 0, roll]))
    return spatial.invert(T_target_cam)


def test_lens_model_inverts():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.6, 0.6, (1000, 2))
    assert np.abs(undistort_normalized(distort_normalized(xy, DIST), DIST) - xy).max() < 1e-12


@pytest.mark.parametrize("target", TARGETS, ids=lambda t: t.kind)
@pytest.mark.parametrize("roll", [0.0, 2.0, np.pi])
def test_detector_finds_features_at_their_true_projection(target, roll):
    rng = np.random.default_rng(1)
    T_cam_target = _view(target, roll, tilt_axis=1.0 + roll)
    img = render_target(target.texture(6000.0), T_cam_target, K, DIST, RenderConfig(), rng)
    assert img.dtype == np.uint8 and img.shape == (480, 640)
    det = target.detect(img)
    assert det is not None
    assert len(det) == len(target.object_points()) or target.kind == "charuco" and len(det) >= 30
    truth = project_target(det.object_points, T_cam_target, K, DIST)
    err = np.linalg.norm(det.image_points - truth, axis=1)
    # sub-pixel and in the right order: a mislabelled board is off by tens of pixels
    assert err.max() < 0.25 and err.mean() < 0.08


def test_board_seen_from_behind_is_blank_and_not_found():
    rng = np.random.default_rng(2)
    target = ChessboardTarget()
    T = _view(target, 0.0, 0.5)
    flip = spatial.transform_from(spatial.rotvec_to_matrix([np.pi, 0, 0]), [0, target.size_m[1], 0])
    img = render_target(target.texture(4000.0), T @ flip, K, None, RenderConfig(), rng)
    assert target.detect(img) is None
    assert (img < 50).mean() < 1e-3  # white paper and background only: no black print


def test_lighting_noise_and_blur_change_the_image_not_the_detection():
    rng = np.random.default_rng(3)
    target = ChessboardTarget()
    T = _view(target, 0.4, 2.0)
    harsh = RenderConfig(noise_sigma_gray=6.0, blur_sigma_px=1.2, light_gradient=0.6, vignetting=0.5)
    img = render_target(target.texture(6000.0), T, K, DIST, harsh, rng)
    det = target.detect(img)
    err = np.linalg.norm(det.image_points - project_target(det.object_points, T, K, DIST), axis=1)
    assert err.max() < 0.4


@pytest.mark.parametrize("roll", [0.0, np.pi])
def test_symmetric_chessboard_is_found_with_its_180_degree_ambiguity(roll):
    """An 8x6 board looks the same turned by 180°: the detection is one of the two labelings, and
    its symmetry F maps it onto the other (the hand-eye pipeline picks per view from the robot)."""
    target = ChessboardTarget(cols=8, rows=6)
    assert target.symmetric and not ChessboardTarget().symmetric
    T = _view(target, roll, tilt_axis=1.0)
    img = render_target(target.texture(6000.0), T, K, DIST, RenderConfig(), np.random.default_rng(2))
    det = target.detect(img)
    assert det is not None and det.symmetry is not None
    F = det.symmetry
    assert np.allclose(F @ F, np.eye(4))
    P = det.object_points
    assert np.allclose(spatial.apply(F, P), P[::-1])  # corner (c, r) -> (cols-1-c, rows-1-r)
    truth = project_target(P, T, K, DIST)
    err = [np.linalg.norm(d.image_points - truth, axis=1).max() for d in (det, det.flipped())]
    assert min(err) < 0.2 and max(err) > 50  # one labeling is the true one, the other is turned


def test_target_specs_refuse_ambiguous_boards():
    with pytest.raises(ValueError, match="smaller than square_m"):
        CharucoTarget(square_m=0.02, marker_m=0.03)
    with pytest.raises(CalibrationError, match="unknown target kind"):
        make_target("hexagons")
    with pytest.raises(CalibrationError, match="8-bit"):
        ChessboardTarget().detect(np.zeros((48, 64), np.float32))
