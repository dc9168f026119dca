"""The built-in parts built with OpenCascade (OCP) and exported as STEP, so the STEP path of
``peghole.cad`` is exercised on every test run.

The shapes follow peghole/cad/builtin.py constant for constant (same ``panel_height``, hole
positions, diameters, axes, boss and flange sizes); the trimesh meshes there stay the source of
the built-in meshes, and tests check that the two agree. Differences, all below 0.02 mm:

- the panel's top is the *exact* surface ``z = panel_height(x, y)``: that function is a
  polynomial of degree 3 in x (C2 at ``RAMP_X0``) and 2 in y, so it is represented exactly by a
  non-rational B-spline surface of degrees (3, 2) with one interior u knot at ``RAMP_X0``, whose
  poles are solved by least squares on a grid (residual ~1e-12 mm). builtin.py's heightfield is
  the piecewise-linear interpolation of the same function on a 4 mm grid (<= ~15 um below it);
- cylinders are exact (builtin.py uses 64-gon prisms with vertices on the circle).

Shapes are built in millimetres (the kernel's default unit, which its tolerances are tuned for)
and the STEP files state ``SI_UNIT(.MILLI.,.METRE.)``. Each hole's wall faces are named after the
hole (``ADVANCED_FACE('h1', ...)``) and the solid after the part, so the name filter of
:func:`peghole.cad.step.load_step` has something to match.

Requires the optional ``cad`` extra (cadquery-ocp-novtk); everything here imports OCP.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np

from peghole.cad import builtin as B
from peghole.cad.step import quiet_kernel, require_ocp
from peghole.errors import WorkpieceError

MM = 1000.0  # millimetres per metre
TOL_MM = 1e-7  # kernel precision (Precision::Confusion) in mm


def _bspline_panel_surface():
    """The exact B-spline surface z = 1000 * panel_height(x/1000, y/1000) over the panel, in mm,
    parameterised by u = x, v = y (mm)."""
    from scipy.interpolate import BSpline

    from OCP.Geom import Geom_BSplineSurface
    from OCP.gp import gp_Pnt
    from OCP.OCP.collections import Array1_double, Array1_int, Array2_gp_Pnt

    hx, hy = (h * MM for h in B.PANEL_HALF)
    x0 = B.RAMP_X0 * MM
    ku, kv = 3, 2
    tu = np.array([-hx] * (ku + 1) + [x0] + [hx] * (ku + 1))
    tv = np.array([-hy] * (kv + 1) + [hy] * (kv + 1))
    nu, nv = len(tu) - ku - 1, len(tv) - kv - 1
    gu = np.array([tu[i + 1:i + ku + 1].mean() for i in range(nu)])  # Greville abscissae: x(u) = u
    gv = np.array([tv[j + 1:j + kv + 1].mean() for j in range(nv)])
    xs = np.linspace(-hx, hx, 41)
    ys = np.linspace(-hy, hy, 31)
    Bu = BSpline.design_matrix(xs, tu, ku).toarray()  # (41, nu)
    Bv = BSpline.design_matrix(ys, tv, kv).toarray()  # (31, nv)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    Z = B.panel_height(X / MM, Y / MM) * MM
    # Z = Bu @ P @ Bv.T  ->  P = pinv(Bu) @ Z @ pinv(Bv).T (exact: Z lies in the spline space)
    P = np.linalg.lstsq(Bu, Z, rcond=None)[0]
    P = np.linalg.lstsq(Bv, P.T, rcond=None)[0].T
    resid = float(np.abs(Bu @ P @ Bv.T - Z).max())
    if resid > 1e-8:
        raise AssertionError(f"panel B-spline does not reproduce panel_height: residual {resid:.3g} mm")
    poles = Array2_gp_Pnt(1, nu, 1, nv)
    for i in range(nu):
        for j in range(nv):
            poles.SetValue(i + 1, j + 1, gp_Pnt(float(gu[i]), float(gv[j]), float(P[i, j])))

    def knots(t):
        vals, mults = np.unique(t, return_counts=True)
        a, m = Array1_double(1, len(vals)), Array1_int(1, len(vals))
        for k, (v, c) in enumerate(zip(vals, mults)):
            a.SetValue(k + 1, float(v))
            m.SetValue(k + 1, int(c))
        return a, m

    uk, um = knots(tu)
    vk, vm = knots(tv)
    return Geom_BSplineSurface(poles, uk, vk, um, vm, ku, kv, False, False)


def _prism(surface, umin, umax, vmin, vmax, dz_top: float, thickness: float):
    """Solid swept straight down (-z) by ``thickness`` from the face of ``surface`` over the
    parameter box, first moved by ``dz_top`` along z (mm)."""
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeFace, BRepBuilderAPI_Transform
    from OCP.BRepPrimAPI import BRepPrimAPI_MakePrism
    from OCP.gp import gp_Trsf, gp_Vec

    face = BRepBuilderAPI_MakeFace(surface, umin, umax, vmin, vmax, TOL_MM).Face()
    if dz_top:
        tr = gp_Trsf()
        tr.SetTranslation(gp_Vec(0.0, 0.0, dz_top))
        face = BRepBuilderAPI_Transform(face, tr, True).Shape()
    return BRepPrimAPI_MakePrism(face, gp_Vec(0.0, 0.0, -thickness)).Shape()


def _cylinder(center_mm: np.ndarray, axis: np.ndarray, radius: float, t0: float, t1: float):
    """Solid cylinder of ``radius`` along ``axis`` from center + t0*axis to center + t1*axis (mm)."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeCylinder
    from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt

    p = center_mm + t0 * axis
    return BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(*map(float, p)), gp_Dir(*map(float, axis))),
                                    float(radius), float(t1 - t0)).Shape()


