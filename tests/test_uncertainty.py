"""The stated position uncertainty of a hole (perception.uncertainty): the camera-pose term from
the views' geometry, the sum in quadrature; fast, no scan."""

from __future__ import annotations

import numpy as np
import pytest

from peghole import spatial
from peghole.cad.workpiece import Hole
from peghole.config import HoleMeasureConfig
from peghole.perception.holes import HoleEstimate
from peghole.perception.uncertainty import pose_sigma_at, state_uncertainty


def _cam_above(x: float, d: float) -> np.ndarray:
    """A camera at (x, 0, d) looking straight down (z_cam = -z_base)."""
    return spatial.transform_from(spatial.rotvec_to_matrix([np.pi, 0.0, 0.0]), [x, 0.0, d])


def test_pose_term_of_one_view_is_translation_and_lever_arm():
    """One view 0.5 m above the hole, 1 mm / 0.3°: per axis sqrt((t² 3 + θ² 2 d²) / 9) — a random
    direction's translation puts a third of t² on each axis, the rotation moves the hole by θ d
    in the two directions across the line of sight (θ d = 2.618 mm): sqrt((3 · 1² + 2 · 2.618²) / 9) mm =
    1.36 mm."""
    cfg = HoleMeasureConfig(pose_sigma_m=0.001, pose_sigma_deg=0.3)
    s = pose_sigma_at(np.zeros(3), [_cam_above(0.0, 0.5)], cfg)
    expect = np.sqrt((1e-6 * 3 + np.radians(0.3) ** 2 * 2 * 0.25) / 9)
    assert s == pytest.approx(expect, rel=1e-9) and s == pytest.approx(0.001363, abs=1e-6)
    # views turned about the line of sight average a translation error in the camera frame out
    turned = [T @ spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, a])) for T in [_cam_above(0.0, 0.5)]
              for a in (0.0, np.pi / 2, np.pi, 1.5 * np.pi)]
    no_rot = HoleMeasureConfig(pose_sigma_m=0.001, pose_sigma_deg=0.0)
    assert pose_sigma_at(np.zeros(3), turned, no_rot) == pytest.approx(0.001 / 3, rel=1e-6)  # tr(MᵀM) = 1
    assert pose_sigma_at(np.zeros(3), [_cam_above(0.0, 0.5)], no_rot) == pytest.approx(0.001 / np.sqrt(3))


def test_state_uncertainty_adds_the_sources_in_quadrature():
    """A rim estimate of sigma 0.3 mm, a registration of 1.6 mm RMS at fitness 0.96 (0.32 mm), the
    pose term of one view (1.36 mm): sqrt(0.09 + 0.1024 + 1.857) = 1.43 mm; a shaped hole's yaw
    sigma gains the poses' 0.3°; an estimate not localized stays NaN."""
    cfg = HoleMeasureConfig(pose_sigma_m=0.001, pose_sigma_deg=0.3)
    h = Hole("h1", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.01, 0.01)
    sq = Hole.prismatic("s1", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], (0.01, 0.01), 0.01)
    est = [HoleEstimate("h1", h, "rim", 0.9, 4, 1e-4, sigma_m=0.0003),
           HoleEstimate("s1", sq, "rim", 0.9, 4, 1e-4, sigma_m=0.0003, yaw_sigma_deg=0.4),
           HoleEstimate("h2", h, "not_covered", 0.0, 0, float("nan"))]
    out = state_uncertainty(est, 0.0016, [_cam_above(0.0, 0.5)], cfg, registration_fitness=0.96)
    pose = pose_sigma_at(np.zeros(3), [_cam_above(0.0, 0.5)], cfg)
    assert out[0].sigma_m == pytest.approx(np.sqrt(0.0003**2 + (0.0016 * 0.2) ** 2 + pose**2))
    assert out[0].sigma_m == pytest.approx(0.001432, abs=1e-6)
    assert out[1].yaw_sigma_deg == pytest.approx(0.5)
    assert np.isnan(out[2].sigma_m)
