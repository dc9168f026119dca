"""STEP/IGES import: holes from the B-rep against the built-in parts' annotations, mesh-only
detection on the tessellated STEP, hole features (blind, drill point, chamfer, countersink, side
hole, split faces), filters, units, bad input, load_workpiece dispatch and ``peghole cad inspect``."""

import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from peghole import spatial
from peghole.cad import builtin, load_workpiece
from peghole.cad.detect import detect_holes
from peghole.errors import WorkpieceError

HAVE_OCP = importlib.util.find_spec("OCP") is not None
if not HAVE_OCP and os.environ.get("CI"):  # CI installs the cad extra: never skip there
    raise RuntimeError("OpenCascade (cadquery-ocp-novtk, the `cad` extra) is not installed in CI")
needs_ocp = pytest.mark.skipif(not HAVE_OCP, reason="OpenCascade not installed (pip install -e '.[cad]')")

READBACK_TOL_M = 1e-6  # the issue: B-rep holes match the built-in annotations to 1e-6 m
# peghole/cad/detect.py's stated accuracy on the built-in parts
DETECT_CENTER_TOL_M, DETECT_AXIS_TOL_RAD, DETECT_DIAMETER_TOL_M = 0.5e-3, math.radians(0.5), 0.2e-3


@pytest.fixture(scope="module")
def step_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("step")


@pytest.fixture(scope="module")
def builtin_steps(step_dir):
    from peghole.cad.occ_parts import builtin_step

    return {name: builtin_step(name, step_dir) for name in ("panel", "plate")}


@pytest.fixture(scope="module")
def read_parts(builtin_steps):
    from peghole.cad.step import read_step

    return {name: read_step(p) for name, p in builtin_steps.items()}


# ------------------------------------------------------------------ built-in parts round trip


@pytest.mark.slow
@needs_ocp
@pytest.mark.parametrize("name", ["panel", "plate"])
def test_builtin_step_holes_match_annotations(name, read_parts):
    part = read_parts[name]
    ref = builtin.BUILTIN[name]()
    assert part.length_units == ("millimetre",)
    assert part.metres_per_unit == pytest.approx(1e-3)
    assert [f.hole.name for f in part.features] == [h.name for h in ref.holes]  # names from the faces
    for f in part.features:
        h, a = f.hole, ref.hole(f.hole.name)
        assert np.linalg.norm(h.center - a.center) < READBACK_TOL_M, (h.name, h.center, a.center)
        assert spatial.angle_between(h.axis, a.axis) < 1e-6, h.name
        assert abs(h.diameter - a.diameter) < READBACK_TOL_M
        assert abs(h.depth - a.depth) < READBACK_TOL_M
        assert f.through and f.chamfer_m == 0.0 and f.n_faces == 1
        assert f.face_names == (h.name,) and f.solid == name
    assert part.workpiece.name == name and part.skipped == []


@pytest.mark.slow
@needs_ocp
@pytest.mark.parametrize("name", ["panel", "plate"])
def test_mesh_detection_on_tessellated_step(name, read_parts):
    """detect.py on the mesh tessellated from the STEP agrees with the annotations within its
    stated accuracy (and the panel's curved rims cost it tens of micrometres, not more)."""
    part = read_parts[name]
    mesh = part.workpiece.mesh
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    found = detect_holes(mesh, part.workpiece.approach)
    ref = builtin.BUILTIN[name]()
    assert len(found) == 3
    errs = []
    for a in ref.holes:
        d = min(found, key=lambda h: np.linalg.norm(h.center - a.center))
        errs.append(np.linalg.norm(d.center - a.center))
        assert errs[-1] < DETECT_CENTER_TOL_M, a.name
        assert spatial.angle_between(d.axis, a.axis) < DETECT_AXIS_TOL_RAD, a.name
        assert abs(d.diameter - a.diameter) < DETECT_DIAMETER_TOL_M, a.name
        assert abs(d.depth - a.depth) < DETECT_CENTER_TOL_M, a.name
    # measured: plate 0 mm; panel 0.017 / 0.026 / 0.068 mm (rim plane fit on the curved top)
    assert max(errs) < (1e-6 if name == "plate" else 0.1e-3)