def _boolean(kind: str, a, tools: list):
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut, BRepAlgoAPI_Fuse
    from OCP.OCP.collections import List_TopoDS_Shape

    op = {"fuse": BRepAlgoAPI_Fuse, "cut": BRepAlgoAPI_Cut}[kind]()
    args, tls = List_TopoDS_Shape(), List_TopoDS_Shape()
    args.Append(a)
    for t in tools:
        tls.Append(t)
    op.SetArguments(args)
    op.SetTools(tls)
    op.Build()
    if not op.IsDone():
        raise AssertionError(f"OCC boolean {kind} failed")
    return op.Shape()


def _unify(shape):
    """Merge faces split by the booleans that lie on one surface, and return the single solid."""
    from OCP.ShapeUpgrade import ShapeUpgrade_UnifySameDomain
    from OCP.TopAbs import TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    u = ShapeUpgrade_UnifySameDomain(shape, True, True, True)
    u.Build()
    shape = u.Shape()
    ex, solids = TopExp_Explorer(shape, TopAbs_SOLID), []
    while ex.More():
        solids.append(TopoDS.Solid(ex.Current()))
        ex.Next()
    if len(solids) != 1:
        raise AssertionError(f"expected one solid, the booleans gave {len(solids)}")
    return solids[0]


def panel_shape():
    """(TopoDS_Solid in mm, {hole name: (centre mm (3,), axis (3,), diameter mm)}) of the panel."""
    require_ocp()
    hx, hy = (h * MM for h in B.PANEL_HALF)
    th = B.PANEL_THICKNESS * MM
    surf = _bspline_panel_surface()
    shell = _prism(surf, -hx, hx, -hy, hy, 0.0, th)
    flange = _prism(surf, -hx, hx, -hy, -hy + th, -0.5 * th, B.FLANGE_DEPTH * MM)
    solid = _boolean("fuse", shell, [flange])
    bosses, drills, holes = [], [], {}
    for name, (x, y), d in B.PANEL_HOLES:
        c = np.array([x, y, float(B.panel_height(np.array(x), np.array(y)))]) * MM
        n = B.panel_normal(x, y)
        r = 0.5 * d * MM
        bosses.append(_cylinder(c, n, r + B.BOSS_WALL * MM, -B.BOSS_LENGTH * MM, -1.0))
        drills.append(_cylinder(c, n, r, -B.BOSS_LENGTH * MM - 2.0, 5.0))
        holes[name] = (c, n, d * MM)
    solid = _boolean("fuse", solid, bosses)
    solid = _boolean("cut", solid, drills)
    return _unify(solid), holes


