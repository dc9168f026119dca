"""The close look (issue #16): a part found on the wide scan of a +-25 cm work area is scanned
again, centred on where it was found, from the distance that resolves its smallest hole, looking
along the holes; its holes are measured there. Nominal world, perception alone."""

from __future__ import annotations

import numpy as np
import pytest

from peghole import spatial
from peghole.cad import load_workpiece
from peghole.cad.resting import on_face
from peghole.config import CameraConfig, LocalizeJob, PoseError, ScanPlanConfig
from peghole.perception.close_look import MAX_LOOK_TILT_DEG, close_distance, close_plan, look_direction
from peghole.perception.scan_plan import plan_scan
from peghole.sim.randomize import resting_pose


def test_the_close_look_stands_where_the_smallest_hole_spans_its_pixels():
    """zoo:bracket:0's Ø8.3 mm hole: 5 px of radius at 4.15 mm x 337 px / 5 = 0.28 m; the panel's
    400 mm must fit the image's height instead (0.31 m)."""
    cam, scan = CameraConfig(), ScanPlanConfig()
    focal = 0.5 * cam.width / np.tan(np.radians(0.5 * cam.hfov_deg))
    bracket = load_workpiece("zoo:bracket:0")
    r = 0.5 * min(h.diameter for h in bracket.holes)
    assert close_distance(bracket, cam, scan) == pytest.approx(r * focal / 5.0, rel=1e-9)
    assert 0.27 < close_distance(bracket, cam, scan) < 0.29
    assert close_distance(bracket, cam, scan.model_copy(update={"close_look_radius_px": 1.0})) > 1.0
    assert close_distance(bracket, cam, scan.model_copy(update={"close_look_radius_px": 50.0})) == 0.25  # the floor
    assert close_distance(load_workpiece("panel"), cam, scan) > 0.3


def _on(wp, face_name: str) -> np.ndarray:
    """T_base_part of ``wp`` lying on ``face_name`` at (0.5, 0.1), 0.3 rad of yaw."""
    from peghole.cad.resting import own_rest

    return resting_pose(wp, np.array([0.5, 0.1]), 0.3, 0.0, own_rest(on_face(wp, face_name)))


def test_holes_facing_up_keep_the_configured_plan_and_sideways_holes_are_looked_at_from_the_side():
    wp, scan = load_workpiece("zoo:bracket:0"), ScanPlanConfig(distance_m=0.28, arc_deg=40.0)
    T_up = _on(wp, "-z")  # on its base: the holes face up
    assert np.allclose(look_direction(wp, T_up), [0, 0, 1], atol=1e-9)
    for a, b in zip(close_plan(wp, T_up, scan), plan_scan(T_up, wp.mesh.bounds.mean(0), scan)):
        assert np.array_equal(a, b)
    T_side = _on(wp, "+y")  # on the wall's back: the holes' axes lie horizontal
    d = look_direction(wp, T_side)
    assert abs(d[2]) < 0.05
    plan = close_plan(wp, T_side, scan)
    mid = plan[len(plan) // 2 - 1: len(plan) // 2 + 1]
    centre = spatial.apply(T_side, wp.mesh.bounds.mean(0)[None])[0]
    for T in mid:  # the middle of the arc: 50 deg from vertical, towards the holes, looking at the part
        to_cam = (T[:3, 3] - centre) / np.linalg.norm(T[:3, 3] - centre)
        assert np.degrees(np.arccos(to_cam[2])) == pytest.approx(MAX_LOOK_TILT_DEG, abs=8.0)
        assert to_cam[:2] @ d[:2] > 0.6
        assert np.degrees(spatial.angle_between(T[:3, 2], -to_cam)) < 1.0


def _trial(seed: int, close_look: str):
    from peghole.cell.localize_job import localize_trial

    job = LocalizeJob()
    job.camera_pose.hand_eye = PoseError()  # perception alone, as benchmarks/perception.py
    job.scene.placement, job.scene.faces, job.scene.workpiece = "anywhere", "any_stable", "zoo:bracket:0"
    job.seed = seed
    job.scene.max_offset_m, job.scene.distractors = 0.25, seed % 5
    job.scan.close_look = close_look
    return localize_trial(job).report


@pytest.mark.slow
def test_a_bracket_on_its_back_has_its_sideways_holes_measured_up_close():
    """Seed 1001: the bracket on its wall's back, the holes' axes horizontal, 1 distractor. The
    wide scan sees the holes edge-on (both the CAD transfer: 1.66 / 0.79 mm measured); the close
    look, 50 deg from vertical along them at 0.28 m, measures both rims (0.14 / 0.38 mm at c9f5a92)."""
    off = _trial(1001, "off")
    assert off["close_look"]["reason"] == "close look off"
    assert [h["source"] for h in off["holes"]] == ["cad", "cad"]
    on = _trial(1001, "auto")
    assert on["close_look"]["taken"] and on["close_look"]["moved_mm"] < 3.0, on["close_look"]
    assert on["registration"]["pose_found"] and not on["registration"]["ambiguous"]
    assert [h["source"] for h in on["holes"]] == ["rim", "rim"]
    assert max(h["error_mm"] for h in on["holes"]) < 0.6, [h["error_mm"] for h in on["holes"]]
    assert np.mean([h["error_mm"] for h in on["holes"]]) < np.mean([h["error_mm"] for h in off["holes"]]) - 0.3


@pytest.mark.slow
def test_a_close_look_that_slides_keeps_the_wide_pose_and_measures_the_holes_up_close():
    """The panel on its -y edge (benchmark seed 1071, ``benchmarks/perception.py --placement
    anywhere --faces any_stable --distractors 4``): up close its length is poorly constrained and
    the close registration slides 4.6 mm, beyond ``close_look_max_move_m``. The wide scan's pose
    is kept and the holes are measured on the close views: 0.61 / 0.61 / 0.52 mm, where the wide
    scan alone left h1 2.12 mm off (the CAD transfer)."""
    from peghole.cell.localize_job import localize_trial

    job = LocalizeJob(seed=1071)
    job.camera_pose.hand_eye = PoseError()
    job.scene.workpiece, job.scene.placement, job.scene.faces = "panel", "anywhere", "any_stable"
    job.scene.max_offset_m, job.scene.distractors = 0.25, 1071 % 5
    rep = localize_trial(job).report
    close = rep["close_look"]
    assert close["taken"], close
    if close["moved_mm"] > job.scan.close_look_max_move_m * 1e3:  # it slid (Open3D's sums pick the basin)
        assert close["pose_kept"] == "wide" and "close_look_holes" in rep["registration"]["winner"], close
    errors = [h["error_mm"] for h in rep["holes"]]
    assert max(errors) < 1.2, errors