@pytest.mark.slow
@needs_ocp
def test_occ_panel_matches_trimesh_panel(read_parts):
    """The OCP build has the trimesh build's geometry: same volume, surfaces within the
    tessellation tolerance plus the heightfield's chord error (~15 um)."""
    occ = read_parts["panel"].workpiece.mesh
    ref = builtin.panel().mesh
    assert occ.volume == pytest.approx(ref.volume, rel=2e-4)
    np.testing.assert_allclose(occ.bounds, ref.bounds, atol=0.05e-3)
    rng = np.random.default_rng(0)
    p_ref, _ = trimesh.sample.sample_surface(ref, 3000, seed=int(rng.integers(2**31)))
    p_occ, _ = trimesh.sample.sample_surface(occ, 3000, seed=int(rng.integers(2**31)))
    d1 = trimesh.proximity.closest_point(occ, p_ref)[1]
    d2 = trimesh.proximity.closest_point(ref, p_occ)[1]
    bound = read_parts["panel"].tolerance_m + 20e-6
    assert d1.max() < bound and d2.max() < bound, (d1.max(), d2.max())


@pytest.mark.slow
@needs_ocp
def test_tessellation_follows_stated_tolerance(builtin_steps):
    """Mesh points on the panel's top lie within tolerance_m of the exact surface z = f(x, y),
    and a coarser tolerance gives a coarser mesh that still keeps it."""
    from peghole.cad.step import read_step

    counts = []
    for tol in (0.2e-3, 0.05e-3):
        mesh = read_step(builtin_steps["panel"], tolerance_m=tol).workpiece.mesh
        counts.append(len(mesh.faces))
        p, fid = trimesh.sample.sample_surface(mesh, 20000, seed=3)
        top = (mesh.face_normals[fid][:, 2] > 0.5) & (np.abs(p[:, 2] - builtin.panel_height(p[:, 0], p[:, 1])) < 1e-3)
        q = p[top]
        nz = np.array([builtin.panel_normal(x, y)[2] for x, y in q[:, :2]])
        dist = np.abs(q[:, 2] - builtin.panel_height(q[:, 0], q[:, 1])) * nz  # along the normal
        assert top.sum() > 5000
        assert 0.3 * tol < dist.max() < tol, (tol, dist.max())  # uses the tolerance, keeps it
        assert np.linalg.norm(mesh.vertices, axis=1).max() < 0.3  # metres, not millimetres
    assert counts[0] < 0.6 * counts[1]


@needs_ocp
def test_builtin_step_is_cached(step_dir, builtin_steps):
    from peghole.cad.occ_parts import builtin_step

    p = builtin_steps["plate"]
    mtime = p.stat().st_mtime_ns
    assert builtin_step("plate", step_dir) == p and p.stat().st_mtime_ns == mtime
    assert re.search(r"SI_UNIT\(\.MILLI\.,\.METRE\.\)", p.read_text())
    with pytest.raises(WorkpieceError, match="no built-in part 'bracket'"):
        builtin_step("bracket", step_dir)


# ------------------------------------------------------------------------- hole features


