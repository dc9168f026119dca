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


@pytest.mark.parametrize("distance", [0.50, 0.30])
def test_a_hole_the_views_do_not_resolve_keeps_the_cad_transfer(distance):
    """Ø3 mm: 1.0 px of radius at 0.50 m, 1.7 px at 0.30 m (need 2): the CAD transfer; Ø12 mm
    (4-7 px) is measured, within 0.5 mm of the truth."""
    wp = _plate()
    scene = SceneConfig(max_offset_m=0.0, max_yaw_deg=0.0, fabrication_m=0.0)
    scan = simulate_scan(wp, scene, CameraConfig(), ScanPlanConfig(distance_m=distance), np.random.default_rng(3),
                         pose_errors=EXACT)
    T = [v.T_base_cam for v in scan.views]
    truth = {h.name: h for h in scan.holes_true}
    cfg = HoleMeasureConfig()
    small = measure_hole(scan.views, T, truth["small"], cfg)
    assert small.source == "cad" and "resolved in 0 view" in small.note
    large = measure_hole(scan.views, T, truth["large"].moved(truth["large"].center + [0.001, 0.0005, 0.0]), cfg)
    assert large.source == "rim" and large.n_views >= 4
    assert np.linalg.norm(large.hole.center - truth["large"].center) < 0.0006
    # the same views asked for more than they can give: the rim's misfit limit in pixel footprints
    strict = measure_hole(scan.views, T, truth["large"], cfg.model_copy(update={"max_residual_px": 1e-6}))
    assert strict.source == "cad"


def test_the_rim_weighs_less_where_the_pixels_are_coarse():
    wp = _plate()
    scene = SceneConfig(max_offset_m=0.0, max_yaw_deg=0.0, fabrication_m=0.0)
    scan = simulate_scan(wp, scene, CameraConfig(), ScanPlanConfig(distance_m=0.5), np.random.default_rng(3),
                         pose_errors=EXACT)
    T = [v.T_base_cam for v in scan.views]
    hole = [h for h in scan.holes_true if h.name == "large"][0]
    w0 = measure_hole(scan.views, T, hole, HoleMeasureConfig()).confidence
    w1 = measure_hole(scan.views, T, hole, HoleMeasureConfig(rim_floor_px=0.6)).confidence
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
