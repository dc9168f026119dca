"""Insertion depth from the hole (peghole.control.insert_plan): thin plates, deep blind holes and
small inserts each inserted in the simulated cell; what the peg and gripper cannot insert is
refused before any motion, with the reason."""

import json

import numpy as np
import pytest
import trimesh

from peghole import spatial
from peghole.cad.loader import save_yaml
from peghole.cad.workpiece import Hole, Workpiece
from peghole.cell.registry import load
from peghole.control.insert_plan import plan_insertion
from peghole.control.skill_config import SkillConfig
from peghole.errors import InsertionRefused


def _block(size, holes, name="block"):
    """A box (top face at z = 0) with round holes: (x, y, diameter, depth or None, through)."""
    sx, sy, sz = size
    solid = trimesh.creation.box((sx, sy, sz), spatial.transform_from(p=[0, 0, -sz / 2]))
    drills, hs = [], []
    for i, (x, y, d, depth, through) in enumerate(holes):
        z0 = -sz - 0.002 if through else -depth
        drills.append(trimesh.creation.cylinder(radius=d / 2, height=0.005 - z0, sections=64,
                                                transform=spatial.transform_from(p=[x, y, 0.5 * (z0 + 0.005)])))
        hs.append(Hole(f"h{i + 1}", np.array([x, y, 0.0]), np.array([0, 0, 1.0]), d, sz if through else depth,
                       through=through))
    return Workpiece(name, trimesh.boolean.difference([solid, *drills], engine="manifold"), hs)


def _insert(tmp_path, wp, workcell=None, **job):
    cell = load("insert")
    path = save_yaml(wp, tmp_path / f"{wp.name}.yaml")
    wc = {"grasp": {"offset_m": 0.0005, "tilt_deg": 0.5}}
    for k, v in (workcell or {}).items():
        wc[k] = wc.get(k, {}) | v if isinstance(v, dict) else v
    cfg = cell.config.model_validate(dict(workpiece=str(path), position_error_m=0.002, axis_error_deg=0.5,
                                          start="above", record=False, workcell=wc) | job)
    return cell, cell.run(cfg, 0)


# --- the plan: pure numbers ----------------------------------------------------------------------------
H = dict(center=np.zeros(3), axis=np.array([0.0, 0.0, 1.0]), diameter=0.010)


def test_plan_through_blind_and_stated_depths():
    through = plan_insertion(Hole("t", depth=0.005, **H), 0.0095, 0.05, 0.03)
    assert through.target_m == pytest.approx(0.005) and through.success_m == pytest.approx(0.004)
    assert through.engage_m == pytest.approx(0.001)
    blind = plan_insertion(Hole("b", depth=0.015, through=False, **H), 0.0095, 0.05, 0.03)
    assert blind.target_m == pytest.approx(0.012) and blind.success_m == pytest.approx(0.010)  # 0.8 x 15, less 2
    stated = plan_insertion(Hole("s", depth=0.015, insert_depth=0.006, **H), 0.0095, 0.05, 0.03)
    assert stated.target_m == pytest.approx(0.006)
    thin = plan_insertion(Hole("p", depth=0.003, **H), 0.0095, 0.05, 0.03)  # a 3 mm plate
    assert thin.target_m == pytest.approx(0.003) and thin.success_m == pytest.approx(0.0024)
    assert thin.engage_m == pytest.approx(0.001)
    # the skill's stroke: drop (1 mm) + engage + depth_m = the target; the timeout covers a long stroke
    deep = plan_insertion(Hole("d", depth=0.060, through=False, **H), 0.0095, 0.09, 0.07)
    sk = deep.skill_config(SkillConfig())
    assert sk.search.drop_m + sk.insert.engage_m + sk.insert.depth_m == pytest.approx(deep.target_m)
    assert sk.insert.timeout_s > 0.05 + 1.875 * 0.048 / sk.insert.speed_m_s
    # the user's own depth wins
    user = SkillConfig.model_validate({"insert": {"depth_m": 0.004}})
    assert plan_insertion(Hole("t", depth=0.012, **H), 0.0095, 0.05, 0.03, user).skill_config(user).insert.depth_m == 0.004