def _feature_block(split: bool):
    """A 120 x 80 x 20 mm block (top at z = 0): A through d10 with a 1 mm x 45 deg chamfer;
    B blind d6 x 12 flat floor; C blind d8 x 10 with a 118 deg drill point; D through d6 with a
    90 deg countersink to d12; E blind d5 x 8 into the y = -40 side; F through d24; a convex pin
    (not a hole) and a slot with half-cylinder ends (not holes). ``split``: every closed face cut
    in two, as some CAD systems export cylinders."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox, BRepPrimAPI_MakeCone
    from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt
    from OCP.ShapeUpgrade import ShapeUpgrade_ShapeDivideClosed
    from OCP.TopAbs import TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    from peghole.cad.occ_parts import _boolean, _cylinder, _unify

    z = np.array([0.0, 0.0, 1.0])

    def cone(c, r1, r2, t0, t1):
        p = np.asarray(c, float) + t0 * z
        return BRepPrimAPI_MakeCone(gp_Ax2(gp_Pnt(*p), gp_Dir(0, 0, 1)), r1, r2, t1 - t0).Shape()

    blk = BRepPrimAPI_MakeBox(gp_Pnt(-60, -40, -20), 120, 80, 20).Shape()
    blk = _boolean("fuse", blk, [_cylinder(np.array([40.0, 25, 0]), z, 4, -1, 10)])  # pin
    slot = [BRepPrimAPI_MakeBox(gp_Pnt(0, -28, -5), 20, 6, 10).Shape(),
            _cylinder(np.array([0.0, -25, 0]), z, 3, -5, 5), _cylinder(np.array([20.0, -25, 0]), z, 3, -5, 5)]
    tools = [
        _cylinder(np.array([-40.0, 0, 0]), z, 5, -25, 5), cone([-40, 0, 0], 5, 7, -1, 1),  # A
        _cylinder(np.array([-15.0, 0, 0]), z, 3, -12, 5),  # B
        _cylinder(np.array([10.0, 0, 0]), z, 4, -10, 5),  # C
        cone([10, 0, 0], 0, 4, -10 - 4 / math.tan(math.radians(59)), -10),
        _cylinder(np.array([35.0, 0, 0]), z, 3, -25, 5), cone([35, 0, 0], 3, 9, -3, 3),  # D
        _cylinder(np.array([0.0, -40, -10]), np.array([0.0, 1, 0]), 2.5, -5, 8),  # E
        _cylinder(np.array([-35.0, 22, 0]), z, 12, -25, 5),  # F
        *slot,
    ]
    s = _unify(_boolean("cut", blk, tools))
    if split:
        dc = ShapeUpgrade_ShapeDivideClosed(s)
        dc.SetNbSplitPoints(1)
        dc.Perform()
        s = TopoDS.Solid(TopExp_Explorer(dc.Result(), TopAbs_SOLID).Current())
    return s


# name: centre (mm), axis, d, depth, through, chamfer (mm), chamfer angle (deg), n faces (unsplit)
FEATURES = {
    "hole1": ((-40, 0, 0), (0, 0, 1), 10, 20, True, 1.0, 45, 2),
    "hole2": ((-35, 22, 0), (0, 0, 1), 24, 20, True, 0, 0, 1),
    "hole3": ((-15, 0, 0), (0, 0, 1), 6, 12, False, 0, 0, 1),
    "hole4": ((0, -40, -10), (0, -1, 0), 5, 8, False, 0, 0, 1),
    "hole5": ((10, 0, 0), (0, 0, 1), 8, 10, False, 0, 0, 2),
    "hole6": ((35, 0, 0), (0, 0, 1), 6, 20, True, 3.0, 45, 2),
}


@pytest.fixture(scope="module")
def feature_steps(step_dir):
    from peghole.cad.occ_parts import write_step

    return {split: write_step(_feature_block(split), step_dir / f"features_{int(split)}.step", "block", [])
            for split in (False, True)}


@needs_ocp
@pytest.mark.parametrize("split", [False, True])
def test_hole_features(split, feature_steps):
    from peghole.cad.step import read_step

    part = read_step(feature_steps[split], max_diameter=0.03)
    got = {f.hole.name: f for f in part.features}
    assert sorted(got) == sorted(FEATURES)  # the pin and the slot ends are not holes
    for name, (c, a, d, depth, through, ch, ang, nf) in FEATURES.items():
        f = got[name]
        np.testing.assert_allclose(f.hole.center, np.array(c) * 1e-3, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(f.hole.axis, a, atol=1e-9, err_msg=name)
        assert f.hole.diameter == pytest.approx(d * 1e-3, abs=1e-9), name
        assert f.hole.depth == pytest.approx(depth * 1e-3, abs=1e-9), name
        assert f.through is through, name
        assert f.chamfer_m == pytest.approx(ch * 1e-3, abs=1e-9), name
        assert math.degrees(f.chamfer_angle_rad) == pytest.approx(ang, abs=1e-6), name
        assert f.entry_diameter_m == pytest.approx((d + 2 * ch) * 1e-3, abs=1e-9), name
        assert f.n_faces == (2 * nf if split else nf), name
    assert part.workpiece.mesh.is_watertight
    # the mesh-only detector agrees where there is no chamfer (it reports those below it)
    det = detect_holes(part.workpiece.mesh, max_diameter=0.03)
    for name in ("hole2", "hole3", "hole4", "hole5"):
        h = got[name].hole
        m = min(det, key=lambda x: np.linalg.norm(x.center - h.center))
        assert np.linalg.norm(m.center - h.center) < DETECT_CENTER_TOL_M, name
        assert abs(m.diameter - h.diameter) < DETECT_DIAMETER_TOL_M, name


@needs_ocp
def test_located_instances_of_one_solid(tmp_path):
    """Two instances of the plate (the second rotated 90 deg about x and moved 300 mm): the STEP
    stores the solid once, the holes of both come back in place, named after the faces."""
    from OCP.BRep import BRep_Builder
    from OCP.gp import gp_Ax1, gp_Dir, gp_Pnt, gp_Trsf, gp_Vec
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopoDS import TopoDS_Compound

    from peghole.cad.occ_parts import _name_hole_faces, plate_shape, write_step
    from peghole.cad.step import read_step

    solid, holes = plate_shape()
    rot, move = gp_Trsf(), gp_Trsf()
    rot.SetRotation(gp_Ax1(gp_Pnt(0, 0, 0), gp_Dir(1, 0, 0)), math.pi / 2)
    move.SetTranslation(gp_Vec(300, 0, 0))
    comp, b = TopoDS_Compound(), BRep_Builder()
    b.MakeCompound(comp)
    b.Add(comp, solid)
    b.Add(comp, solid.Moved(TopLoc_Location(move.Multiplied(rot))))
    path = write_step(comp, tmp_path / "two.step", "two", _name_hole_faces(solid, holes))
    assert path.read_text().count("MANIFOLD_SOLID_BREP") == 1
    part = read_step(path, approach=(0, -1, 1))
    T = spatial.transform_from_rotvec(np.array([math.pi / 2, 0, 0]), np.array([0.3, 0, 0]))
    ref = builtin.plate().holes
    want = {h.name: h for h in ref} | {f"{h.name}_2": h.transformed(T) for h in ref}
    assert sorted(f.hole.name for f in part.features) == sorted(want)
    for f in part.features:
        w = want[f.hole.name]
        assert np.linalg.norm(f.hole.center - w.center) < READBACK_TOL_M, f.hole.name
        assert spatial.angle_between(f.hole.axis, w.axis) < 1e-9 and f.face_names == (f.hole.name[:2],)
    assert part.workpiece.mesh.is_watertight


@needs_ocp
@pytest.mark.parametrize("family, seed", [("block", 111), ("block", 105), ("insert", 100)])
def test_square_and_rect_holes_read_from_step(family, seed, tmp_path):
    """Zoo parts with square (block 111), rectangular (block 105) and mixed (insert 100) holes,
    written as STEP: every hole comes back from the B-rep's planar walls with its shape, name,
    centre, axis, sides, depth and blind/through as the zoo annotates them (to 1e-6 m); the side
    direction up to the opening's symmetry (90° square, 180° rect)."""
    from peghole.cad import zoo
    from peghole.cad.step import read_step

    part = read_step(zoo.export(family, seed, tmp_path)["step"])
    want = {h.name: h for h in zoo.part(family, seed).holes}
    assert sorted(h.name for h in part.workpiece.holes) == sorted(want)
    assert {h.shape for h in want.values()} - {"round"}  # the case has a square or rect hole
    for h in part.workpiece.holes:
        w = want[h.name]
        assert h.shape == w.shape and h.through == w.through, h.name
        assert np.linalg.norm(h.center - w.center) < READBACK_TOL_M, h.name
        assert spatial.angle_between(h.axis, w.axis) < 1e-9 and abs(h.depth - w.depth) < READBACK_TOL_M
        if w.size is not None:
            np.testing.assert_allclose(h.size, w.size, atol=READBACK_TOL_M)
            turn = math.degrees(math.atan2(np.cross(w.x_axis, h.x_axis) @ w.axis, w.x_axis @ h.x_axis))
            period = 360.0 / w.symmetry
            assert min(turn % period, -turn % period) < 1e-6, (h.name, turn)
    assert part.workpiece.mesh.is_watertight


