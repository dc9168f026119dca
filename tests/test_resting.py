"""Stable resting poses (issue #17: any face may be up): the faces a part can lie on, the face a
part YAML names, the part placed on it in the simulated world, a hole under the part refused."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
import yaml

from peghole import spatial
from peghole.cad import zoo
from peghole.cad.loader import load_yaml, save_yaml
from peghole.cad.resting import opens_towards_table, resolve_face, rest_rotation, stable_poses
from peghole.cad.workpiece import Hole, Workpiece
from peghole.errors import WorkpieceError
from peghole.sim.randomize import anywhere_placement, resting_pose


def _check_pose(mesh: trimesh.Trimesh, p) -> None:
    """The rest transform puts the normal straight down, the lowest point on z = 0, and the centre
    of mass above the support polygon (inside it by the margin)."""
    R = p.T_rest_part[:3, :3]
    np.testing.assert_allclose(R @ p.normal, [0, 0, -1], atol=1e-9)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    V = spatial.apply(p.T_rest_part, np.asarray(mesh.vertices))
    assert abs(V[:, 2].min()) < 1e-9
    com = spatial.apply(p.T_rest_part, np.asarray(mesh.center_mass)[None])[0]
    assert com[2] > 0 and p.margin_m > 0 and p.support_area_m2 > 0


def test_a_box_rests_on_its_six_faces_the_larger_ones_likelier():
    box = trimesh.creation.box((0.10, 0.07, 0.04))
    poses = stable_poses(box)
    assert sorted(p.name for p in poses) == sorted(["+x", "-x", "+y", "-y", "+z", "-z"])
    assert sum(p.probability for p in poses) == pytest.approx(1.0)
    area = {p.name: p.support_area_m2 for p in poses}
    assert area["-z"] == pytest.approx(0.10 * 0.07, rel=1e-6) and area["+x"] == pytest.approx(0.07 * 0.04, rel=1e-6)
    prob = {p.name: p.probability for p in poses}
    assert prob["+z"] == pytest.approx(prob["-z"], abs=1e-6) and prob["-z"] > prob["+y"] > prob["+x"] > 0.05
    for p in poses:
        _check_pose(box, p)
        assert p.margin_m == pytest.approx(0.5 * min(np.delete([0.10, 0.07, 0.04], int(np.argmax(np.abs(p.normal))))),
                                           abs=1e-9)


def test_a_thin_plate_has_two_dominant_faces():
    """zoo:plate:0 (196 x 93 x 9.3 mm): its two large faces, half the drops each; the edges (0.5-3 %
    of drops) are left out."""
    wp = zoo.part("plate", 0)
    poses = stable_poses(wp.mesh)
    assert [p.name for p in poses] == ["-z", "+z"] or [p.name for p in poses] == ["+z", "-z"]
    assert all(p.probability == pytest.approx(0.5, abs=0.02) for p in poses)
    for p in poses:
        _check_pose(wp.mesh, p)
    everything = stable_poses(wp.mesh, min_probability=0.0)
    assert len(everything) == 6 and sum(p.probability for p in everything[2:]) < 0.1


def test_a_bracket_rests_on_several_faces_one_of_them_tilted():
    """zoo:bracket:0 (a base plate with a wall along one edge): on its base, on the wall's back, and
    tipped over onto the wall's top edge and the base's far edge (a tilted face of the hull)."""
    wp = zoo.part("bracket", 0)
    poses = stable_poses(wp.mesh)
    assert len(poses) >= 3
    names = [p.name for p in poses]
    assert "-z" in names and "+y" in names
    tilted = [p for p in poses if p.name.startswith("face")]
    assert tilted and all(5 < np.degrees(spatial.angle_between(p.normal, [0, 0, -1])) < 175 for p in tilted)
    for p in poses:
        _check_pose(wp.mesh, p)


def test_faces_by_name_and_index_and_a_clear_refusal():
    box = trimesh.creation.box((0.10, 0.07, 0.04))
    np.testing.assert_allclose(resolve_face(box, "top"), [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(resolve_face(box, "bottom"), [0, 0, -1], atol=1e-9)
    np.testing.assert_allclose(resolve_face(box, "+x"), [1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(resolve_face(box, 0), stable_poses(box)[0].normal)
    with pytest.raises(WorkpieceError, match="not a face; give top, bottom"):
        resolve_face(box, "side")
    with pytest.raises(WorkpieceError, match="not a stable pose index"):
        resolve_face(box, 9)
    wedge = trimesh.creation.cone(0.03, 0.08, sections=32)  # a cone cannot stand on its tip
    with pytest.raises(WorkpieceError, match="cannot rest on its top face"):
        resolve_face(wedge, "top")


def test_rest_rotation_is_the_smallest_turn():
    np.testing.assert_array_equal(rest_rotation([0, 0, -1]), np.eye(3))
    R = rest_rotation([0, 0, 1])
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(R @ [1, 0, 0], [1, 0, 0], atol=1e-12)  # a half turn about x
    R = rest_rotation([1, 0, 0])
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 1, 0], atol=1e-12)  # about y, y kept


def _flipped_block(tmp_path, **yaml_extra):
    """A 100 x 60 x 20 mm block in its print orientation: a through hole and a blind hole opening
    towards -z, the CAD's top face at z = 0 facing down; approach [0, 0, -1]."""
    solid = trimesh.creation.box((0.10, 0.06, 0.02), spatial.transform_from(p=[0, 0, 0.01]))
    d1 = trimesh.creation.cylinder(0.004, 0.03, sections=64, transform=spatial.transform_from(p=[-0.025, 0, 0.01]))
    d2 = trimesh.creation.cylinder(0.003, 0.02, sections=64, transform=spatial.transform_from(p=[0.025, 0, 0.0]))
    mesh = trimesh.boolean.difference([solid, d1, d2], engine="manifold")
    holes = [Hole("t1", np.array([-0.025, 0, 0]), np.array([0, 0, -1.0]), 0.008, 0.02, through=True),
             Hole("b1", np.array([0.025, 0, 0]), np.array([0, 0, -1.0]), 0.006, 0.01, through=False)]
    path = save_yaml(Workpiece("flipped", mesh, holes, np.array([0, 0, -1.0])), tmp_path / "flipped.yaml")
    if yaml_extra:
        doc = yaml.safe_load(path.read_text()) | yaml_extra
        path.write_text(yaml.safe_dump(doc))
    return path


