"""The keyed bore and plug (issue #22): the slot in MuJoCo's hole module, the skill's turn onto
the key (symmetry 1), the plug going in with the key aligned and jamming with it 30 deg off."""

import numpy as np
import pytest

from peghole import spatial
from peghole.cad.workpiece import Hole
from peghole.errors import WorkpieceError
from peghole.sim.modules import HoleModuleGeometry

R, KW, KD = 0.00975, 0.003, 0.0015  # plug B's bore radius and key slot (cad/plugs.py)


def _solid(boxes, p):
    """True where ``p`` (3,) lies inside one of the module's oriented boxes."""
    for half, c, Rb in boxes:
        q = Rb.T @ (p - c)
        if np.all(np.abs(q) <= half):
            return True
    return False


def test_keyed_module_has_the_slot_and_is_closed_elsewhere():
    g = HoleModuleGeometry(radius=R, depth=0.018, key=(KW, KD))
    boxes = g.ring_boxes()
    z = -0.005
    assert not _solid(boxes, np.array([R + 0.5 * KD, 0.0, z]))  # the slot is open
    assert not _solid(boxes, np.array([R + KD - 0.0001, 0.5 * KW - 0.0001, z]))  # to its corner
    assert _solid(boxes, np.array([R + KD + 0.0003, 0.0, z]))  # its back wall
    assert _solid(boxes, np.array([R + 0.5 * KD, 0.5 * KW + 0.0002, z]))  # its side walls
    assert _solid(boxes, np.array([R + 0.5 * KD, -0.5 * KW - 0.0002, z]))
    # 0.3 mm beyond the bore wall all round: solid except in the slot's 3 mm (about +-8.6 deg at 10 mm)
    th = np.radians(np.arange(0.0, 360.0, 1.0))
    ring = np.column_stack([(R + 0.0003) * np.cos(th), (R + 0.0003) * np.sin(th), np.full(len(th), z)])
    free = np.array([not _solid(boxes, p) for p in ring])
    in_slot = (np.abs(ring[:, 1]) < 0.5 * KW) & (ring[:, 0] > 0)
    assert np.array_equal(free, in_slot)
    # nothing intrudes into the bore: 0.05 mm inside its wall is free all round
    inner = np.column_stack([(R - 0.00005) * np.cos(th), (R - 0.00005) * np.sin(th), np.full(len(th), z)])
    assert not any(_solid(boxes, p) for p in inner)


def test_keyed_hole_has_symmetry_one_and_the_wrist_turns_the_whole_way():
    from peghole.cad.plugs import bore_hole
    from peghole.control.search import yaw_match

    h = bore_hole()
    assert h.symmetry == 1 and h.key == (KW, KD) and np.allclose(h.x_axis, [0, 1, 0])
    T = spatial.transform_from_rotvec([0.0, 0.0, 0.7], [0.4, 0.1, 0.0])
    assert np.allclose(h.transformed(T).x_axis, spatial.rotate(T, [0, 1, 0])) and h.transformed(T).key == h.key
    n = np.array([0.0, 0.0, -1.0])
    x_key = spatial.rotvec_to_matrix(n * np.radians(170.0)) @ np.array([1.0, 0.0, 0.0])
    assert np.degrees(yaw_match([1, 0, 0], x_key, n, 1)) == pytest.approx(170.0)  # not wrapped to -10 (a rect)
    assert np.degrees(yaw_match([1, 0, 0], x_key, n, 2)) == pytest.approx(-10.0)
    with pytest.raises(WorkpieceError, match="x_axis"):
        Hole("k", np.zeros(3), np.array([0, 0, 1.0]), 0.01, 0.01, key=(0.002, 0.001))
    with pytest.raises(WorkpieceError, match="only a round bore"):
        Hole.prismatic("k", np.zeros(3), np.array([0, 0, 1.0]), (0.01, 0.01), 0.01, key=(0.002, 0.001))