@needs_ocp
def test_approach_picks_the_entry_of_through_holes(builtin_steps):
    from peghole.cad.step import load_step

    wp = load_step(builtin_steps["plate"], approach=(0, 0, -1))
    ref = builtin.plate()
    for h in wp.holes:
        a = ref.hole(h.name)
        np.testing.assert_allclose(h.center, a.center - a.axis * a.depth, atol=1e-9)
        np.testing.assert_allclose(h.axis, -a.axis, atol=1e-12)
        assert h.depth == pytest.approx(a.depth, abs=1e-9)
    np.testing.assert_allclose(wp.approach, [0, 0, -1])


@needs_ocp
def test_diameter_and_name_filters(builtin_steps):
    from peghole.cad.step import read_step

    p = builtin_steps["plate"]
    assert [f.hole.name for f in read_step(p, min_diameter=0.009).features] == ["p2", "p3"]
    part = read_step(p, max_diameter=0.0105)
    assert [f.hole.name for f in part.features] == ["p1", "p2"]
    assert len(part.skipped) == 1 and part.skipped[0].startswith("p3 (d = 12.000 mm)")
    assert [f.hole.name for f in read_step(p, names=["P3", "p2"]).features] == ["p2", "p3"]
    assert [f.hole.name for f in read_step(p, names=["p[13]"]).features] == ["p1", "p3"]
    assert len(read_step(p, names=["plate"]).features) == 3  # the solid's name selects all its holes
    with pytest.raises(WorkpieceError, match=r"names matching \['bolt\*'\].*p1 \(d = 8.000 mm\): no name matches"):
        read_step(p, names=["bolt*"])


