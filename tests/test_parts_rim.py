"""Per hole, rim measurement or CAD transfer by a measured criterion: a view counts only where it
resolves the rim (hole radius in pixels, fit misfit in pixel footprints)."""

import numpy as np
import pytest
import trimesh

from peghole import spatial
from peghole.cad.workpiece import Hole, Workpiece
from peghole.config import CameraConfig, CameraPoseErrors, HoleMeasureConfig, PoseError, ScanPlanConfig, SceneConfig
from peghole.perception.holes import measure_hole
from peghole.sim.scan import simulate_scan

EXACT = CameraPoseErrors(hand_eye=PoseError(), per_view=PoseError())


def _plate():
    box = trimesh.creation.box((0.12, 0.09, 0.006), spatial.transform_from(p=[0, 0, -0.003]))
    holes, drills = [], []
    for name, x, d in (("small", -0.03, 0.003), ("large", 0.025, 0.012)):
        drills.append(trimesh.creation.cylinder(radius=d / 2, height=0.02, sections=64,
                                                transform=spatial.transform_from(p=[x, 0.0, 0.0])))
        holes.append(Hole(name, np.array([x, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), d, 0.006))
    return Workpiece("rim", trimesh.boolean.difference([box, *drills], engine="manifold"), holes)


def _plate_scan(distance: float):
    """The plate, placed exactly as drawn, scanned from ``distance`` with exact camera poses:
    (views, their poses, the true holes by name)."""
    scene = SceneConfig(max_offset_m=0.0, max_yaw_deg=0.0, fabrication_m=0.0)
    scan = simulate_scan(_plate(), scene, CameraConfig(), ScanPlanConfig(distance_m=distance),
                         np.random.default_rng(3), pose_errors=EXACT)
    return scan.views, [v.T_base_cam for v in scan.views], {h.name: h for h in scan.holes_true}


@pytest.mark.parametrize("distance", [0.50, 0.30])
def test_a_hole_the_views_do_not_resolve_keeps_the_cad_transfer(distance):
    """Ø3 mm: 1.0 px of radius at 0.50 m, 1.7 px at 0.30 m (need 2): the CAD transfer; Ø12 mm
    (4-7 px) is measured, within 0.5 mm of the truth."""
    views, T, truth = _plate_scan(distance)
    cfg = HoleMeasureConfig()
    small = measure_hole(views, T, truth["small"], cfg)
    assert small.source == "cad" and "resolved in 0 view" in small.note
    large = measure_hole(views, T, truth["large"].moved(truth["large"].center + [0.001, 0.0005, 0.0]), cfg)
    assert large.source == "rim" and large.n_views >= 4
    assert np.linalg.norm(large.hole.center - truth["large"].center) < 0.0006
    # the same views asked for more than they can give: the rim's misfit limit in pixel footprints
    strict = measure_hole(views, T, truth["large"], cfg.model_copy(update={"max_residual_px": 1e-6}))
    assert strict.source == "cad"


def test_the_rim_weighs_less_where_the_pixels_are_coarse():
    views, T, truth = _plate_scan(0.5)
    hole = truth["large"]
    w0 = measure_hole(views, T, hole, HoleMeasureConfig()).confidence
    w1 = measure_hole(views, T, hole, HoleMeasureConfig(rim_floor_px=0.6)).confidence
    assert w1 < w0 - 0.05  # a 0.9 mm floor (0.6 x 1.5 mm footprints) against the 1.2 mm CAD prior


def test_a_hole_near_the_parts_edge_is_not_pulled_towards_it():
    """Rays past the part's edge drop to the table like rays into the hole: that evidence lies
    beyond the opening's reach and is not the hole's. Ø13.6 mm, its rim 10 mm from the front edge
    (zoo:bracket:0's h2): 3 mm off towards the edge in every view before, within 0.5 mm now."""
    box = trimesh.creation.box((0.13, 0.058, 0.009), spatial.transform_from(p=[0, 0, -0.0045]))
    y = -0.029 + 0.010 + 0.0068
    drill = trimesh.creation.cylinder(radius=0.0068, height=0.03, sections=64,
                                      transform=spatial.transform_from(p=[0.03, y, 0]))
    hole = Hole("edge", np.array([0.03, y, 0.0]), np.array([0.0, 0.0, 1.0]), 0.0136, 0.009)
    wp = Workpiece("edge", trimesh.boolean.difference([box, drill], engine="manifold"), [hole])
    scene = SceneConfig(max_offset_m=0.0, max_yaw_deg=0.0, fabrication_m=0.0)
    plan = ScanPlanConfig(distance_m=0.28, arc_deg=40.0)
    scan = simulate_scan(wp, scene, CameraConfig(), plan, np.random.default_rng(5), pose_errors=EXACT)
    T = [v.T_base_cam for v in scan.views]
    truth = scan.holes_true[0]
    start = truth.moved(truth.center + [0.001, -0.0005, 0.0])  # the transfer 1.1 mm off
    est = measure_hole(scan.views, T, start, HoleMeasureConfig(annulus_m=0.008))
    assert est.source == "rim" and est.n_views >= 6, est.note
    assert np.linalg.norm(est.hole.center - truth.center) < 0.0005


def _fit(i, centre, footprint, view_dir):
    from peghole.perception.holes import RimFit

    return RimFit(i, np.asarray(centre, float), 0.006, 0.0, 1.0, footprint, 0.0, np.asarray(view_dir, float))


def test_the_views_shared_rim_bias_is_recovered_jointly_over_the_holes():
    """perception.holes.view_bias on centres built as c_h + β · footprint · view_dir: β = 0.8
    exactly (no noise) from three holes' views on several sides, whatever the prior; views all from
    one side of each hole tell β nothing: the prior's 1.0 (the noise is the residual variance); off: 0."""
    from peghole.perception.holes import view_bias

    rng = np.random.default_rng(0)
    cfg = HoleMeasureConfig()
    sets, one_sided = [], []
    for h in range(3):
        c = rng.normal(0, 0.05, 3) * [1, 1, 0]
        dirs = [0.5 * np.array([np.cos(a), np.sin(a), 0.0]) for a in np.linspace(0, 2 * np.pi, 7)[:-1] + h]
        sets.append([_fit(i, c + 0.8 * 0.0015 * d, 0.0015, d) for i, d in enumerate(dirs)])
        side = [0.5 * np.array([1.0, 0.0, 0.0])] * 5  # same direction: β and c_h cannot be told apart
        noise = rng.normal(0, 2e-4, (5, 3))
        one_sided.append([_fit(i, c + 0.8 * 0.0015 * d + e, 0.0015, d) for i, (d, e) in enumerate(zip(side, noise))])
    assert abs(view_bias(sets, cfg) - 0.8) < 1e-9
    assert abs(view_bias(sets, cfg.model_copy(update={"view_bias_prior": 3.0})) - 0.8) < 1e-9
    assert abs(view_bias(one_sided, cfg) - 1.0) < 1e-9
    assert view_bias(sets, cfg.model_copy(update={"view_bias": "off"})) == 0.0
    assert view_bias([[]], cfg) == 1.0  # no views: the prior


def test_each_views_rim_leans_towards_its_camera_and_the_lean_is_taken_out():
    """The Ø12 mm hole of the plate, simulated D435 scan at 0.5 m, exact camera poses: every
    view's rim centre lies towards its camera (in the entry plane), 0.47 mm on average; the
    views' β (fitted on this hole's 8 views) takes the lean out (|mean| < 0.1 mm) and brings the
    fused centre closer to the truth."""
    from peghole.perception.holes import fuse_rim, rim_fits, view_bias

    views, T, holes = _plate_scan(0.5)
    truth = holes["large"]
    cfg = HoleMeasureConfig()
    fits = rim_fits(views, T, truth, cfg)
    assert len(fits) == 8

    def lean(beta):  # mean shift towards the camera, in the entry plane (m)
        out = []
        for f in fits:
            d = f.center_base - beta * f.footprint * f.view_dir - truth.center
            out.append((d - (d @ truth.axis) * truth.axis) @ f.view_dir / np.linalg.norm(f.view_dir))
        return float(np.mean(out))

    beta = view_bias([fits], cfg)
    assert lean(0.0) > 3e-4 and 0.5 < beta < 1.5
    assert abs(lean(beta)) < 1e-4
    err = [np.linalg.norm(fuse_rim(fits, truth, cfg, b).hole.center - truth.center) for b in (0.0, beta)]
    assert err[1] < err[0]
