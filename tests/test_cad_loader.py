"""YAML workpiece loading: round trip, every refusal, detection fallback, built-in parts."""

import itertools
import logging

import numpy as np
import pytest
import trimesh
import yaml

from peghole import spatial
from peghole.cad import builtin, load_workpiece
from peghole.cad.loader import load_yaml, save_yaml
from peghole.errors import WorkpieceError


def _write(tmp_path, doc, mesh=None, mesh_name="part.stl", yaml_name="part.yaml"):
    """Write a YAML (dict or raw text) and optionally an STL next to it; return the YAML path."""
    if mesh is not None:
        mesh.export(str(tmp_path / mesh_name))
    p = tmp_path / yaml_name
    p.write_text(doc if isinstance(doc, str) else yaml.safe_dump(doc))
    return p


def _plate_mm():
    """A 100 x 80 x 10 mm plate with one 8 mm through hole at the origin, in mm."""
    box = trimesh.creation.box((100, 80, 10), spatial.transform_from(p=[0, 0, -5]))
    drill = trimesh.creation.cylinder(radius=4, height=14, sections=48)
    return trimesh.boolean.difference([box, drill], engine="manifold")


HOLE_MM = {"name": "a", "center": [0, 0, 0], "axis": [0, 0, 1], "diameter": 8, "depth": 10}


def _doc(**over):
    d = {"mesh": "part.stl", "units": "mm", "holes": [dict(HOLE_MM)]}
    d.update(over)
    return {k: v for k, v in d.items() if v is not None}


@pytest.mark.parametrize("part", ["panel", "plate"])
def test_round_trip_mm(tmp_path, part):
    wp = builtin.BUILTIN[part]()
    path = save_yaml(wp, tmp_path / f"{part}.yaml")
    assert (tmp_path / f"{part}.stl").is_file()
    assert yaml.safe_load(path.read_text())["units"] == "mm"
    back = load_yaml(path)
    assert back.name == wp.name
    assert np.allclose(back.approach, wp.approach)
    assert [h.name for h in back.holes] == [h.name for h in wp.holes]
    for a, b in zip(wp.holes, back.holes):
        assert np.allclose(a.center, b.center, atol=1e-6, rtol=0)
        assert np.allclose(a.axis, b.axis, atol=1e-6, rtol=0)
        assert abs(a.diameter - b.diameter) < 1e-6 and abs(a.depth - b.depth) < 1e-6
    assert np.allclose(back.mesh.extents, wp.mesh.extents, atol=1e-6)
    assert back.mesh.volume == pytest.approx(wp.mesh.volume, rel=1e-4)


def test_round_trip_metres_and_custom_mesh_name(tmp_path):
    wp = builtin.plate()
    path = save_yaml(wp, tmp_path / "p.yaml", mesh_filename="meshes/plate_m.stl", units="m")
    assert (tmp_path / "meshes" / "plate_m.stl").is_file()
    back = load_yaml(path)
    assert np.allclose([h.center for h in back.holes], [h.center for h in wp.holes], atol=1e-6)
    assert back.extent == pytest.approx(0.18, abs=1e-6)


def test_minimal_yaml_loads_in_metres(tmp_path):
    wp = load_yaml(_write(tmp_path, _doc(approach=[0, 0, 2]), _plate_mm()))
    assert wp.name == "part"  # default: the file stem
    assert wp.extent == pytest.approx(0.100, abs=1e-9)
    h = wp.hole("a")
    assert h.diameter == pytest.approx(0.008) and h.depth == pytest.approx(0.010)
    assert np.allclose(wp.approach, [0, 0, 1])


def test_missing_yaml_file(tmp_path):
    with pytest.raises(WorkpieceError, match="not found"):
        load_yaml(tmp_path / "nope.yaml")


def test_missing_mesh_file(tmp_path):
    with pytest.raises(WorkpieceError, match=r"part\.yaml.*nothere\.stl not found"):
        load_yaml(_write(tmp_path, _doc(mesh="nothere.stl")))


@pytest.mark.parametrize("content", [b"", b"this is not a mesh at all"])
def test_unreadable_or_empty_mesh(tmp_path, content):
    (tmp_path / "part.stl").write_bytes(content)
    with pytest.raises(WorkpieceError, match="no triangle"):
        load_yaml(_write(tmp_path, _doc()))


def test_point_cloud_mesh_is_refused(tmp_path):
    (tmp_path / "part.obj").write_text("v 0 0 0\nv 100 0 0\nv 0 80 0\n")
    with pytest.raises(WorkpieceError, match="no triangles"):
        load_yaml(_write(tmp_path, _doc(mesh="part.obj")))