# ------------------------------------------------------------------------------ units


@needs_ocp
def test_file_units_are_converted(builtin_steps, tmp_path):
    """The same text with SI_UNIT($,.METRE.) is a part 1000 x larger."""
    from peghole.cad.step import read_step

    m_file = tmp_path / "plate_in_metres.step"
    m_file.write_text(builtin_steps["plate"].read_text().replace("SI_UNIT(.MILLI.,.METRE.)", "SI_UNIT($,.METRE.)"))
    part = read_step(m_file, min_diameter=1.0, max_diameter=20.0, tolerance_m=0.05)
    assert part.length_units == ("metre",)
    assert [round(f.hole.diameter, 9) for f in part.features] == [8.0, 10.0, 12.0]
    np.testing.assert_allclose(part.workpiece.mesh.extents, [180.0, 120.0, 32.0], rtol=1e-9)
    with pytest.raises(WorkpieceError, match=r"plate_in_metres.step: no holes with diameter 2 .. 50 mm.*d = 8000.000 mm"):
        read_step(m_file, tolerance_m=0.05)


@needs_ocp
def test_inch_file(tmp_path):
    """A file written in inches (CONVERSION_BASED_UNIT('INCH', 25.4 mm)) reads back in metres."""
    from OCP.Interface import Interface_Static
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer

    from peghole.cad.occ_parts import plate_shape
    from peghole.cad.step import quiet_kernel, read_step

    path = tmp_path / "plate_inch.step"
    with quiet_kernel():
        w = STEPControl_Writer()
        Interface_Static.SetCVal_s("write.step.unit", "INCH")
        w.Transfer(plate_shape()[0], STEPControl_AsIs)
        w.Write(str(path))
        Interface_Static.SetCVal_s("write.step.unit", "MM")
    assert "CONVERSION_BASED_UNIT('INCH'" in path.read_text()
    part = read_step(path)
    assert part.length_units == ("INCH",)
    for f, a in zip(part.features, builtin.plate().holes):
        assert np.linalg.norm(f.hole.center - a.center) < READBACK_TOL_M
        assert abs(f.hole.diameter - a.diameter) < READBACK_TOL_M and abs(f.hole.depth - a.depth) < READBACK_TOL_M


@needs_ocp
def test_iges_solid_and_surface_model(tmp_path):
    """IGES where the kernel reads it: a B-rep solid (mode 1), and trimmed surfaces (mode 0) that
    are sewn into a solid, with revolved surfaces recognised as cylinders."""
    from OCP.IGESControl import IGESControl_Writer
    from OCP.Interface import Interface_Static

    from peghole.cad.occ_parts import plate_shape
    from peghole.cad.step import quiet_kernel, read_step

    solid, _ = plate_shape()
    ref = builtin.plate()
    for mode, unit in ((1, "M"), (0, "MM")):
        path = tmp_path / f"plate_{mode}.igs"
        with quiet_kernel():
            Interface_Static.SetIVal_s("write.iges.brep.mode", mode)
            w = IGESControl_Writer(unit, mode)
            w.AddShape(solid)
            w.ComputeModel()
            assert w.Write(str(path))
        part = read_step(path)
        assert part.length_units == (unit,)
        assert len(part.features) == 3
        for f, a in zip(part.features, ref.holes):
            assert np.linalg.norm(f.hole.center - a.center) < READBACK_TOL_M
            assert abs(f.hole.diameter - a.diameter) < READBACK_TOL_M and f.through
    Interface_Static.SetIVal_s("write.iges.brep.mode", 0)


