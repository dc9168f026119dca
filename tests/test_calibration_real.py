"""Real data: ROS-Industrial's eye-in-hand set "test_set_10x10" (15 wrist-camera photos of a 10x10
modified circle grid + robot poses). Found through $PEGHOLE_REAL_DATA or <repo>/../shared/data/real.

What it settles: the circle grid is found with its origin dot in every photo, the intrinsics fit to
a fraction of a pixel, every hand–eye method gives a chain that agrees with per-image PnP within the
upstream acceptance (< 2 cm, < 3°), and the dot pitch is 25.4 mm (the config), not the 20 mm printed
on the target: at 20 mm the hand–eye loop does not close (E six times larger) and the robot's own
translations put the pitch at ≈ 24.8 mm.
"""

import os
from pathlib import Path

import numpy as np
import pytest

from peghole import spatial
from peghole.calibration import handeye as he
from peghole.calibration import io
from peghole.calibration.pipeline import check_target_scale, hand_eye_at_pitches, pnp_agreement


def real_data_root() -> Path | None:
    env = os.environ.get("PEGHOLE_REAL_DATA")
    candidates = [Path(env)] if env else []
    candidates.append(Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real")
    for c in candidates:
        if (c / "rct_handeye_10x10" / "cal_data.yaml").is_file():
            return c
    return None


ROOT = real_data_root()
if ROOT is None and os.environ.get("CI"):  # CI always has shared/ beside the clone: never skip there
    raise RuntimeError("real data not found at <repo>/../shared/data/real; set PEGHOLE_REAL_DATA")
pytestmark = pytest.mark.skipif(ROOT is None, reason="real data not found (set PEGHOLE_REAL_DATA)")


@pytest.fixture(scope="module")
def rct():
    imgs, poses, target = io.load_rct(ROOT / "rct_handeye_10x10")
    return imgs, poses, target


@pytest.fixture(scope="module")
def reports(rct):
    imgs, poses, target = rct
    return hand_eye_at_pitches(imgs, poses, target, (0.0254, 0.020), (640, 480))


def test_rct_set_loads_with_its_target(rct):
    imgs, poses, target = rct
    assert len(imgs) == 15 and set(imgs) == set(poses)
    assert (target.cols, target.rows, target.pitch_m) == (10, 10, 0.0254)


@pytest.mark.slow
def test_circle_grid_found_with_its_origin_dot_in_every_photo(rct, reports):
    imgs, _, target = rct
    rep = reports[0.0254]
    assert rep.dropped == {} and len(rep.names) == 15
    for n in rep.names:
        T = rep.T_cam_target[rep.names.index(n)]
        assert T[:3, 2] @ T[:3, 3] > 0  # the board's face towards the camera, z into it
        assert 0.6 < np.linalg.norm(T[:3, 3]) < 1.1
    # one labeling for all photos: the target's pose in the base frame agrees to a few cm / degrees
    Y = np.array([A @ rep.result.X @ B for A, B in zip(rep.T_base_flange, rep.T_cam_target)])
    spread = max(spatial.pose_error(Y[0], Yi)[0] for Yi in Y)
    assert spread < 0.04


@pytest.mark.slow
def test_intrinsics_fit_below_half_a_pixel(reports):
    intr = reports[0.0254].intrinsics
    assert intr.rms_px < 0.5  # measured 0.23 px (upstream accepts < 1.5 px)
    assert max(intr.view_rms_px.values()) < 0.6
    assert intr.rejected == {}
    assert 530 < intr.intrinsics.fx < 560 and 530 < intr.intrinsics.fy < 560  # the Kinect's ~550 px


@pytest.mark.slow
def test_every_method_agrees_with_pnp_within_upstream_acceptance(reports):
    rep = reports[0.0254]
    for m, r in rep.methods.items():
        chain = he.chain_target_poses(r.filtered.X, r.filtered.Y, rep.T_base_flange, "in-hand")
        d = np.array([spatial.pose_error(a, b) for a, b in zip(chain, rep.T_cam_target)])
        assert d[:, 0].mean() < 0.02 and np.degrees(d[:, 1].mean()) < 3.0, m  # upstream: 2 cm, 3°
        if m != "andreff":  # the linear simultaneous solution is the loose one here (E ≈ 21 mm)
            assert d[:, 0].mean() < 0.010 and np.degrees(d[:, 1].mean()) < 1.5, m
            assert r.E_filtered_m < 0.009, m
    # the default (every closed form refined on the image, the lowest chain RMS) minimizes the
    # pixels, not the agreement with PnP's poorly measured depth: upstream's acceptance, and a
    # chain RMS below every closed form's
    t, r, _ = pnp_agreement(rep)
    assert rep.method.endswith("+refined")
    assert t < 0.02 and np.degrees(r) < 1.5  # measured 15.2 mm, upstream accepts < 20 mm / 3°
    for m, s in rep.methods.items():
        px = he.chain_reprojection(s.solution.X, s.solution.Y, rep.T_base_flange,
                                   [rep.detections[n].image_points for n in rep.names],
                                   [rep.detections[n].object_points for n in rep.names], rep.K, rep.dist, "in-hand")
        assert np.sqrt((px ** 2).mean()) > rep.refined[m].rms, m


@pytest.mark.slow
def test_pitch_is_25_4_mm_not_20_mm(reports):
    E_254 = {m: r.E_m for m, r in reports[0.0254].methods.items()}
    E_20 = {m: r.E_m for m, r in reports[0.020].methods.items()}
    for m in E_254:
        assert E_20[m] > 2.5 * E_254[m], m  # 20 mm: the loop fails to close by ~5 cm
    # the robot's translations fix the metric scale: the fitted pitch is the same from both starts
    s_254 = check_target_scale(reports[0.0254])
    s_20 = check_target_scale(reports[0.020])
    pitch_254, pitch_20 = 25.4 * s_254.scale, 20.0 * s_20.scale
    assert pitch_254 == pytest.approx(pitch_20, abs=0.05)
    assert abs(pitch_254 - 25.4) < 1.0 and abs(pitch_254 - 20.0) > 4.0
    assert s_254.rms_px < 1.5  # chain reprojection RMS with the fitted scale


@pytest.mark.slow
def test_upstream_acceptance_and_the_bundle_adjustment_declined(reports):
    """industrial_calibration's own acceptance of this set (test/extrinsic_hand_eye.cpp):
    √(ceres cost / residuals) < 1.5 px (cost ½ Σ r²), camera-to-target vs per-image PnP < 2 cm
    and < 3° mean. The default passes it (measured 0.94 px upstream's way, 1.32 px per coordinate;
    15.2 mm, 1.36°). The bundle adjustment's estimate of the robot's noise passes 2 mm per axis
    (3.8 mm / 0.21° where it stops; 12.8 mm / 0.66° converged) — a systematic error, not noise —
    and it is not kept; at a 20 mm pitch the chain misses PnP by 145 mm and fails upstream's
    bounds (6.2 px)."""
    from peghole.calibration.pipeline import upstream_acceptance

    rep = reports[0.0254]
    acc = upstream_acceptance(rep)
    assert acc["passes"] and acc["passes_per_coordinate"], acc
    assert acc["upstream_rms_px"] < 1.2 and acc["pnp_position_mm"] < 18.0 and acc["pnp_orientation_deg"] < 2.0, acc
    assert rep.bundle is not None and rep.bundle_note and rep.bundle.robot_sigma[0] > 2e-3
    assert "+BA" not in rep.method and "systematic" in rep.bundle_note
    at20 = upstream_acceptance(reports[0.020])
    assert at20["pnp_position_mm"] > 2 * acc["pnp_position_mm"] and not at20["passes"], at20
