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


def test_a_thin_plate_keeps_its_top_above_the_table_removal():
    """zoo:plate:5, 3.6 mm thick, scanned at 0.50 m: the table went with everything up to 7.75 mm
    above it; now 60 % of its height, over 6 averaged frames (4 sigma of the table's noise, 5 mm
    for one frame, drops by √6 to 2.04 mm)."""
    scan, pc, ps = _derive(zoo.part("plate", 5))
    pp = pc.preprocess
    assert ps.height_m == pytest.approx(0.0036, abs=1e-6) and scan.distance_m == pytest.approx(0.50)
    assert scan.frames_per_view == 6 and pp.table_noise_per_m2 == pytest.approx(0.015 / 6**0.5)
    assert pp.table_threshold_m + pp.table_noise_per_m2 * 0.25 == pytest.approx(0.6 * 0.0036)
    mid = _derive(zoo.part("plate", 2))  # 5.5 mm at 0.43 m: 4 sigma of one frame is 3.7 mm > 3.3: two frames
    total = mid[1].preprocess.table_threshold_m + mid[1].preprocess.table_noise_per_m2 * mid[2].distance_m ** 2
    assert mid[0].frames_per_view == 2 and total == pytest.approx(0.6 * 0.0055)
    tall = _derive(zoo.part("block", 3))[1].preprocess  # stands clear of the table: the defaults
    assert (tall.table_threshold_m, tall.table_noise_per_m2) == (0.004, 0.015)
    mine = _derive(zoo.part("plate", 5), scan=ScanPlanConfig(frames_per_view=2))  # the user's count wins, and
    pp = mine[1].preprocess  # the threshold keeps 4 sigma of two frames' noise: above 60 % of the height
    assert mine[0].frames_per_view == 2 and pp.table_noise_per_m2 == pytest.approx(0.015 / 2**0.5)
    assert pp.table_threshold_m + pp.table_noise_per_m2 * 0.25 == pytest.approx(4 / 3 * 0.015 * 0.25 / 2**0.5)


@pytest.mark.slow
def test_thin_plates_localize_on_averaged_frames():
    """Both 3.6 mm plates of the zoo's first ten (seeds 5 and 8: "only 0 of 8 views show the part"
    before) and the 6.3 mm one (seed 6, which a 3-sigma threshold lost), perception alone, every
    hole within 1 mm."""
    from peghole.cell.localize_job import localize_trial

    for seed in (5, 6, 8):
        job = LocalizeJob.model_validate({"seed": seed, "scene": {"workpiece": f"zoo:plate:{seed}"},
                                          "camera_pose": {"hand_eye": {"translation_m": 0.0, "rotation_deg": 0.0}}})
        holes = localize_trial(job).report["holes"]
        assert all(h["localized"] and h["error_mm"] < 1.0 for h in holes), (seed, holes)