# -------------------------------------------------------------------------- bad input


def _no_unit_text(text: str) -> str:
    """The STEP text with its unit-assigning representation context replaced by a bare one."""
    m = re.search(r"#(\d+) = \( GEOMETRIC_REPRESENTATION_CONTEXT\(3\).*?\);", text, re.S)
    assert m and "GLOBAL_UNIT_ASSIGNED_CONTEXT" in m.group(0)
    return text.replace(m.group(0), f"#{m.group(1)} = GEOMETRIC_REPRESENTATION_CONTEXT('3D','',3);")


def _write_shell(path: Path, closed: bool) -> Path:
    """A STEP of a box's faces as a shell (closed: all six; open: five), not a solid."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_Sewing
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer
    from OCP.TopAbs import TopAbs_FACE, TopAbs_SHELL
    from OCP.TopExp import TopExp_Explorer

    from peghole.cad.step import quiet_kernel

    box = BRepPrimAPI_MakeBox(50.0, 40.0, 10.0).Shape()
    if closed:
        shape = TopExp_Explorer(box, TopAbs_SHELL).Current()
    else:
        sew = BRepBuilderAPI_Sewing(1e-6)
        ex = TopExp_Explorer(box, TopAbs_FACE)
        ex.Next()
        while ex.More():
            sew.Add(ex.Current())
            ex.Next()
        sew.Perform()
        shape = sew.SewedShape()
    with quiet_kernel():
        w = STEPControl_Writer()
        w.Transfer(shape, STEPControl_AsIs)
        w.Write(str(path))
    assert ("CLOSED_SHELL" if closed else "OPEN_SHELL") in path.read_text()
    return path


@needs_ocp
@pytest.mark.parametrize("case, match", [
    ("garbage", r"garbage.step: not readable as STEP"),
    ("empty", r"empty.step: the file is empty"),
    ("no_data", r"no_data.step: the STEP file contains no shape"),
    ("no_unit", r"no_unit.step: the STEP file does not state its length unit"),
    ("open_shell", r"open_shell.step: no solid in the file, only 1 shell\(s\) and 5 face\(s\)"),
    ("closed_shell", r"closed_shell.step: no solid in the file, only 1 shell\(s\) and 6 face\(s\)"),
    ("no_holes_in_range", r"no_holes_in_range.step: no holes with diameter 20 .. 50 mm \(3 hole\(s\) found: "
                          r"p1 \(d = 8.000 mm\): diameter outside"),
    ("no_holes", r"no_holes.step: no holes with diameter 2 .. 50 mm \(no holes found in the B-rep\)"),
    ("missing", r"CAD file .*missing.step not found"),
    ("wrong_suffix", r"wrong_suffix.stl: unknown CAD suffix"),
])
def test_bad_input_names_the_file(case, match, builtin_steps, tmp_path):
    from peghole.cad.step import read_step

    good = builtin_steps["plate"].read_text()
    path = tmp_path / f"{case}.step"
    kw = {}
    if case == "garbage":
        path.write_bytes(b"\x00\x01 this is no STEP file\nsolid x\nendsolid\n")
    elif case == "empty":
        path.write_text("")
    elif case == "no_data":
        path.write_text(good[:good.index("DATA;")] + "DATA;\nENDSEC;\nEND-ISO-10303-21;\n")
    elif case == "no_unit":
        path.write_text(_no_unit_text(good))
    elif case in ("open_shell", "closed_shell"):
        _write_shell(path, closed=case == "closed_shell")
    elif case == "no_holes_in_range":
        path.write_text(good)
        kw = {"min_diameter": 0.02}
    elif case == "no_holes":
        _write_shell(tmp_path / "tmp.step", closed=True)
        from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox

        from peghole.cad.occ_parts import write_step

        write_step(BRepPrimAPI_MakeBox(50.0, 40.0, 10.0).Solid(), path, "box", [])
    elif case == "wrong_suffix":
        path = tmp_path / "wrong_suffix.stl"
        path.write_text("solid x\nendsolid x\n")
    with pytest.raises(WorkpieceError, match=match):
        read_step(path, **kw)


def test_missing_kernel_says_how_to_install(monkeypatch, tmp_path):
    from peghole.cad.step import OCP_REQUIREMENT, load_step

    monkeypatch.setitem(sys.modules, "OCP.STEPControl", None)  # makes `import OCP.STEPControl` fail
    with pytest.raises(WorkpieceError, match=r"needs OpenCascade.*pip install cadquery-ocp-novtk==.*'\.\[cad\]'") as e:
        load_step(tmp_path / "part.step")
    assert OCP_REQUIREMENT in str(e.value)


# ------------------------------------------------------------------- dispatch and CLI


@needs_ocp
def test_load_workpiece_reads_step(builtin_steps, tmp_path):
    wp = load_workpiece(str(builtin_steps["panel"]))
    ref = builtin.panel()
    assert wp.name == "panel" and [h.name for h in wp.holes] == ["h1", "h2", "h3"]
    for h in wp.holes:
        assert np.linalg.norm(h.center - ref.hole(h.name).center) < READBACK_TOL_M
    again = load_workpiece(str(builtin_steps["panel"]))  # cached read, own copy
    assert again.mesh is not wp.mesh and len(again.mesh.faces) == len(wp.mesh.faces)
    stp = tmp_path / "PLATE.STP"  # .stp, upper case
    stp.write_bytes(builtin_steps["plate"].read_bytes())
    assert [h.name for h in load_workpiece(str(stp)).holes] == ["p1", "p2", "p3"]


@pytest.mark.slow
def test_load_workpiece_stays_lazy():
    """Built-in and YAML parts never import OpenCascade."""
    code = ("import sys; from peghole.cad import load_workpiece; load_workpiece('plate'); "
            "print(any(m == 'OCP' or m.startswith('OCP.') for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@needs_ocp
def test_cli_inspect_writes_editable_yaml(builtin_steps, tmp_path):
    from typer.testing import CliRunner

    from peghole.cad.cli import cad_app
    from peghole.cad.loader import load_yaml
    from peghole.cad.step import read_step

    src = tmp_path / "plate.step"
    src.write_bytes(builtin_steps["plate"].read_bytes())
    runner = CliRunner()
    res = runner.invoke(cad_app, ["inspect", str(src), "--json", str(tmp_path / "holes.json")])
    assert res.exit_code == 0, res.output
    for name in ("p1", "p2", "p3"):
        assert name in res.output
    yaml_path = tmp_path / "plate.holes.yaml"
    assert yaml_path.is_file() and (tmp_path / "plate.holes.stl").is_file()
    first, second = yaml_path.read_text().splitlines()[:2]
    assert first.startswith("# written by peghole cad inspect") and second.startswith("# Holes read from plate.step")
    wp = load_yaml(yaml_path)
    ref = read_step(src).workpiece
    for a, b in zip(wp.holes, ref.holes):
        assert a.name == b.name
        np.testing.assert_allclose(a.center, b.center, atol=1e-9)
        assert a.diameter == pytest.approx(b.diameter, abs=1e-12) and a.depth == pytest.approx(b.depth, abs=1e-12)
    assert len(wp.mesh.faces) == len(ref.mesh.faces)
    doc = json.loads((tmp_path / "holes.json").read_text())
    assert [h["diameter_mm"] for h in doc["holes"]] == pytest.approx([8.0, 10.0, 12.0], abs=1e-9)
    # run again: its own unedited file is rewritten; a hand-edited one is kept unless --force
    assert runner.invoke(cad_app, ["inspect", str(src)]).exit_code == 0
    edited = yaml_path.read_text().replace("diameter: 8.0", "diameter: 8.2")
    yaml_path.write_text(edited)
    res = runner.invoke(cad_app, ["inspect", str(src)])
    assert res.exit_code == 2 and "was edited" in " ".join(res.output.split()) and yaml_path.read_text() == edited
    assert runner.invoke(cad_app, ["inspect", str(src), "--force"]).exit_code == 0
    assert "diameter: 8.0" in yaml_path.read_text()
    assert all(h["through"] for h in doc["holes"])

    res = runner.invoke(cad_app, ["inspect", str(src), "--name", "p2", "--no-write", "--out", str(tmp_path / "x.yaml")])
    assert res.exit_code == 0 and "p2" in res.output and "p1" not in res.output.split("left out")[0]
    assert not (tmp_path / "x.yaml").exists()

    bad = tmp_path / "bad.step"
    bad.write_text("nonsense")
    res = runner.invoke(cad_app, ["inspect", str(bad)])
    assert res.exit_code == 2 and "bad.step" in res.output
