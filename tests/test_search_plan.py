"""The search region and budget from the estimate's stated uncertainty (control.search_plan):
the arithmetic, the clamp to the hole's own face, the refusal — fast, no simulation."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from peghole.cad import load_workpiece
from peghole.cad.workpiece import Hole
from peghole.control.insert_plan import plan_insertion
from peghole.control.search_plan import face_radius_m, search_region, spiral_path_m, yaw_sweep
from peghole.control.skill_config import SearchConfig, SkillConfig
from peghole.errors import InsertionRefused


def test_region_radius_path_and_budget_follow_the_stated_sigma():
    """k = 3: sigma 3.2 mm -> a 9.6 mm spiral; its path is the Archimedean arc length (~ pi R^2 /
    pitch: 289.5 mm against 289.5 for R = 9.6 mm at 1 mm, within 0.1 %), the budget 1.2 L / v + 4 s
    = 21.4 s at the scaled search's 20 mm/s; sigma 1 mm (3 mm < the configured 7.5 mm) leaves the
    configured search."""
    sc = SearchConfig()
    assert search_region(sc, 0.001, 0.001) is None
    r = search_region(sc, 0.0032, 0.001)
    assert r.radius_m == pytest.approx(0.0096) and not r.clamped
    assert r.path_m == pytest.approx(np.pi * 0.0096**2 / 0.001, rel=2e-3)
    assert r.speed_m_s == 0.02 and r.budget_s == pytest.approx(1.2 * r.path_m / 0.02 + 4.0)
    assert 21.0 < r.budget_s < 22.0
    # numerically: the path of the pattern itself (sampled) is the formula's
    from peghole.control.search import SpiralParams, spiral

    p = SpiralParams(pitch_m=0.001, speed_m_s=0.03, max_radius_m=0.0096)
    xy = spiral(np.linspace(0.0, p.duration_s(), 20001), p)
    assert np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)) == pytest.approx(r.path_m, rel=1e-3)
    assert spiral_path_m(0.0096, 0.0005) == pytest.approx(2 * r.path_m, rel=2e-3)  # half the pitch, twice the path
    assert search_region(sc.model_copy(update={"sigma_k": None}), 0.0032, 0.001) is None  # scaling off


def test_region_is_clamped_to_the_neighbourhood_and_refused_beyond_the_budget():
    sc = SearchConfig()
    r = search_region(sc, 0.005, 0.001, neighbourhood_m=0.010)
    assert r.radius_m == pytest.approx(0.010) and r.clamped and r.wanted_m == pytest.approx(0.015)
    assert search_region(sc, 0.005, 0.001, neighbourhood_m=0.004).radius_m == pytest.approx(0.0075)  # never below
    with pytest.raises(InsertionRefused, match=r"stated uncertainty 9\.0 mm needs a 141 s search .* max 90 s"):
        search_region(sc, 0.009, 0.001, hole="h1")
    # a longer maximum lets it through; a finer pitch (a sharp peg) needs more
    assert search_region(sc.model_copy(update={"max_search_s": 150.0}), 0.009, 0.001).budget_s == pytest.approx(141, abs=1)
    with pytest.raises(InsertionRefused, match="needs a"):
        search_region(sc, 0.005, 0.0003)
    with pytest.raises(InsertionRefused, match="negative"):
        search_region(sc, -0.001, 0.001)


def test_yaw_sweep_scales_the_amplitude_at_the_same_peak_rate():
    """±3° at 2 Hz (the default) with a stated yaw sigma of 4° -> ±12° at 0.5 Hz (the settings that
    inserted a 10° yaw error at 0 mm, docs 'Square and rectangular holes'); capped at 45° for a square."""
    assert yaw_sweep(3.0, 2.0, 4.0, 3.0, 4) == pytest.approx((12.0, 0.5))
    assert yaw_sweep(3.0, 2.0, 0.5, 3.0, 4) == (3.0, 2.0)
    assert yaw_sweep(3.0, 2.0, 30.0, 3.0, 4)[0] == 45.0
    assert yaw_sweep(3.0, 2.0, 4.0, 3.0, 0) == (3.0, 2.0)  # round: no rotation search


def test_face_radius_stops_at_the_part_edge_and_at_a_neighbouring_hole():
    """A 100 x 100 x 10 mm plate, a Ø10 mm hole at its centre: the face ends 50 mm out, so a 9.5 mm
    peg's centre may go 50 - 4.75 = 45.25 mm (the rays' 0.5 mm step: within 1 mm). A Ø8 mm
    neighbour 25 mm away (its rim at 21 mm) stops it at 21 - 4.75 = 16.25 mm."""
    plate = trimesh.creation.box((0.1, 0.1, 0.01))
    plate.apply_translation((0, 0, -0.005))
    hole = Hole("h1", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.010, 0.010)
    assert face_radius_m(plate, hole, 0.00475) == pytest.approx(0.04525, abs=0.001)
    other = trimesh.creation.cylinder(radius=0.004, height=0.03)
    other.apply_translation((0.025, 0.0, 0.0))
    drilled = plate.difference(other)
    assert face_radius_m(drilled, hole, 0.00475) == pytest.approx(0.01625, abs=0.001)


def test_the_plan_carries_the_region_into_the_skill():
    """The panel's h1 with a stated 3.2 mm: the skill's spiral reaches 9.6 mm at 20 mm/s, its
    timeout the 21.4 s budget, the workspace limit 9.6 + 5 mm; no sigma: the settings as configured."""
    wp = load_workpiece("panel")
    h = wp.hole("h1")
    skill = SkillConfig()
    plain = plan_insertion(h, 0.0095, 0.07, 0.04, skill, peg_chamfer_m=0.0005).skill_config(skill)
    assert plain.search == skill.search and plain.limits == skill.limits
    plan = plan_insertion(h, 0.0095, 0.07, 0.04, skill, mesh=wp.mesh, peg_chamfer_m=0.0005, sigma_m=0.0032)
    cfg = plan.skill_config(skill)
    assert cfg.search.spiral.max_radius_m == pytest.approx(0.0096)
    assert cfg.search.timeout_s == pytest.approx(plan.region.budget_s) and 21.0 < cfg.search.timeout_s < 22.0
    assert cfg.search.spiral.speed_m_s == 0.02
    assert cfg.limits.workspace_m == pytest.approx(0.015)  # 14.6 mm < the configured 15 mm
    assert plan.region.clamp_m > 0.03  # h1 lies 60 mm from the panel's edge
    with pytest.raises(InsertionRefused, match="stated uncertainty 9.0 mm"):
        plan_insertion(h, 0.0095, 0.07, 0.04, skill, mesh=wp.mesh, peg_chamfer_m=0.0005, sigma_m=0.009)


@pytest.mark.slow
def test_an_8_mm_error_is_found_with_the_scaled_search_and_not_without():
    """Panel h1, the estimate 8 mm and 1° off (no grasp error), a stated sigma of 3.2 mm: the 9.6 mm
    spiral at 20 mm/s finds it (measured: search 12.22 s, 17.9 mm deep, commit 78d251f; 8.18 s at
    30 mm/s); the configured 7.5 mm spiral cannot reach it and times out at 10 s. ~35 s in all
    (23 s CPU) on the shared 2-core machine."""
    from peghole.cell.registry import load

    cell = load("insert")
    base = {"workpiece": "panel", "hole": "h1", "start": "above", "record": False, "position_error_m": 0.008,
            "axis_error_deg": 1.0, "workcell.grasp.offset_m": 0.0, "workcell.grasp.tilt_deg": 0.0}
    scaled = cell.summary(cell.run(cell.configure(sets=base | {"position_sigma_m": 0.0032}), 3))
    assert scaled["success"], scaled["failure_reason"]
    assert 5.0 < scaled["search_s"] < 21.4  # beyond the 7.5 mm spiral's 5.9 s, within the 21.4 s budget
    fixed = cell.summary(cell.run(cell.configure(sets=base), 3))
    # not found: the 10 s budget runs out, or the peg, held over the rim's dips, presses past the force limit
    # (measured: 31.0 N > 30 N once the pause episodes ride over gaps in the suspicion; a timeout before)
    assert not fixed["success"]
    assert fixed["failure_reason"].startswith(("timeout (search, 10.0 s)", "excessive_force")), fixed["failure_reason"]


def _largest_gap(params, radius_m: float) -> float:
    """The largest distance (m) from a point of the disk of ``radius_m`` to the figure's path."""
    from scipy.spatial import cKDTree

    from peghole.control.search import lissajous
    from peghole.control.search_plan import lissajous_period_s

    path = lissajous(np.linspace(0.0, lissajous_period_s(params), 200000), params)
    g = np.linspace(-radius_m, radius_m, 121)
    X, Y = np.meshgrid(g, g)
    pts = np.c_[X.ravel(), Y.ravel()]
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= radius_m]
    return float(cKDTree(path).query(pts)[0].max())


