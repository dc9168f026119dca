"""Square and rectangular holes (issue #17): the hole's shape and yaw, the YAML, the MuJoCo bore
and peg, the yaw match, the zoo's shaped holes, and insertions into them."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import yaml

from peghole import spatial
from peghole.cad import zoo
from peghole.cad.loader import load_yaml, save_yaml, wall_distance
from peghole.cad.workpiece import Hole, Workpiece
from peghole.control.search import yaw_match, yaw_oscillation
from peghole.errors import ControlError, WorkpieceError

Z = np.array([0.0, 0.0, 1.0])


def _yawed(deg: float) -> np.ndarray:
    return spatial.rotvec_to_matrix(Z * np.radians(deg))[:, 0]


def test_a_rect_hole_carries_its_size_and_yaw_through_frames():
    h = Hole.prismatic("r", [0.01, 0.02, 0.0], Z, (0.012, 0.006), 0.01, x_axis=_yawed(30))
    assert h.shape == "rect" and h.symmetry == 2 and h.min_width == pytest.approx(0.006)
    assert h.diameter == pytest.approx(np.hypot(0.012, 0.006))  # the circumscribed circle's
    F = h.frame()
    assert np.allclose(F[:3, 0], _yawed(30)) and np.allclose(F[:3, 2], Z) and np.allclose(F[:3, 3], h.center)
    assert np.allclose(F[:3, :3] @ F[:3, :3].T, np.eye(3)) and np.linalg.det(F[:3, :3]) > 0
    T = spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, np.radians(45)]), [0.3, -0.1, 0.2])
    moved = h.transformed(T)
    assert np.allclose(moved.x_axis, _yawed(75)) and moved.size == h.size and moved.shape == "rect"
    assert np.allclose(moved.frame(), T @ h.frame())
    tilted = h.moved(h.center, spatial.rotvec_to_matrix([np.radians(5), 0, 0]) @ Z)  # a tilted estimate
    assert abs(tilted.x_axis @ tilted.axis) < 1e-12 and tilted.x_axis @ h.x_axis > np.cos(np.radians(5)) - 1e-9
    assert np.allclose(h.turned(np.radians(10)).x_axis, _yawed(40))
    sq = Hole.prismatic("s", [0, 0, 0], Z, (0.01, 0.01), 0.01)
    assert sq.shape == "square" and sq.symmetry == 4 and np.allclose(sq.x_axis, spatial.frame_from_axis(Z)[:3, 0])
    rnd = Hole("c", [0, 0, 0], Z, 0.01, 0.01)
    assert rnd.symmetry == 0 and rnd.x_axis is None
    assert np.array_equal(rnd.frame(), spatial.frame_from_axis(rnd.axis, rnd.center))  # round: as it always was


@pytest.mark.parametrize("kw, word", [
    ({"shape": "hex"}, "shape 'hex'"),
    ({"shape": "round", "size": (0.01, 0.01)}, "round hole has a diameter"),
    ({"shape": "square", "size": (0.01, 0.008)}, "w = h"),
    ({"shape": "rect", "size": None}, "needs size"),
    ({"shape": "rect", "size": (0.01, -0.002)}, "needs size"),
    ({"shape": "rect", "size": (0.01, 0.006), "x_axis": [0.0, 0.0, 1.0]}, "along the axis"),
])
def test_bad_hole_shapes_are_refused_with_the_fix(kw, word):
    d = np.hypot(*kw["size"]) if kw.get("size") is not None and min(kw["size"]) > 0 else 0.01
    with pytest.raises(WorkpieceError, match=word):
        Hole("x", [0, 0, 0], Z, d, 0.01, **kw)
    with pytest.raises(WorkpieceError, match="circumscribed"):
        Hole("x", [0, 0, 0], Z, 0.01, 0.01, shape="rect", size=(0.012, 0.006))


@pytest.mark.parametrize("tool_deg, symmetry, turn_deg", [
    (50.0, 4, 40.0), (50.0, 2, -50.0), (100.0, 4, -10.0), (100.0, 2, 80.0), (-44.0, 4, 44.0), (10.0, 4, -10.0),
    (45.0, 4, 45.0), (135.0, 2, 45.0), (-170.0, 2, -10.0), (33.0, 0, 0.0)])
def test_yaw_match_takes_the_nearest_equivalent_turn(tool_deg, symmetry, turn_deg):
    hole_x = _yawed(0.0)
    turn = yaw_match(_yawed(tool_deg), hole_x, Z, symmetry)
    assert np.degrees(turn) == pytest.approx(turn_deg, abs=1e-9)
    if symmetry:  # the turned tool lies on an equivalent of the hole's x, and |turn| ≤ 180° / symmetry
        x = spatial.rotvec_to_matrix(Z * turn) @ _yawed(tool_deg)
        k = np.degrees(np.arctan2(x[1], x[0])) / (360.0 / symmetry)
        assert abs(k - round(k)) < 1e-9 and abs(turn) <= np.pi / symmetry + 1e-12
    # the vectors need not be unit nor perpendicular to the axis: they are projected first
    assert yaw_match(2 * _yawed(tool_deg) + 0.3 * Z, hole_x - 0.5 * Z, Z, symmetry) == pytest.approx(turn, abs=1e-9)
    with pytest.raises(ControlError, match="symmetry 3"):
        yaw_match(_yawed(tool_deg), hole_x, Z, 3)


def test_yaw_oscillation_sweeps_its_amplitude_and_ramps_in():
    t = np.arange(0.0, 2.0, 1e-3)
    psi = yaw_oscillation(t, np.radians(3.0), 2.0, ramp_s=0.125)
    assert np.max(np.abs(psi)) == pytest.approx(np.radians(3.0), rel=1e-4) and psi[0] == 0.0
    assert np.max(np.abs(psi[t < 0.05])) < np.radians(3.0) * 0.4  # ramping in
    with pytest.raises(ControlError, match="frequency"):
        yaw_oscillation(0.1, 0.05, 0.0)


def _rect_part(yaw_deg: float) -> Workpiece:
    """A 60 x 50 x 20 mm block with a 12 x 6 mm through slot yawed ``yaw_deg`` about +z."""
    blk = trimesh.creation.box((0.06, 0.05, 0.02), spatial.transform_from(p=[0, 0, -0.01]))
    R = spatial.rotvec_to_matrix(Z * np.radians(yaw_deg))
    cut = trimesh.creation.box((0.012, 0.006, 0.03), spatial.transform_from(R, [0.005, 0.0, -0.01]))
    mesh = trimesh.boolean.difference([blk, cut], engine="manifold")
    return Workpiece("slot", mesh, [Hole.prismatic("r1", [0.005, 0, 0], Z, (0.012, 0.006), 0.02, x_axis=R[:, 0])])


def test_yaml_round_trip_and_the_yaw_checked_on_the_mesh(tmp_path):
    path = save_yaml(_rect_part(20.0), tmp_path / "slot.yaml")
    back = load_yaml(path).holes[0]
    assert back.shape == "rect" and np.allclose(back.size, (0.012, 0.006)) and np.allclose(back.x_axis, _yawed(20))
    assert back.through
    doc = yaml.safe_load(path.read_text())
    spec = doc["holes"][0]
    assert "diameter" not in spec and spec["shape"] == "rect" and spec["size"] == pytest.approx([12.0, 6.0])
    # the same hole as width/height and yaw_deg (from the reference x: +x here)
    spec.pop("size"), spec.pop("x_axis")
    spec.update(width=12.0, height=6.0, yaw_deg=20.0)
    path.write_text(yaml.safe_dump(doc))
    again = load_yaml(path).holes[0]
    assert np.allclose(again.x_axis, _yawed(20)) and np.allclose(again.size, (0.012, 0.006))
    # the slot annotated 20° off its bore: the walls do not fit
    spec["yaw_deg"] = 0.0
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(WorkpieceError, match="does not fit the mesh's bore"):
        load_yaml(path)


@pytest.mark.parametrize("change, word", [
    ({"shape": "round"}, "given for a round hole"),
    ({"width": 12.0}, "not both"),
    ({"yaw_deg": 5.0}, "`x_axis` or `yaw_deg`, not both"),
    ({"shape": "square"}, "w = h or shape: rect"),
    ({"diameter": 12.0}, "leave `diameter` out"),
    ({"shape": "oval"}, "shape"),
])
def test_bad_shaped_hole_yaml_names_the_fix(tmp_path, change, word):
    path = save_yaml(_rect_part(0.0), tmp_path / "slot.yaml")
    doc = yaml.safe_load(path.read_text())
    doc["holes"][0].update(change)
    path.write_text(yaml.safe_dump(doc))
    with pytest.raises(WorkpieceError, match=word):
        load_yaml(path)


def test_wall_distance_of_a_rectangle():
    h = Hole.prismatic("r", [0, 0, 0], Z, (0.012, 0.006), 0.01)
    a = np.radians([0.0, 90.0, 180.0, np.degrees(np.arctan2(3, 6))])
    assert np.allclose(wall_distance(h, a), [0.006, 0.003, 0.006, np.hypot(0.006, 0.003)])


def test_the_mujoco_bore_and_peg_of_a_square_hole():
    from peghole.sim.modules import HoleModuleGeometry, PegGeometry

    geo = HoleModuleGeometry(radius=0.5 * np.hypot(0.01, 0.006), depth=0.012, half_size=(0.005, 0.003), floor=True)
    ring = geo.ring_boxes()
    assert len(ring) == 4
    # each wall's inner face: |centre| less its half width along its normal (x walls sit on the x axis)
    inner = sorted(abs(c[0]) - h[0] if abs(c[0]) > 1e-12 else abs(c[1]) - h[1] for h, c, _ in ring)
    assert np.allclose(inner, [0.003, 0.003, 0.005, 0.005])
    # the bore is open in the middle and closed around it: points just inside / outside the walls
    def inside_any(p):
        return any(np.all(np.abs(p - c) <= h) for h, c, _ in geo.boxes())
    assert not inside_any(np.array([0.0049, 0.0029, -0.006])) and inside_any(np.array([0.0052, 0.0, -0.006]))
    assert inside_any(np.array([0.0052, 0.0032, -0.006]))  # the corner is closed
    assert inside_any(np.array([0.0, 0.0, -0.0125]))  # the floor
    assert geo.footprint_half_size() == pytest.approx((0.019, 0.017))
    peg = PegGeometry(radius=np.hypot(0.0049, 0.0029), half_size=(0.0049, 0.0029))
    v = peg.frustum_vertices()
    assert v.shape == (8, 3) and np.allclose(np.abs(v[:4, :2]), [0.0044, 0.0024]) and np.allclose(v[4:, 2], -0.0005)
    assert peg.cross_section_m2() == pytest.approx(4 * 0.0049 * 0.0029)


def test_a_workcell_builds_a_box_peg_with_the_holes_clearance():
    from peghole.sim.workcell import Workcell, WorkcellConfig

    wp = zoo.part("block", 111)
    hole = wp.hole("h1")
    cell = Workcell(wp, "h1", WorkcellConfig(clearance_m=0.0002))
    shaft = cell.model.geom("peg_shaft")
    assert np.allclose(shaft.size[:2], 0.5 * (np.array(hole.size) - 0.0002))
    # the hole module's frame is the hole's: its x along the hole's x_axis (the yaw)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(cell.model.body("hole_h1").quat, scalar_first=True).as_matrix()
    assert np.allclose(R[:, 0], hole.x_axis, atol=1e-9)
    est = cell.estimated_hole(0.001, 0.5, np.random.default_rng(3), yaw_error_deg=2.0)
    true_x = cell.T_base_part[:3, :3] @ hole.x_axis
    ang = np.degrees(np.arccos(np.clip(est.x_axis @ true_x, -1, 1)))
    assert ang == pytest.approx(2.0, abs=0.6) and est.shape == "square"


def test_zoo_shapes_from_seed_100_and_the_old_seeds_unchanged():
    for fam in ("block", "insert"):
        for seed in range(6):  # the round-hole zoo as it always was
            assert all(h.shape == "round" for h in zoo.part(fam, seed).holes)
    shapes = {h.shape for fam in ("block", "insert") for s in range(100, 112) for h in zoo.part(fam, s).holes}
    assert shapes == {"round", "square", "rect"}
    wp = zoo.part("block", 111)
    assert [h.shape for h in wp.holes] == ["square", "round"] and wp.mesh.is_watertight
    assert min(h.min_width for s in range(100, 130) for h in zoo.part("insert", s).holes if h.size) >= 0.004 - 1e-9


def test_zoo_export_of_a_shaped_part_loads_back(tmp_path):
    out = zoo.export("block", 105, tmp_path)
    back = load_yaml(out["yaml"])  # the per-ray wall check runs: annotation and mesh agree
    orig = zoo.part("block", 105)
    for a, b in zip(orig.holes, back.holes):
        assert a.shape == b.shape and np.allclose(a.center, b.center, atol=1e-9)
        if a.size is not None:
            assert np.allclose(a.size, b.size) and np.allclose(a.x_axis, b.x_axis)
    if "step" in out:
        assert out["step"].stat().st_size > 1000


@pytest.mark.slow
@pytest.mark.parametrize("part, hole", [("zoo:block:111", "h1"), ("zoo:block:105", "h1")])
def test_a_square_and_a_rect_hole_inserted_at_02mm_with_the_peg_10deg_off(part, hole):
    """The peg starts 10° off the hole's yaw (the skill turns it back), the estimate 1 mm and 1.5°
    off: inserted to the hole's depth, released, out of contact."""
    from peghole.cell.insert_job import InsertJob, run_insert

    r = run_insert(InsertJob.model_validate({
        "workpiece": part, "hole": hole, "seed": 2, "start": "above", "start_yaw_deg": 10.0,
        "position_error_m": 0.001, "axis_error_deg": 0.5, "yaw_error_deg": 1.5, "record": True,
        "workcell": {"clearance_m": 0.0002}}))
    assert r.success, r.failure_reason
    assert r.shape in ("square", "rect") and r.depth_mm > 10.0
    q = np.asarray(r.traces["q"])
    assert 8.0 < abs(np.degrees(q[-1, 6] - q[0, 6])) < 15.0  # the wrist turned back the 10° (± the search)


