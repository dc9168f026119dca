"""The procedural part zoo: every family for a few seeds, its holes where the mesh has them
(detection agrees), the stated size ranges, determinism, STEP export, and zoo names through
load_workpiece and the CLI."""

import numpy as np
import pytest

from peghole.cad import load_workpiece, zoo
from peghole.cad.detect import detect_holes
from peghole.errors import WorkpieceError

SEEDS = (0, 1, 2, 3)
#: (largest side, smallest side, height) ranges per family in mm, from the module docstring
SIZE_MM = {"plate": ((80, 200), (3, 12)), "block": ((50, 100), (20, 50)), "bracket": ((80, 140), (40, 80)),
           "insert": ((30, 60), (10, 25)), "panel": ((300, 600), (18, 35))}


@pytest.mark.parametrize("family", zoo.FAMILIES)
@pytest.mark.parametrize("seed", SEEDS)
def test_holes_are_where_the_mesh_has_them(family, seed):
    wp = load_workpiece(f"zoo:{family}:{seed}")
    assert wp.name == f"zoo:{family}:{seed}"
    assert wp.mesh.is_watertight and wp.mesh.body_count == 1 and wp.mesh.volume > 0
    found = detect_holes(wp.mesh, wp.approach)
    assert len(found) == len(wp.holes) >= 1
    for h in wp.holes:
        d = min(found, key=lambda g: np.linalg.norm(g.center - h.center))
        assert np.linalg.norm(d.center - h.center) < 1e-6, h.name
        assert d.axis @ h.axis > 1 - 1e-9
        assert abs(d.diameter - h.diameter) < 1e-6 and abs(d.depth - h.depth) < 1e-6
        assert d.through == h.through
        assert 0.003 - 1e-9 <= h.diameter <= 0.040 + 1e-9
    (lo, hi), (zlo, zhi) = SIZE_MM[family]
    ext = wp.mesh.extents * 1e3
    assert lo - 1e-6 <= ext[:2].max() <= hi + 1e-6 and zlo - 1e-6 <= ext[2] <= zhi + 1e-6, ext


def test_a_part_is_a_pure_function_of_family_and_seed():
    a, b = zoo.part("plate", 7), zoo.part("plate", 7)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and np.array_equal(a.mesh.faces, b.mesh.faces)
    assert [h.center.tolist() for h in a.holes] == [h.center.tolist() for h in b.holes]
    c = zoo.part("plate", 8)
    assert not np.allclose(a.mesh.extents, c.mesh.extents)


def test_families_cover_through_and_blind_and_the_size_range():
    parts = [zoo.part(f, s) for f in zoo.FAMILIES for s in range(6)]
    kinds = {h.through for p in parts for h in p.holes}
    assert kinds == {True, False}
    d = [h.diameter for p in parts for h in p.holes]
    assert min(d) < 0.006 and max(d) > 0.030
    ext = [p.extent for p in parts]
    assert min(ext) < 0.060 and max(ext) > 0.450
    plates = [zoo.part("plate", s).mesh.extents[2] for s in range(12)]
    assert min(plates) < 0.006 and max(plates) > 0.009


def test_bracket_holes_lie_beside_its_wall():
    for s in SEEDS:
        wp = zoo.part("bracket", s)
        top = wp.mesh.bounds[1]
        assert top[2] > 0.030  # the wall stands 40-80 mm above the base
        wall_y = wp.mesh.bounds[1][1]
        for h in wp.holes:
            gap = wall_y - h.center[1] - 0.5 * h.diameter
            assert 0.005 < gap < 0.060, (s, h.name, gap)


@pytest.mark.parametrize("spec, word", [("zoo:plate", "zoo:FAMILY:SEED"), ("zoo:plate:x", "zoo:FAMILY:SEED"),
                                        ("zoo:gear:1", "no family 'gear'")])
def test_bad_zoo_names(spec, word):
    with pytest.raises(WorkpieceError, match=word):
        load_workpiece(spec)


def test_export_yaml_mesh_and_step_round_trip(tmp_path):
    pytest.importorskip("OCP")
    out = zoo.export("block", 2, tmp_path)
    assert {"yaml", "mesh", "step"} <= set(out)
    wp = zoo.part("block", 2)
    for back in (load_workpiece(str(out["yaml"])), load_workpiece(str(out["step"]))):
        assert len(back.holes) == len(wp.holes)
        for h in wp.holes:
            g = min(back.holes, key=lambda g: np.linalg.norm(g.center - h.center))
            assert np.linalg.norm(g.center - h.center) < 1e-6 and abs(g.diameter - h.diameter) < 1e-6
            assert abs(g.depth - h.depth) < 1e-6 and g.through == h.through
        assert back.mesh.volume == pytest.approx(wp.mesh.volume, rel=1e-4)


@pytest.mark.slow
def test_cli_insert_into_a_zoo_part(tmp_path):
    """`peghole insert --workpiece zoo:plate:2` (a 5.5 mm plate): inserted through its thickness."""
    import json

    from typer.testing import CliRunner

    from peghole.cli import app

    out = tmp_path / "r.json"
    res = CliRunner().invoke(app, ["insert", "--workpiece", "zoo:plate:2", "--hole", "h3", "--position-error-mm", "1",
                                   "--json", str(out), "--out", str(tmp_path / "run")])
    assert res.exit_code == 0, res.output
    r = json.loads(out.read_text())
    assert r["success"] and 4.4 <= r["holes"][0]["extra"]["depth_mm"] <= 5.6  # the one result schema


def test_cli_cad_zoo_writes_the_part_and_refuses_a_bad_family(tmp_path):
    from typer.testing import CliRunner

    from peghole.cli import app

    r = CliRunner().invoke(app, ["cad", "zoo", "insert", "2", "--out", str(tmp_path), "--no-step"])
    assert r.exit_code == 0, r.output
    assert "zoo:insert:2" in r.output and (tmp_path / "insert_2.yaml").is_file() and (tmp_path / "insert_2.stl").is_file()
    back = load_workpiece(str(tmp_path / "insert_2.yaml"))
    assert [h.through for h in back.holes] == [h.through for h in zoo.part("insert", 2).holes]
    r = CliRunner().invoke(app, ["cad", "zoo", "gear", "1", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "no family 'gear'" in r.output