def _mate(yaw_deg: float, key_error_deg: float, search_timeout_s: float = 10.0):
    from peghole.cad.plugs import bore_hole
    from peghole.cell.plug_job import PlugJob, mate

    T = spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, np.radians(yaw_deg)]), [0.5, 0.05, 0.0])
    h = bore_hole()
    job = PlugJob(key_error_deg=key_error_deg)
    job.skill.search.timeout_s = search_timeout_s
    return mate(job, T, spatial.apply(T, h.center[None])[0], spatial.rotate(T, h.axis),
                np.random.default_rng(0))


@pytest.mark.slow
def test_keyed_plug_inserts_with_the_key_aligned_and_jams_30_deg_off():
    """Measured (commit of this test): B at 40 deg, the key handed right: inserted 8.97 mm deep,
    rib 0.03 deg from the slot, the wrist turned -30 deg; at 170 deg A is taken turned in the hand
    and goes in (rib 0.08 deg); the key 30 deg off: the rib sits on the rim, 29.8 deg off, the
    search times out. Sweep of the key error at 40 deg (the rotation search at its +-3 deg):
    -1, 2 and 4 deg go in (rib 1.0 / 0.9 /
    2.1 deg off, within the slot's play), -2, -4, +-5, +-10, -30 deg jam (docs, issue #22)."""
    ok = _mate(40.0, 0.0)
    assert ok["success"] and ok["key_aligned"], ok["failure_reason"]
    assert abs(ok["key_misalignment_deg"]) < 1.0 and ok["depth_mm"] > 7.0
    assert abs(ok["wrist_turn_deg"]) == pytest.approx(30.0, abs=0.5)  # the approach turned the peg onto the key
    turned = _mate(170.0, 0.0)
    assert turned["grasp_turned"] and turned["success"] and abs(turned["key_misalignment_deg"]) < 1.0
    bad = _mate(40.0, 30.0, search_timeout_s=3.0)  # (the 10 s default jams the same, 30 deg off: 7 s more to wait)
    assert not bad["success"] and not bad["key_aligned"]
    # the rib never reached the slot (its play is ~2 deg): 29.8 deg off from a 3 mm standoff, 27.1 deg from 5 mm
    assert abs(bad["key_misalignment_deg"]) > 20.0


@pytest.mark.slow
def test_distractors_become_static_obstacles_in_the_workcell():
    """A 30 mm box beside B in MuJoCo: its hull collides with the robot (hand, fingers, peg) and
    sits where the scene put it."""
    import mujoco
    import trimesh

    from peghole.cad.plugs import plug_b
    from peghole.sim.modules import ROBOT_BIT, WORK_BIT
    from peghole.sim.workcell import Workcell

    box = trimesh.creation.box((0.03, 0.02, 0.03))
    T_box = spatial.transform_from(p=[0.56, 0.0, 0.015])
    cell = Workcell(plug_b(), "bore", obstacles=[("box_0", box, T_box)])
    g = cell.model.geom("obstacle0")
    assert g.contype[0] == WORK_BIT and g.conaffinity[0] == ROBOT_BIT
    mujoco.mj_forward(cell.model, cell.data)
    assert np.allclose(cell.data.geom_xpos[g.id], [0.56, 0.0, 0.015], atol=1e-3)  # the hull's centre


def test_plug_as_rib_stays_sharp_whatever_the_workcell_section_sets():
    """The arm cell's keyed pegs have a chamfered rib (workcell.key_chamfer_m 0.5 mm); plug A's is
    sharp as measured, also when a job's workcell section sets other fields, unless it says so."""
    from peghole.cell.plug_job import PlugJob

    assert PlugJob().workcell.key_chamfer_m == 0.0
    assert PlugJob.model_validate({"workcell": {"clearance_m": 0.0003}}).workcell.key_chamfer_m == 0.0
    assert PlugJob.model_validate({"workcell": {"key_chamfer_m": 0.0005}}).workcell.key_chamfer_m == 0.0005
    assert PlugJob.model_validate(PlugJob().model_dump()).workcell.key_chamfer_m == 0.0