def test_the_lissajous_figure_grows_to_the_region_with_its_own_strand_gap():
    """pattern lissajous: sigma 3 mm -> the configured 10:11 figure of ±6 mm becomes a 15:16 one of
    ±9 mm at 20 mm/s peak; its strands lie no farther apart than the configured figure's (largest
    gap to the path over its disk, sampled), its budget is 1.2 periods + 4 s, and a 4 mm sigma
    (±12 mm: 135 s) is refused naming the figure. sigma 1.5 mm (4.5 mm < 6 mm) keeps the figure."""
    from fractions import Fraction

    from peghole.control.search_plan import lissajous_path_m, scaled_lissajous

    sc = SearchConfig(pattern="lissajous")
    assert search_region(sc, 0.0015, 0.001) is None
    r = search_region(sc, 0.003, 0.001)
    f = r.lissajous
    assert f.a_x_m == f.a_y_m == pytest.approx(0.009) and r.reach_m == pytest.approx(0.009 * np.sqrt(2))
    assert f.omega_x_rad_s / f.omega_y_rad_s == pytest.approx(15 / 16)
    assert f.peak_speed_m_s() == pytest.approx(0.02)
    assert r.budget_s == pytest.approx(1.2 * f.period_s() + 4.0)
    assert r.path_m == pytest.approx(lissajous_path_m(f)) and 0.5 * 0.02 * f.period_s() < r.path_m < 0.02 * f.period_s()
    assert _largest_gap(f, 0.009) <= 1.05 * _largest_gap(sc.lissajous, 0.006)
    with pytest.raises(InsertionRefused, match=r"135 s search \(a 0.952 Lissajous figure of ±12.0 mm"):
        search_region(sc, 0.004, 0.001)
    with pytest.raises(InsertionRefused, match="Lissajous"):  # a figure past 100 strands: refused, not a crash
        search_region(sc, 0.023, 0.001)
    # a 3:5 figure grown to 8 mm: 4:6 would be 2:3 (a coarser figure), so 5:7
    f35 = scaled_lissajous(sc.lissajous.model_copy(update={"omega_x_rad_s": 3.0, "omega_y_rad_s": 5.0}), 0.008, 0.02)
    r35 = Fraction(f35.omega_x_rad_s / f35.omega_y_rad_s).limit_denominator(1000)
    assert r35.denominator - r35.numerator == 2 and r35.numerator >= 4  # the strand gap kept: q - p = 2, p' >= 3 * 8 / 6
    # the plan hands the grown figure to the skill, and the workspace covers its square's corners
    skill = SkillConfig().model_copy(update={"search": SkillConfig().search.model_copy(update={"pattern": "lissajous"})})
    h = load_workpiece("panel").hole("h1")
    cfg = plan_insertion(h, 0.0095, 0.07, 0.04, skill, peg_chamfer_m=0.0005, sigma_m=0.003).skill_config(skill)
    assert cfg.search.lissajous.a_x_m == pytest.approx(0.009) and cfg.search.spiral == skill.search.spiral
    assert cfg.search.timeout_s == pytest.approx(1.2 * cfg.search.lissajous.period_s() + 4.0)
    assert cfg.limits.workspace_m == pytest.approx(0.009 * np.sqrt(2) + 0.005)
