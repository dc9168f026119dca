"""Scan and perception settings derived from the part (peghole.perception.part_settings)."""

import pytest

from peghole.cad import builtin, zoo
from peghole.config import CameraConfig, LocalizeJob, PerceptionConfig, ScanPlanConfig, SceneConfig
from peghole.perception.part_settings import derive


def _derive(wp, scan=None, perception=None, scene=None):
    return derive(wp, CameraConfig(), scene or SceneConfig(), scan or ScanPlanConfig(), perception or PerceptionConfig())


def test_the_panel_keeps_the_defaults_it_was_tuned_on():
    scan, pc, ps = _derive(builtin.panel())
    assert scan == ScanPlanConfig() and pc == PerceptionConfig()
    assert ps.voxel_m == pytest.approx(0.004)


def test_a_small_insert_gets_the_close_fine_scan():
    """A ~40 mm insert: the settings that had to be found by hand (0.30 m, 40 deg, ~1.5 mm voxel,
    ~60 points, 4/2 mm ICP, a 4 mm rim annulus), derived."""
    wp = zoo.part("insert", 3)  # 36 x 36 x 15 mm
    scan, pc, ps = _derive(wp)
    assert scan.distance_m == pytest.approx(0.30) and scan.arc_deg == pytest.approx(40.0)
    assert 0.0015 <= pc.preprocess.voxel_m <= 0.0018
    assert 30 <= pc.preprocess.min_points <= 80
    assert pc.reconstruct.icp_max_corr_m == pytest.approx((0.004, 0.002))
    assert pc.localize.holes.annulus_m == pytest.approx(0.004)
    assert 0.003 <= pc.localize.global_voxel_m <= 0.0035
    # the views' pixels are finer than the voxel at that distance
    fx = 0.5 * 640 / 0.9490
    assert pc.preprocess.voxel_m > 1.2 * scan.distance_m / fx


def test_sizes_between_follow_the_part():
    d = [_derive(zoo.part(f, 0))[0].distance_m for f in ("insert", "block", "plate", "panel")]
    assert d == sorted(d) and d[0] == pytest.approx(0.30) and d[-1] == pytest.approx(0.50)


def test_the_users_values_win():
    wp = zoo.part("insert", 3)
    scan, pc, _ = _derive(wp, scan=ScanPlanConfig(distance_m=0.42),
                          perception=PerceptionConfig.model_validate({"preprocess": {"voxel_m": 0.003}}))
    assert scan.distance_m == 0.42 and scan.arc_deg == pytest.approx(40.0)
    assert pc.preprocess.voxel_m == 0.003 and pc.preprocess.min_points < 200


def test_a_wide_placement_range_moves_the_camera_back():
    wp = zoo.part("insert", 3)
    near = _derive(wp, scene=SceneConfig(max_offset_m=0.05))[0].distance_m
    far = _derive(wp, scene=SceneConfig(max_offset_m=0.30))[0].distance_m
    assert near == pytest.approx(0.30) and far > 0.45


def test_localize_cell_reports_the_effective_settings():
    """The localize cell runs the derived settings and its report's config shows them."""
    from peghole.cell.localize_job import localize_trial

    run = localize_trial(LocalizeJob.model_validate({"seed": 0, "scene": {"workpiece": "zoo:insert:0"}}))
    r = run.report
    assert r["config"]["scan"]["distance_m"] == pytest.approx(0.30)
    assert len(r["views_used"]) == 8 and r["registration"]["fitness"] > 0.9
    assert all(h["localized"] and h["error_mm"] < 2.5 for h in r["holes"])
