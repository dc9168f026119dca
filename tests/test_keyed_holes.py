"""Keyed round bores in the arm cell's parts (issue #17): the zoo draws them, the mesh and the STEP
reader find the slot, the YAML states it, the rim fit leaves it out, the insert cell turns the
peg's rib into it."""

import importlib.util
import math

import numpy as np
import pytest

from peghole.cad import load_workpiece, zoo
from peghole.cad.detect import detect_holes
from peghole.errors import WorkpieceError

KEYED = [("block", 200), ("block", 214), ("insert", 212)]  # 1, 2 and 1 keyed bores
needs_ocp = pytest.mark.skipif(importlib.util.find_spec("OCP") is None, reason="OpenCascade not installed")


def _match(found, holes):
    return [(h, min(found, key=lambda g: np.linalg.norm(g.center - h.center))) for h in holes]


def _assert_key(h, g, tol_m):
    assert g.key is not None, (h.name, "the slot was not found")
    assert np.allclose(g.key, h.key, atol=tol_m), (g.key, h.key)
    assert math.degrees(math.acos(min(1.0, float(h.x_axis @ g.x_axis)))) < 0.1
    assert g.depth == pytest.approx(h.depth, abs=tol_m)  # the slot's sides are not taken for a rim


def test_the_zoo_keys_round_bores_from_its_keyed_seeds_on_and_not_before():
    keyed = [h for f, s in KEYED for h in zoo.part(f, s).holes if h.key is not None]
    assert len(keyed) == 4 and all(h.symmetry == 1 and 0 < h.key[0] < h.diameter for h in keyed)
    assert all(h.key is None for s in range(100, 120) for h in zoo.part("block", s).holes)
    assert zoo.part("block", 200).mesh.is_watertight


@pytest.mark.parametrize("family, seed", KEYED)
def test_a_keyed_bore_is_detected_from_the_mesh_with_its_slot(family, seed):
    wp = zoo.part(family, seed)
    found = detect_holes(wp.mesh)
    assert len(found) == len(wp.holes)
    for h, g in _match(found, wp.holes):
        assert np.linalg.norm(g.center - h.center) < 1e-6 and g.shape == h.shape
        if h.key is None:
            assert g.key is None
        else:  # the tessellated bore's circle is its circumscribed one: the slot's reach within 0.01 mm
            _assert_key(h, g, 1e-5)


@needs_ocp
def test_a_keyed_bore_is_read_from_step_with_its_slot(tmp_path):
    wp = zoo.part("block", 214)
    step = zoo.export("block", 214, tmp_path)["step"]
    found = load_workpiece(str(step)).holes
    assert len(found) == len(wp.holes)
    for h, g in _match(found, wp.holes):
        if h.key is not None:
            _assert_key(h, g, 1e-6)


def test_a_keyed_bore_round_trips_through_yaml_and_bad_keys_are_refused(tmp_path):
    wp = zoo.part("block", 200)
    back = load_workpiece(str(zoo.export("block", 200, tmp_path, step=False)["yaml"]))
    for h, g in _match(back.holes, wp.holes):
        assert (g.key is None) == (h.key is None)
        if h.key is not None:
            _assert_key(h, g, 1e-9)
    base = "mesh: block_200.stl\nunits: mm\nholes:\n  - {name: k, center: [14.1, -7.7, 0], axis: [0, 0, 1], " \
           "diameter: 12.3, depth: 18.1"
    for extra, match in ((", key: [3.2, 1.8]", "needs the key's direction"),
                         (", yaw_deg: 30", "yaw_deg given for a round hole"),
                         (", key: [13, 1.8], yaw_deg: 0", "width below the diameter"),
                         (", shape: square, size: [8, 8], key: [3, 1]", "key slot is for a round bore")):
        y = tmp_path / "bad.yaml"
        y.write_text(base.replace("diameter: 12.3, ", "") + extra + "}\n" if "square" in extra else base + extra + "}\n")
        with pytest.raises(WorkpieceError, match=match):
            load_workpiece(str(y))
    y.write_text(base + ", key: [3.2, 1.8], yaw_deg: 9}\n")
    k = load_workpiece(str(y)).holes[0]
    assert k.key == pytest.approx((0.0032, 0.0018)) and math.degrees(math.atan2(k.x_axis[1], k.x_axis[0])) == \
        pytest.approx(9.0)


def test_the_rim_fit_of_a_keyed_bore_leaves_the_slot_out():
    """The localize cell, perception alone: both keyed bores of zoo:block:214 measured on their
    rims, 0.37 and 0.36 mm off; with the slot's drops taken for the circle's (3 and 2.1 mm
    beyond the radius) they were 1.06 and 0.74 mm off, pulled towards the key."""
    from peghole.cell.localize_job import localize_trial
    from peghole.config import LocalizeJob

    job = LocalizeJob.model_validate({"seed": 214, "scene": {"workpiece": "zoo:block:214"},
                                      "camera_pose": {"hand_eye": {"translation_m": 0.0, "rotation_deg": 0.0}}})
    keyed = [h for h in localize_trial(job).report["holes"] if h["name"] in ("h1", "h3")]
    assert all(h["source"] == "rim" for h in keyed) and max(h["error_mm"] for h in keyed) < 0.6, keyed