def test_the_spiral_pitch_follows_the_capture_radius():
    """The spiral's turns at most 1.5 capture radii (clearance / 2 + peg chamfer) apart, the search
    timeout stretched by as much: the default peg (0.5 mm chamfer) keeps the 1 mm pitch down to
    0.34 mm clearance and gets 0.83 mm at 0.1 mm; the hard world's sharp peg (0.1 mm chamfer)
    0.53 mm at 0.5 mm clearance and 0.23 mm at 0.1 mm; without a chamfer given (or the ratio off)
    nothing changes."""
    sk = SkillConfig()
    hole = Hole("t", depth=0.012, **H)
    for clearance in (0.0005, 0.0004):  # the default peg: unchanged down to 0.34 mm clearance
        plan = plan_insertion(hole, 0.010 - clearance, 0.05, 0.03, peg_chamfer_m=0.0005)
        assert plan.skill_config(sk).search == sk.search
    fine = plan_insertion(hole, 0.0099, 0.05, 0.03, peg_chamfer_m=0.0005).skill_config(sk).search  # 0.1 mm
    assert fine.spiral.pitch_m == pytest.approx(1.5 * 0.00055) and fine.timeout_s == pytest.approx(10.0 / 0.825)
    sharp = plan_insertion(hole, 0.0095, 0.05, 0.03, peg_chamfer_m=0.0001)
    assert sharp.capture_m == pytest.approx(0.00035)
    search = sharp.skill_config(sk).search
    assert search.spiral.pitch_m == pytest.approx(0.000525) and search.timeout_s == pytest.approx(10.0 / 0.525)
    tight = plan_insertion(hole, 0.0099, 0.05, 0.03, peg_chamfer_m=0.0001).skill_config(sk).search
    assert tight.spiral.pitch_m == pytest.approx(0.000225) and tight.timeout_s == pytest.approx(10.0 / 0.225)
    assert plan_insertion(hole, 0.0095, 0.05, 0.03).skill_config(sk).search == sk.search  # no chamfer given
    off = SkillConfig.model_validate({"search": {"capture_pitch_ratio": None}})
    assert sharp.skill_config(off).search == off.search


@pytest.mark.parametrize("hole, peg, match", [
    (Hole("deep", depth=0.024, **H), dict(peg_diameter_m=0.0095, peg_length_m=0.05, stickout_m=0.03),
     r"needs the peg 24.0 mm in.* only 18.0 mm .*stickout_m >= 36 mm"),
    (Hole("t", depth=0.010, **H), dict(peg_diameter_m=0.0095, peg_length_m=0.035, stickout_m=0.03),
     r"too short.*peg_length_m >= 39 mm"),
    (Hole("big", depth=0.010, **(H | {"diameter": 0.090})), dict(peg_diameter_m=0.0895, peg_length_m=0.05,
                                                                 stickout_m=0.03), r"outside the gripper's range"),
])
def test_plan_refuses_what_the_peg_and_gripper_cannot_do(hole, peg, match):
    with pytest.raises(InsertionRefused, match=match):
        plan_insertion(hole, **peg)


# --- in the simulated cell, through the registry ---------------------------------------------------------
@pytest.mark.slow
def test_thin_plate_is_inserted_to_its_thickness(tmp_path):
    """A 4 mm plate: the seed's fixed 7 mm stroke timed out here; the plan inserts 4 mm."""
    cell, r = _insert(tmp_path, _block((0.12, 0.08, 0.004), [(0.0, 0.0, 0.010, None, True)], "thin"))
    assert cell.success(r) and r.failure_reason is None
    assert 3.2 <= r.depth_mm <= 4.3  # success at 3.2 mm (4 less 20 %); the table under the plate stops it
    assert r.out_of_contact


@pytest.mark.slow
def test_deep_blind_hole_is_inserted_to_its_share(tmp_path):
    """A 30 mm blind bore: in to 0.8 x 30 = 24 mm (the seed counted 7 mm as done), the peg held
    40 mm out (the default 30 mm would be refused: see the next test)."""
    wp = _block((0.06, 0.06, 0.040), [(0.0, 0.0, 0.008, 0.030, False)], "deep")
    cell, r = _insert(tmp_path, wp, {"grasp": {"stickout_m": 0.04}, "peg_length_m": 0.06})
    assert cell.success(r), r.failure_reason
    assert 22.0 <= r.depth_mm <= 24.6
    assert abs(r.depth_estimated_mm - r.depth_mm) < 0.6


@pytest.mark.slow
def test_small_insert_blind_hole(tmp_path):
    """A 40 x 30 mm insert with a 6 mm blind hole 10 mm deep: 8 mm in."""
    cell, r = _insert(tmp_path, _block((0.04, 0.03, 0.015), [(0.0, 0.0, 0.006, 0.010, False)], "small"))
    assert cell.success(r), r.failure_reason
    assert 6.0 <= r.depth_mm <= 8.6


def test_too_deep_for_the_grasp_is_refused_before_motion(tmp_path):
    wp = _block((0.06, 0.06, 0.040), [(0.0, 0.0, 0.008, 0.030, False)], "deep")
    with pytest.raises(InsertionRefused, match=r"hole 'h1' \(blind, 30.0 mm deep\) needs the peg 24.0 mm in"):
        _insert(tmp_path, wp)