def test_a_part_in_print_orientation_rests_with_its_holes_up(tmp_path):
    """approach [0, 0, -1] and no resting face: the part lies on its +z face, holes up."""
    wp = load_yaml(_flipped_block(tmp_path))
    assert wp.rest_normal is None
    T = resting_pose(wp, np.array([0.5, 0.1]), 0.3, 0.02)
    V = spatial.apply(T, np.asarray(wp.mesh.vertices))
    assert V[:, 2].min() == pytest.approx(0.02, abs=1e-9)
    for h in wp.holes:
        axis = spatial.rotate(T, h.axis)
        assert axis[2] > 0.999 and not opens_towards_table(axis)
    # anywhere on any stable face: the rest normal of the drawn face points down
    rng = np.random.default_rng(3)
    ups = set()
    for _ in range(20):
        T = anywhere_placement(wp, T, rng, 0.25, 0.0, faces="any_stable")
        assert spatial.apply(T, np.asarray(wp.mesh.vertices))[:, 2].min() == pytest.approx(0.0, abs=1e-9)
        ups.add(tuple(np.round(T[:3, :3].T @ [0, 0, 1], 3)))
    assert {(0.0, 0.0, 1.0), (0.0, 0.0, -1.0)} <= ups


def test_the_yaml_names_its_resting_face(tmp_path):
    wp = load_yaml(_flipped_block(tmp_path, resting_face="bottom"))  # on its -z face: the holes face the table
    np.testing.assert_allclose(wp.rest_normal, [0, 0, -1], atol=1e-9)
    T = resting_pose(wp, np.array([0.5, 0.0]), 0.0)
    assert all(opens_towards_table(spatial.rotate(T, h.axis)) for h in wp.holes)
    wp = load_yaml(_flipped_block(tmp_path, rest_normal=[0, 0, 1]))
    np.testing.assert_allclose(wp.rest_normal, [0, 0, 1])
    back = load_yaml(save_yaml(wp, tmp_path / "again.yaml"))
    np.testing.assert_allclose(back.rest_normal, [0, 0, 1])
    with pytest.raises(WorkpieceError, match="resting_face or rest_normal, not both"):
        load_yaml(_flipped_block(tmp_path, resting_face="top", rest_normal=[0, 0, 1]))
    with pytest.raises(WorkpieceError, match="rest_normal is zero"):
        load_yaml(_flipped_block(tmp_path, rest_normal=[0, 0, 0]))
    with pytest.raises(WorkpieceError, match="not a face"):
        load_yaml(_flipped_block(tmp_path, resting_face="lid"))


def test_the_simulated_cell_lays_the_part_on_its_face(tmp_path):
    """MuJoCo's part body is a yaw on the table with the heightfield of the top as the part lies;
    the hole module sits at the true hole frame (T_base_part · T_part_hole), axis up."""
    from peghole.sim.workcell import Workcell, WorkcellConfig

    wp = load_yaml(_flipped_block(tmp_path))
    cell = Workcell(wp, "t1", WorkcellConfig(part_xy_m=(0.5, 0.05), part_yaw_deg=30.0))
    import mujoco

    m, d = cell.model, cell.data
    mujoco.mj_kinematics(m, d)
    body = m.body("hole_t1").id
    np.testing.assert_allclose(d.xpos[body], cell.T_base_hole[:3, 3], atol=1e-9)
    np.testing.assert_allclose(d.xmat[body].reshape(3, 3), cell.T_base_hole[:3, :3], atol=1e-9)
    assert cell.T_base_hole[2, 2] > 0.999 and cell.T_base_hole[2, 3] == pytest.approx(0.02, abs=1e-9)
    part = d.xmat[m.body("part").id].reshape(3, 3)
    np.testing.assert_allclose(part[:, 2], [0, 0, 1], atol=1e-12)  # the heightfield's body: a yaw only
    # the top of the heightfield is the part's top as it lies (20 mm), not its CAD z (0)
    hf = m.hfield_size[m.hfield("part_surface").id]
    geom = m.geom("part_surface").id
    assert d.geom_xpos[geom][2] + hf[2] == pytest.approx(0.02, abs=1e-4)


def test_a_hole_opening_towards_the_table_is_refused_in_the_cycle_terms():
    assert opens_towards_table([0, 0, -1]) and opens_towards_table([0.5, 0, -0.5])
    assert not opens_towards_table([0, 0, 1]) and not opens_towards_table([1, 0, 0])


def test_the_insert_cell_refuses_a_hole_under_the_part(tmp_path):
    from peghole.cell.registry import load
    from peghole.errors import InsertionRefused

    cell = load("insert")
    cfg = cell.config.model_validate({"workpiece": str(_flipped_block(tmp_path, resting_face="bottom")), "hole": "t1"})
    with pytest.raises(InsertionRefused, match="'t1' opens towards the table as the part lies"):
        cell.run(cfg, 0)