@pytest.mark.slow
def test_the_insert_cell_turns_the_rib_into_the_slot_and_a_wrong_key_is_retracted_from():
    from peghole.cell.registry import load

    cell = load("insert")

    def run(yaw_deg, seed):
        cfg = {"workpiece": "zoo:block:200", "hole": "h1", "position_error_m": 0.001, "axis_error_deg": 0.5,
               "yaw_error_deg": yaw_deg, "seed": seed, "start": "above", "record": False,
               "workcell": {"clearance_m": 0.0002, "grasp": {"offset_m": 0.0005, "tilt_deg": 0.5}}}
        return cell.run(cell.config.model_validate(cfg), seed)

    ok = run(0.0, 1)  # 14 mm in: the rib is in the slot (it cannot pass the face), within the slot's play
    assert ok.success and ok.depth_mm > 13.5 and abs(ok.key_misalignment_deg) < 4.0  # 0.2 mm a side + the bore's
    wrong = run(30.0, 1)  # the rib 30 deg off the slot: it sits on the face, the search gives up
    assert not wrong.success and wrong.out_of_contact and wrong.depth_mm < 0.0


def test_a_keyed_bore_states_no_yaw_sigma_of_its_own():
    """Its yaw is the CAD's through the pose (the rim fit measures no yaw of a round bore); the
    square transfer's 2 deg, stated for it, widened the sweep and cost more than it found."""
    from peghole.config import HoleMeasureConfig
    from peghole.perception.holes import cad_yaw_sigma

    keyed, plain = zoo.part("block", 200).holes
    square = next(h for h in zoo.part("block", 111).holes if h.shape == "square")
    cfg = HoleMeasureConfig()
    assert cad_yaw_sigma(keyed, cfg) is None and cad_yaw_sigma(plain, cfg) is None and cad_yaw_sigma(square, cfg) == 2.0


@pytest.mark.slow
def test_a_key_far_round_the_wrist_is_taken_turned_in_the_hand_and_goes_in():
    """zoo:insert:217's key points at -126 deg: held as grasped, joint 7 would go past 120 deg and
    press against its limit (5 of 18 inserted, 'excessive_moment' at ~3.6 N of contact force);
    the peg is taken turned by 180 deg instead, as plug A is (the plug cell's rule, one helper).
    Without the turn this trial fails: excessive_moment (3.04 N·m > 3.0 N·m in search)."""
    from peghole.cell.insert_job import keyed_grasp_turn
    from peghole.cell.registry import load
    from peghole.sim.randomize import resting_pose
    from peghole.sim.workcell import WorkcellConfig, estimated_hole

    cfg = WorkcellConfig()
    T_nom = cfg.grasp.nominal_T_flange_tip()

    def est(family, seed):
        wp = zoo.part(family, seed)
        T = resting_pose(wp, cfg.part_xy_m, np.radians(cfg.part_yaw_deg), cfg.table_z_m)
        return estimated_hole(wp.holes[0], T, 0.0, 0.0, np.random.default_rng(0))

    turn = keyed_grasp_turn(T_nom, est("insert", 217), 0.06)
    assert turn is not None and np.allclose(turn[:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-12)
    assert keyed_grasp_turn(T_nom, est("block", 200), 0.06) is None  # the key at 9 deg: held as grasped
    assert keyed_grasp_turn(T_nom, est("block", 100), 0.06) is None  # no key
    cell = load("insert")
    r = cell.run(cell.config.model_validate({  # benchmarks/shapes.py's keyed trial 14 at 0.2 mm (seed 1)
        "workpiece": "zoo:insert:217", "hole": "h1", "position_error_m": 1.760217969505058e-3,
        "axis_error_deg": 0.5128119648932715, "yaw_error_deg": 1.5192842868881753, "yaw_sigma_deg": 2.0,
        "seed": 100017, "start": "above", "record": False,
        "workcell": {"clearance_m": 0.2030289322753694e-3, "friction": 0.2197711553318778,
                     "grasp": {"offset_m": 0.07058663374363566e-3, "tilt_deg": 0.06977131551105031}}}), 100017)
    assert r.success and r.depth_mm > 11.0 and abs(r.key_misalignment_deg) < 4.0, r.failure_reason


@pytest.mark.slow
def test_the_cycle_takes_a_keyed_peg_turned_and_inserts_it():
    """The whole assembly on zoo:insert:217 (seed 0, the defaults of `peghole run`): its key at
    -126 deg; with the peg taken from the rack as held, the wrist turn drove it into the part
    ('unexpected_contact 171.8 N during approach'); taken turned by 180 deg, both holes go in."""
    from peghole.cell.cycle import run_cycle
    from peghole.cell.cycle_config import CycleJob

    m = run_cycle(CycleJob(scene={"workpiece": "zoo:insert:217"}, seed=0)).metrics()
    holes = {h["name"]: h for h in m["holes"]}
    assert holes["h1"]["inserted"] and holes["h2"]["inserted"], holes
    assert holes["h1"]["yaw_error_deg"] < 1.0 and holes["h1"]["error_mm"] < 1.0, holes["h1"]