def test_cli_refusal_is_one_line_and_exit_2(tmp_path):
    from typer.testing import CliRunner

    from peghole.cli import app

    wp = _block((0.06, 0.06, 0.040), [(0.0, 0.0, 0.008, 0.030, False)], "deep")
    path = save_yaml(wp, tmp_path / "deep.yaml")
    res = CliRunner().invoke(app, ["insert", "--workpiece", str(path), "--json", str(tmp_path / "r.json"),
                                   "--out", str(tmp_path / "run")])
    assert res.exit_code == 2, res.output
    assert "needs the peg 24.0 mm in" in res.output and "stickout_m" in res.output
    assert not (tmp_path / "r.json").exists()


def test_through_or_blind_read_from_the_mesh(tmp_path):
    """A YAML hole without ``through``: the mesh says which (material beyond the depth or not)."""
    from peghole.cad.loader import load_yaml

    wp = _block((0.06, 0.04, 0.012), [(-0.015, 0.0, 0.008, None, True), (0.015, 0.0, 0.008, 0.006, False)])
    path = save_yaml(wp, tmp_path / "b.yaml")
    doc = path.read_text().replace("through: true", "").replace("through: false", "")
    assert "through" not in doc
    path.write_text(doc)
    back = load_yaml(path)
    assert [h.through for h in back.holes] == [True, False]
    # and detection says so too
    from peghole.cad.detect import detect_holes

    assert [h.through for h in detect_holes(back.mesh)] == [True, False]
    assert json.dumps([h.depth for h in back.holes])  # plain floats


def test_hand_clearance_beside_a_tall_wall():
    """A hole 10 mm from a 60 mm wall: the hand (body 64 x 212 mm, fingers) touches the wall at
    every turn about the axis -> refused before motion; 60 mm away, some turns clear it; a plain
    plate clears at every turn."""
    from peghole.control.insert_plan import hand_collisions

    def bracket(gap):
        base = trimesh.creation.box((0.12, 0.08, 0.008), spatial.transform_from(p=[0, 0, -0.004]))
        wall = trimesh.creation.box((0.12, 0.008, 0.068), spatial.transform_from(p=[0, 0.004 + gap, 0.026]))
        drill = trimesh.creation.cylinder(radius=0.004, height=0.02, sections=64)
        mesh = trimesh.boolean.difference([trimesh.boolean.union([base, wall], engine="manifold"), drill],
                                          engine="manifold")
        return mesh, Hole("h", np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.008, 0.008)

    mesh, hole = bracket(0.010)
    with pytest.raises(InsertionRefused, match="unreachable: the hand would touch the part at every turn"):
        plan_insertion(hole, 0.0075, 0.05, 0.03, mesh=mesh)
    mesh, hole = bracket(0.045)
    hits = hand_collisions(mesh, hole, 0.008, 0.03, 0.00375)
    assert hits[0.0] > 1e-7 and hits[90.0] == 0.0  # fingers across the wall touch it, along it they clear
    plan = plan_insertion(hole, 0.0075, 0.05, 0.03, mesh=mesh)
    assert 90.0 in plan.free_yaws_deg and 0.0 not in plan.free_yaws_deg
    # a longer stick-out lifts the hand over the wall
    assert len(plan_insertion(hole, 0.0075, 0.1, 0.075, mesh=mesh).free_yaws_deg) == 12
    flat, h = _block((0.12, 0.08, 0.006), [(0.0, 0.0, 0.008, None, True)]).mesh, Hole("p", np.zeros(3),
                                                                                        np.array([0.0, 0.0, 1.0]),
                                                                                        0.008, 0.006)
    assert len(plan_insertion(h, 0.0075, 0.05, 0.03, mesh=flat).free_yaws_deg) == 12


@pytest.mark.slow
def test_cycle_refuses_a_hole_before_motion_and_goes_on(tmp_path):
    """The arm cell on the plate held only 20 mm out of the fingers (8 mm of insertion at most):
    p1 (a stated 6 mm insertion) is inserted; p2 and p3 (12 mm through) are refused with the
    reason, and no peg is picked for them."""
    from dataclasses import replace

    from peghole.cad import builtin
    from peghole.cell.cycle import run_cycle
    from peghole.cell.cycle_config import CycleJob

    wp = builtin.plate()
    wp.holes[0] = replace(wp.holes[0], insert_depth=0.006)
    path = save_yaml(wp, tmp_path / "plate6.yaml")
    job = CycleJob(scene={"workpiece": str(path)}, seed=1, record=False,
                   workcell={"grasp": {"stickout_m": 0.02}})
    job.scan.n_views = 4
    job.camera.width, job.camera.height = 320, 240
    job.perception.localize.ransac_iterations = 20000
    r = run_cycle(job)
    out = {h.name: h for h in r.holes}
    assert out["p1"].inserted and 4.8 <= out["p1"].depth_mm <= 6.3
    for name in ("p2", "p3"):
        assert not out[name].inserted
        assert out[name].failure_reason.startswith("refused: hole") and "needs the peg 12.0 mm in" in \
            out[name].failure_reason
    picked = {p["hole"] for p in r.timeline if p["phase"] == "pick"}
    assert picked == {"p1"}
    assert r.timeline[-1]["phase"] == "home"