@pytest.mark.slow
def test_the_rim_fit_measures_a_rect_holes_yaw_and_centre():
    """A scan at 0.3 m (0.9 mm pixels) of a 13.6 x 7.7 mm slot, the transferred hole 1 mm and 3° /
    −4° off: the rim brings its centre within 0.4 mm and its yaw within 1°; the note says so."""
    from peghole.config import CameraConfig, CameraPoseErrors, HoleMeasureConfig, PoseError, ScanPlanConfig, SceneConfig
    from peghole.perception.holes import measure_hole
    from peghole.sim.scan import simulate_scan

    exact = CameraPoseErrors(hand_eye=PoseError(), per_view=PoseError())
    wp = zoo.part("block", 105)
    scene = SceneConfig(workpiece="zoo:block:105", max_offset_m=0.0, max_yaw_deg=0.0, fabrication_m=0.0)
    scan = simulate_scan(wp, scene, CameraConfig(), ScanPlanConfig(distance_m=0.3), np.random.default_rng(3),
                         pose_errors=exact)
    T = [v.T_base_cam for v in scan.views]
    truth = scan.holes_true[0]
    assert truth.shape == "rect"
    for yaw_err in (3.0, -4.0):
        guess = truth.moved(truth.center + np.array([0.0008, -0.0005, 0.0])).turned(np.radians(yaw_err))
        est = measure_hole(scan.views, T, guess, HoleMeasureConfig())
        left = np.degrees(np.arctan2(np.cross(truth.x_axis, est.hole.x_axis) @ truth.axis,
                                     truth.x_axis @ est.hole.x_axis))
        assert est.source == "rim" and "yaw from the rim" in est.note and est.hole.shape == "rect"
        assert abs(left) < 1.0, (yaw_err, left, est.note)
        assert np.linalg.norm(est.hole.center - truth.center) < 0.0004