def test_scene_with_several_meshes_is_merged(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(_plate_mm())
    scene.add_geometry(trimesh.creation.box((10, 10, 10)), transform=spatial.transform_from(p=[0, 60, 0]))
    scene.export(str(tmp_path / "part.glb"))
    wp = load_yaml(_write(tmp_path, _doc(mesh="part.glb")))
    assert wp.mesh.bounds[1][1] == pytest.approx(0.065, abs=1e-6)


@pytest.mark.parametrize("units, word", [(None, "units: mm"), ("inch", "units: mm"), ("cm", "units: m")])
def test_units_missing_or_invalid(tmp_path, units, word):
    doc = _doc()
    doc.pop("units")
    if units is not None:
        doc["units"] = units
    with pytest.raises(WorkpieceError, match=r"part\.yaml") as e:
        load_yaml(_write(tmp_path, doc, _plate_mm()))
    assert "units" in str(e.value) and word in str(e.value)


def test_typo_key_is_refused(tmp_path):
    doc = _doc()
    doc["hole"] = doc.pop("holes")
    with pytest.raises(WorkpieceError, match="hole: unknown key"):
        load_yaml(_write(tmp_path, doc, _plate_mm()))
    doc = _doc()
    doc["holes"][0]["diamter"] = 8
    with pytest.raises(WorkpieceError, match=r"holes\.0\.diamter: unknown key"):
        load_yaml(_write(tmp_path, doc, _plate_mm()))


def test_bad_yaml_syntax_and_shape(tmp_path):
    with pytest.raises(WorkpieceError, match="YAML"):
        load_yaml(_write(tmp_path, "mesh: [unclosed\n"))
    with pytest.raises(WorkpieceError, match="mapping"):
        load_yaml(_write(tmp_path, "- just\n- a list\n"))
    doc = _doc()
    doc["holes"][0]["diameter"] = -8
    with pytest.raises(WorkpieceError, match="diameter"):
        load_yaml(_write(tmp_path, doc, _plate_mm()))


@pytest.mark.parametrize("axis, word", [([0, 0, 0], "zero"), ([0, 0, 10], "not 1"), ([0, 3, 4], r"0\.6")])
def test_bad_axis_names_file_and_hole(tmp_path, axis, word):
    doc = _doc()
    doc["holes"][0]["axis"] = axis
    with pytest.raises(WorkpieceError, match=word) as e:
        load_yaml(_write(tmp_path, doc, _plate_mm()))
    assert "part.yaml" in str(e.value) and "'a'" in str(e.value)


def test_hole_centre_off_the_mesh(tmp_path):
    doc = _doc()
    doc["holes"][0]["center"] = [0, 0, 30]  # 30 mm above the top face
    with pytest.raises(WorkpieceError, match=r"'a'.*from the mesh surface"):
        load_yaml(_write(tmp_path, doc, _plate_mm()))
    # the centre lies in the opening: ~4 mm (the radius) from the nearest surface, accepted;
    # 2 mm above the entry face is also within 0.5 * d + 2 mm
    doc["holes"][0]["center"] = [0, 0, 1.5]
    assert load_yaml(_write(tmp_path, doc, _plate_mm())).hole("a").center[2] == pytest.approx(0.0015)


def test_mm_part_declared_in_metres(tmp_path):
    with pytest.raises(WorkpieceError, match="units: mm") as e:
        load_yaml(_write(tmp_path, _doc(units="m"), _plate_mm()))
    assert "100 m" in str(e.value)


def test_metre_part_declared_in_mm(tmp_path):
    mesh = _plate_mm().apply_scale(1e-3)  # 0.1 units wide
    with pytest.raises(WorkpieceError, match="units: m`"):
        load_yaml(_write(tmp_path, _doc(units="mm"), mesh))


def test_duplicate_hole_names(tmp_path):
    doc = _doc()
    doc["holes"] = [dict(HOLE_MM), dict(HOLE_MM)]
    with pytest.raises(WorkpieceError, match=r"part\.yaml.*duplicate"):
        load_yaml(_write(tmp_path, doc, _plate_mm()))


@pytest.mark.parametrize("holes", [None, []])
def test_no_holes_falls_back_to_detection(tmp_path, caplog, holes):
    wp = builtin.plate()
    path = save_yaml(wp, tmp_path / "plate.yaml")
    doc = yaml.safe_load(path.read_text())
    if holes is None:
        doc.pop("holes")
    else:
        doc["holes"] = holes
    path.write_text(yaml.safe_dump(doc))
    with caplog.at_level(logging.WARNING, logger="peghole.cad.loader"):
        back = load_yaml(path)
    assert "detected 3" in caplog.text
    assert [h.name for h in back.holes] == ["hole1", "hole2", "hole3"]
    for a, b in zip(wp.holes, back.holes):  # plate holes are already sorted by x
        assert np.linalg.norm(a.center - b.center) < 1e-5
        assert b.diameter == pytest.approx(a.diameter, abs=1e-5)


def test_no_holes_and_none_detected(tmp_path):
    box = trimesh.creation.box((100, 80, 10))
    with pytest.raises(WorkpieceError, match="no holes"):
        load_yaml(_write(tmp_path, _doc(holes=None), box))


def test_load_workpiece_builtin_and_yaml(tmp_path):
    wp = load_workpiece("panel")
    assert wp.name == "panel" and len(wp.holes) == 3
    path = save_yaml(builtin.plate(), tmp_path / "plate.yaml")
    assert load_workpiece(str(path)).name == "plate"


def test_builtin_panel_geometry():
    wp = builtin.panel()
    assert wp.mesh.is_watertight and wp.mesh.volume > 0
    ext = wp.mesh.extents
    assert ext[0] == pytest.approx(0.400, abs=0.002) and ext[1] == pytest.approx(0.300, abs=0.002)
    assert sorted(round(h.diameter * 1e3, 6) for h in wp.holes) == [10, 12, 14]
    for a, b in itertools.combinations(wp.holes, 2):
        assert 15 <= np.degrees(spatial.angle_between(a.axis, b.axis)) <= 30, (a.name, b.name)
    # every annotated centre sits in its opening: its rim is about one radius away
    d = wp.distance_to_surface(np.array([h.center for h in wp.holes]))
    assert np.all(np.abs(d - [0.5 * h.diameter for h in wp.holes]) < 0.5e-3)


def _seam_split_obj(mesh: trimesh.Trimesh, path) -> None:
    """Write ``mesh`` as an OBJ the way exporters with UV/normal seams do: every face has its own
    three vertices, texture coordinates and a per-face normal (no vertex is shared)."""
    lines = []
    for k, (tri, n) in enumerate(zip(mesh.triangles, mesh.face_normals)):
        lines += [f"v {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}" for p in tri]
        lines += [f"vt {0.1 * j:.3f} {0.01 * (k % 97):.3f}" for j in range(3)]
        lines.append(f"vn {n[0]:.6f} {n[1]:.6f} {n[2]:.6f}")
        a = 3 * k + 1
        lines.append(f"f {a}/{a}/{k + 1} {a + 1}/{a + 1}/{k + 1} {a + 2}/{a + 2}/{k + 1}")
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("fmt", ["obj", "ply", "stl", "glb"])
def test_seam_split_mesh_is_welded_and_its_holes_detected(tmp_path, fmt):
    """A seam-split mesh (no shared vertex) loads as one watertight solid, and detection finds
    the same holes, to 1e-6 m, as on the original STL."""
    wp = builtin.plate()
    mesh_mm = wp.mesh.copy()
    mesh_mm.apply_scale(1e3)
    soup = trimesh.Trimesh(mesh_mm.triangles.reshape(-1, 3), np.arange(3 * len(mesh_mm.faces)).reshape(-1, 3),
                           process=False)
    path = tmp_path / f"part.{fmt}"
    if fmt == "obj":
        _seam_split_obj(mesh_mm, path)
        raw = trimesh.load(str(path), process=True, force="mesh")
        assert raw.body_count > 100  # loaded as trimesh would by default: a thousand pieces, no holes
    elif fmt == "glb":
        trimesh.Scene(soup).export(str(path))
    else:
        soup.export(str(path))
    loaded = load_yaml(_write(tmp_path, _doc(mesh=path.name, holes=None)))
    assert loaded.mesh.is_watertight and loaded.mesh.body_count == 1
    assert loaded.mesh.volume == pytest.approx(wp.mesh.volume, rel=1e-5)
    reference = load_yaml(_write(tmp_path, _doc(mesh="ref.stl", holes=None), mesh=mesh_mm, mesh_name="ref.stl",
                                 yaml_name="ref.yaml"))
    assert len(loaded.holes) == len(reference.holes) == 3
    for a, b in zip(loaded.holes, reference.holes):
        assert np.allclose(a.center, b.center, atol=1e-6) and abs(a.diameter - b.diameter) < 1e-6
        assert abs(a.depth - b.depth) < 1e-6