def test_the_hands_touch_of_the_part_is_measured_at_its_true_poses():
    """insert_job.hand_overlap_m3: a 40 mm cube around the TCP holds the fingers' and the body's
    lower part (> 0); 20 cm above it, nothing; no pose sampled, nothing."""
    import trimesh

    from peghole import spatial
    from peghole.cell.insert_job import hand_overlap_m3
    from peghole.robots.fr3 import T_FLANGE_HAND_TCP

    cube = trimesh.creation.box((0.04, 0.04, 0.04))
    T_base_part = spatial.transform_from(p=[0.5, 0.0, 0.02])
    at_cube = T_base_part @ spatial.invert(T_FLANGE_HAND_TCP)  # the TCP at the cube's centre
    inside = hand_overlap_m3(cube, T_base_part, [at_cube], 0.004)
    assert 2e-6 < inside < 0.04**3  # two fingers (2.1 x 2.8 x 5.7 cm boxes) at least partly inside
    above = spatial.transform_from(p=[0.0, 0.0, 0.2]) @ at_cube
    assert hand_overlap_m3(cube, T_base_part, [above], 0.004) == 0.0
    assert hand_overlap_m3(cube, T_base_part, [], 0.004) == 0.0


def test_the_hands_volume_over_many_poses_is_the_whole_parts_boolean():
    """insert_plan.hand_inside_many_m3 cuts the part to each box's reach once: at every pose it
    gives the volume of the whole part inside the box (manifold3d on the uncut part), to 1e-12
    relative, for poses that touch the part (> 0), graze it and clear it (0)."""
    import manifold3d
    import trimesh

    from peghole.control.insert_plan import hand_boxes, hand_inside_many_m3, part_solid

    cube = trimesh.creation.box((0.04, 0.04, 0.04))
    solid = part_solid(cube)
    poses = [spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.1 * i, 0.3 * i]), [0.002 * i, 0.0, 0.025 * i])
             for i in range(10)]
    got = hand_inside_many_m3(solid, poses, 0.004, sweep_m=0.01)
    want = []
    for T in poses:  # the direct formula: each box against the whole part
        v = 0.0
        for half, centre in hand_boxes(0.004):
            h = half + np.array([0.0, 0.0, 0.005])
            T_box = T @ spatial.transform_from(p=centre - np.array([0.0, 0.0, 0.005]))
            v += (solid ^ manifold3d.Manifold.cube(tuple(2 * h), True).transform(T_box[:3, :4])).volume()
        want.append(v)
    want = np.array(want)
    assert (want > 1e-7).sum() >= 3 and (want == 0.0).sum() >= 2  # both kinds of pose are in the set
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    assert hand_inside_many_m3(solid, [], 0.004).shape == (0,)


def test_the_hands_turn_is_the_middle_of_the_longest_free_run():
    from peghole.control.insert_plan import hand_turn_deg

    assert hand_turn_deg((60.0, 75.0, 90.0, 105.0, 120.0)) == 90.0  # zoo:bracket:0 h1: the wall at 0 deg
    assert hand_turn_deg(tuple(range(0, 180, 15))) is None and hand_turn_deg(None) is None  # any turn clears
    assert hand_turn_deg((150.0, 165.0, 0.0, 15.0, 30.0)) == 0.0  # a run through 0 (mod 180)
    assert hand_turn_deg((0.0, 15.0, 90.0, 165.0)) == 0.0  # the longer of two runs


@pytest.mark.slow
def test_the_hand_is_turned_clear_of_a_wall_beside_the_hole():
    """zoo:bracket:0 turned 90 deg on the table: the wall 12-40 mm beside its holes stands where the
    hand's wrist yaw from the IK puts the fingers (the simulated hand passes through the part: 2552
    mm³ of it inside the hand's boxes, 'inserted'); turned to the free run's middle, none."""
    from peghole.cell.registry import load

    cell = load("insert")
    job = cell.config.model_validate({"workpiece": "zoo:bracket:0", "hole": "h1", "position_error_m": 0.001,
                                      "axis_error_deg": 0.5, "seed": 0, "start": "above", "record": False,
                                      "workcell": {"clearance_m": 0.0003, "part_yaw_deg": 90.0}})
    r = cell.run(job, 0)
    assert r.success and r.hand_overlap_mm3 == 0.0
    blind = cell.run(job.model_copy(update={"hand_turn": False}), 0)  # the wrist as the IK leaves it
    assert blind.hand_overlap_mm3 > 1000.0