@pytest.mark.parametrize("spec", ["zoo:block:104", "zoo:block:111", "zoo:insert:100", "zoo:insert:104"])
def test_square_and_rect_holes_are_detected_from_the_mesh(spec):
    from peghole.cad import load_workpiece
    from peghole.cad.detect import detect_holes

    wp = load_workpiece(spec)
    found = detect_holes(wp.mesh, wp.approach)
    assert sorted(h.shape for h in found) == sorted(h.shape for h in wp.holes)
    for h in wp.holes:
        g = min(found, key=lambda g: np.linalg.norm(g.center - h.center))
        assert np.linalg.norm(g.center - h.center) < 1e-6 and g.axis @ h.axis > 1 - 1e-9 and g.shape == h.shape
        assert abs(g.depth - h.depth) < 1e-6 and g.through == h.through
        if h.size is not None:  # the same opening: sizes, and the w side along an equivalent direction
            assert np.allclose(g.size, h.size, atol=1e-6)
            c = abs(g.x_axis @ h.x_axis)
            assert c > 1 - 1e-6 or (h.shape == "square" and c < 1e-6)


@pytest.mark.slow
def test_the_cycle_localizes_and_inserts_a_square_hole():
    """The whole assembly on zoo:block:111 (a 10.1 mm square hole beside a Ø5.1 mm one) at
    0.2 mm: scanned, registered (the CAD transfer carries the yaw), rim-fitted, inserted."""
    from peghole.cell.cycle import run_cycle
    from peghole.cell.cycle_config import CycleJob

    job = CycleJob(scene={"workpiece": "zoo:block:111"}, seed=1, workcell={"clearance_m": 0.0002})
    m = run_cycle(job).metrics()
    holes = {h["name"]: h for h in m["holes"]}
    assert holes["h1"]["inserted"] and holes["h1"]["depth_mm"] > 10.0, holes["h1"]
    assert holes["h2"]["inserted"], holes["h2"]
    assert holes["h1"]["error_mm"] < 3.0
    assert 0.0 <= holes["h1"]["yaw_error_deg"] < 2.0, holes["h1"]  # the square's yaw, reported per hole
    assert holes["h2"]["yaw_error_deg"] is None  # the round one has none