def plate_shape():
    """(TopoDS_Solid in mm, {hole name: (centre mm, axis, diameter mm)}) of the plate."""
    require_ocp()
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt

    sx, sy, sz = (s * MM for s in B.PLATE_SIZE)
    plate = BRepPrimAPI_MakeBox(gp_Pnt(-sx / 2, -sy / 2, -sz), sx, sy, sz).Shape()
    # the corner block of builtin.py: 40 x 30 x 20 mm centred at (-sx/2 + 20, sy/2 - 15, 10)
    block = BRepPrimAPI_MakeBox(gp_Pnt(-sx / 2, sy / 2 - 30.0, 0.0), 40.0, 30.0, 20.0).Shape()
    solid = _boolean("fuse", plate, [block])
    drills, holes = [], {}
    z = np.array([0.0, 0.0, 1.0])
    for name, (x, y), d in B.PLATE_HOLES:
        c = np.array([x * MM, y * MM, 0.0])
        drills.append(_cylinder(c, z, 0.5 * d * MM, -sz - 2.0, 5.0))
        holes[name] = (c, z, d * MM)
    solid = _boolean("cut", solid, drills)
    return _unify(solid), holes


SHAPES = {"panel": panel_shape, "plate": plate_shape}


def _name_hole_faces(solid, holes: dict) -> dict:
    """{face: hole name} for the faces of ``solid`` that are the walls of ``holes`` ({name: (centre
    mm, axis, diameter mm)}, and for a square/rect hole (..., (w, h) mm, x_axis) too): the
    cylinders of round holes, the four planar walls of square/rect ones."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepTools import BRepTools
    from OCP.GeomAbs import GeomAbs_Cylinder, GeomAbs_Plane
    from OCP.TopAbs import TopAbs_FACE
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    named = []
    ex = TopExp_Explorer(solid, TopAbs_FACE)
    while ex.More():
        f = TopoDS.Face(ex.Current())
        s = BRepAdaptor_Surface(f)
        if s.GetType() == GeomAbs_Plane:
            nrm = np.array(s.Plane().Axis().Direction().Coord())
            u0, u1, v0, v1 = BRepTools.UVBounds_s(f)
            p = np.array(s.Value(0.5 * (u0 + u1), 0.5 * (v0 + v1)).Coord())  # the face's middle
            for name, (c, n, d, *prism) in holes.items():
                off = (p - c) - ((p - c) @ n) * n
                if prism and abs(nrm @ n) < 1e-9 and np.linalg.norm(off) <= d / 2 + 1e-6:
                    # a wall beside the axis: its plane at w/2 or h/2 from it
                    (w, h), x = prism
                    y = np.cross(n, x)
                    if any(abs(abs(nrm @ e) - 1) < 1e-9 and abs(abs((p - c) @ e) - half) < 1e-6
                           for e, half in ((x, w / 2), (y, h / 2))):
                        named.append((f, name))
        elif s.GetType() == GeomAbs_Cylinder:
            cyl = s.Cylinder()
            p = np.array(cyl.Location().Coord())
            a = np.array(cyl.Axis().Direction().Coord())
            for name, (c, n, d, *_) in holes.items():
                off = (p - c) - ((p - c) @ n) * n
                if abs(abs(a @ n) - 1) < 1e-9 and np.linalg.norm(off) < 1e-6 and abs(cyl.Radius() - d / 2) < 1e-6:
                    named.append((f, name))
        ex.Next()
    return named


def write_step(solid, path: Path, part_name: str, face_names: list) -> Path:
    """Write ``solid`` (mm) to ``path`` as AP214 STEP in mm, with the solid and product named
    ``part_name`` and each (face, name) of ``face_names`` named."""
    require_ocp()
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.Interface import Interface_Static
    from OCP.STEPConstruct import STEPConstruct
    from OCP.STEPControl import STEPControl_AsIs, STEPControl_Writer
    from OCP.TCollection import TCollection_HAsciiString
    from OCP.TopLoc import TopLoc_Location

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    settings = {"write.step.unit": "MM", "write.step.product.name": part_name}
    with quiet_kernel():
        w = STEPControl_Writer()  # first: creating it initialises the translator's settings
        before = {k: Interface_Static.CVal_s(k) for k in settings}
        try:
            for k, v in settings.items():
                Interface_Static.SetCVal_s(k, v)
            if w.Transfer(solid, STEPControl_AsIs) != IFSelect_RetDone:
                raise WorkpieceError(f"STEP export of {part_name!r} failed in the transfer")
            fp = w.WS().TransferWriter().FinderProcess()
            for shape, name in [(solid, part_name), *face_names]:
                ent = STEPConstruct.FindEntity_s(fp, shape, TopLoc_Location())
                if ent is not None:
                    ent.SetName(TCollection_HAsciiString(name))
            status = w.Write(str(tmp))
        finally:
            for k, v in before.items():
                if v is not None:
                    Interface_Static.SetCVal_s(k, v)
    if status != IFSelect_RetDone:
        raise WorkpieceError(f"could not write STEP file {path}; check the folder is writable")
    os.replace(tmp, path)
    return path


def export_step(name: str, path: str | os.PathLike) -> Path:
    """Build built-in part ``name`` (panel, plate) with the kernel and write it to ``path``."""
    if name not in SHAPES:
        raise WorkpieceError(f"no built-in part {name!r}; choose one of {sorted(SHAPES)}")
    solid, holes = SHAPES[name]()
    return write_step(solid, Path(path), name, _name_hole_faces(solid, holes))


def _fingerprint() -> str:
    """Hash of the sources the built-in STEP files depend on, so a cached file follows edits."""
    h = hashlib.sha1()
    for mod in (B.__file__, __file__):
        h.update(Path(mod).read_bytes())
    return h.hexdigest()[:12]


def cache_dir() -> Path:
    """Folder for generated STEP files: $PEGHOLE_CACHE_DIR, else $XDG_CACHE_HOME/peghole, else
    ~/.cache/peghole (falls back to the system temp folder if that is not writable)."""
    env = os.environ.get("PEGHOLE_CACHE_DIR")
    if env:
        return Path(env)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    d = base / "peghole"
    try:
        d.mkdir(parents=True, exist_ok=True)
        return d
    except OSError:
        return Path(tempfile.gettempdir()) / "peghole-cache"


def builtin_step(name: str, folder: str | os.PathLike | None = None) -> Path:
    """Path of the STEP file of built-in part ``name``, exported on first use into ``folder``
    (default :func:`cache_dir`) and reused while builtin.py and this module are unchanged."""
    if name not in SHAPES:
        raise WorkpieceError(f"no built-in part {name!r}; choose one of {sorted(SHAPES)}")
    folder = Path(folder) if folder is not None else cache_dir()
    path = folder / f"{name}-{_fingerprint()}.step"
    if not path.is_file():
        export_step(name, path)
    return path


def _oriented_box(size, T):
    """A box of ``size`` (m) centred at T's origin, its edges along T's axes, in mm (a square or
    rectangular hole's cutter)."""
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt

    s, R, c = np.asarray(size) * MM, np.asarray(T)[:3, :3], np.asarray(T)[:3, 3] * MM
    corner = c - 0.5 * (R @ s)
    axes = gp_Ax2(gp_Pnt(*map(float, corner)), gp_Dir(*map(float, R[:, 2])), gp_Dir(*map(float, R[:, 0])))
    return BRepPrimAPI_MakeBox(axes, *map(float, s)).Shape()


def recipe_shape(recipe):
    """(TopoDS_Solid in mm, {hole name: (centre mm, axis, diameter mm)}) of a zoo part's CSG
    recipe (peghole.cad.zoo.Recipe): the same boxes and cylinders as its mesh, exact."""
    require_ocp()
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox
    from OCP.gp import gp_Pnt

    def box(size, centre):
        s, c = np.asarray(size) * MM, np.asarray(centre) * MM
        lo = c - 0.5 * s
        return BRepPrimAPI_MakeBox(gp_Pnt(*map(float, lo)), *map(float, s)).Shape()

    solid = box(*recipe.add[0])
    if len(recipe.add) > 1:
        solid = _boolean("fuse", solid, [box(*a) for a in recipe.add[1:]])
    tools = [box(*c) for c in recipe.cut]
    tools += [_cylinder(np.asarray(c) * MM, np.asarray(a, float), r * MM, -0.5 * length * MM, 0.5 * length * MM)
              for c, a, r, length in recipe.drills]
    tools += [_oriented_box(size, T) for size, T in getattr(recipe, "prisms", [])]
    if tools:
        solid = _boolean("cut", solid, tools)
    holes = {h.name: (h.center * MM, h.axis, h.diameter * MM) if h.size is None else
             (h.center * MM, h.axis, h.diameter * MM, tuple(np.multiply(h.size, MM)), h.x_axis) for h in recipe.holes}
    return _unify(solid), holes


def recipe_step(recipe, path: str | os.PathLike) -> Path:
    """A zoo part's recipe written as STEP (mm), its hole walls named after the holes."""
    solid, holes = recipe_shape(recipe)
    return write_step(solid, Path(path), recipe.name.replace(":", "_"), _name_hole_faces(solid, holes))