@pytest.mark.slow
def test_a_10deg_yaw_estimate_error_at_a_good_position_with_the_wide_sweep():
    """The estimate's yaw 10° off (position exact, axis 0.5°): the wide rotation search (±12° at
    0.5 Hz, pressing lightly on the spot) finds the yaw and the peg goes in; without the rotation
    search it times out."""
    from peghole.cell.insert_job import InsertJob, run_insert

    base = {"workpiece": "zoo:block:111", "hole": "h1", "seed": 0, "start": "above", "position_error_m": 0.0,
            "axis_error_deg": 0.5, "yaw_error_deg": 10.0, "record": False, "workcell": {"clearance_m": 0.0002}}
    wide = run_insert(InsertJob.model_validate(base | {"skill": {"yaw_search_deg": 12.0, "yaw_search_hz": 0.5,
                                                                  "yaw_sweep_press_ratio": 0.3}}))
    assert wide.success and wide.depth_mm > 10.0, wide.failure_reason
    none = run_insert(InsertJob.model_validate(base | {"skill": {"yaw_search_deg": 0.0}}))
    assert not none.success and "timeout" in none.failure_reason


@pytest.mark.slow
def test_a_10deg_yaw_and_05mm_error_found_by_the_stated_yaw_sigma():
    """Issue #17's failure: the yaw 10° and the position 0.5 mm off (benchmarks/shapes.py trial 3 at
    0.2 mm: zoo:block:111's 10.1 mm square, grasp 0.16 mm / 0.14°, μ 0.13). The sweep widened by
    hand (±12° at 0.5 Hz, light press) timed out there: it sweeps only at the contact point and
    over dips, and at 10° the peg dips nowhere. With the estimate's stated sigmas (0.2 mm, 4°) the
    plan widens the sweep the same way and stops the spiral for a sweep every two capture radii
    out to 3σ + a capture radius: inserted (measured: search 5.82 s, commit bfea7a3)."""
    from peghole.cell.insert_job import InsertJob, run_insert

    base = {"workpiece": "zoo:block:111", "hole": "h1", "seed": 100003, "start": "above", "position_error_m": 0.0005,
            "axis_error_deg": 0.48146241703709425, "yaw_error_deg": 10.0, "record": False,
            "workcell": {"clearance_m": 0.1813462051245862e-3, "friction": 0.1335436266082462,
                         "grasp": {"offset_m": 0.1564006230655821e-3, "tilt_deg": 0.14383704216765592}}}
    stated = run_insert(InsertJob.model_validate(base | {"position_sigma_m": 0.0002, "yaw_sigma_deg": 4.0}))
    assert stated.success and stated.depth_mm > 10.0, stated.failure_reason
    assert stated.search_s > 1.0  # not the first sweep: a station's


@pytest.mark.parametrize("size,turn_deg,expected", [((0.01, 0.01), 3.0, 3.0), ((0.01, 0.01), 93.0, 3.0),
                                                     ((0.014, 0.008), -178.0, 2.0), ((0.014, 0.008), 91.0, 89.0)])
def test_the_cycle_reports_a_shaped_holes_yaw_error_within_its_symmetry(size, turn_deg, expected):
    """The cycle's per-hole yaw error: the estimate's w side against the nearest equivalent true
    one (a square repeats every 90°, a rectangle every 180°); a round hole has none (nan)."""
    from peghole.cell.cycle import yaw_error_deg

    true = Hole.prismatic("h", [0.5, 0.0, 0.1], Z, size, 0.01, x_axis=_yawed(0))
    est = true.turned(np.radians(turn_deg))
    assert yaw_error_deg(est, true) == pytest.approx(expected, abs=1e-9)
    round_hole = Hole("r", center=np.zeros(3), axis=np.array([0.0, 0.0, 1.0]), diameter=0.01, depth=0.01)
    assert np.isnan(yaw_error_deg(round_hole, round_hole))
