"""STEP (and IGES) workpieces through OpenCascade: holes read from the B-rep, mesh tessellated
from the same shape.

Needs the optional ``cad`` extra (``pip install -e '.[cad]'`` in a checkout, i.e. cadquery-ocp-novtk);
nothing here imports OCP at module import time, and :func:`require_ocp` says how to install it.

Method (:func:`read_step`; the kernel works in the file's lengths converted to millimetres,
everything returned is in metres, part frame = the file's frame):

1. Read the file; refuse an unreadable or empty file, a file with no length unit (STEP: no
   ``LENGTH_UNIT`` in the representation context; IGES: no unit flag), and a shape with no
   closed solid (a surface model or an open shell). The kernel converts the stated unit to mm.
2. Candidate faces: cylindrical and conical faces whose material is *outside* the surface (the
   face normal, which points out of the material, points towards the axis): hole walls,
   countersinks, chamfers and drill points; bosses, pins and shafts point away and are skipped.
3. Group candidates that share an edge and are coaxial (within ``ANGLE_TOL_RAD`` and
   ``AXIS_TOL_M``) into one hole. A group needs a cylinder whose faces go all the way round
   (largest angular gap < ``MAX_GAP_RAD``), so concave fillets and slot ends are not holes.
4. The group's boundary edges split into two ends along the axis. An end is *open* when the
   faces beyond its rim have normals along the end's outward direction (the part surface around
   an opening) and closed otherwise (a floor); a drill point that closes in an apex has no rim.
   The entry is the open end facing ``approach`` most; a hole with two open ends is *through*.
5. The hole: axis = the entry end's outward direction; centre = the axis's intersection with the
   entry face's surface (exact on a curved or sloped face; the rim's plane fit if the line
   misses); diameter = the cylinder's; depth = entry to the exit face along the axis for a
   through hole, entry to the end of the cylindrical wall (the floor, or the shoulder above a
   drill point) for a blind hole; chamfer = the radial width and half-angle of the entry cones.
6. Keep holes with ``min_diameter <= diameter <= max_diameter`` and, if ``names`` is given,
   those whose face names, hole name or solid name match one of the glob patterns. Names come
   from the STEP's ``ADVANCED_FACE('name', ...)`` / solid names; holes without a face name are
   ``hole1..N`` by centre x, then y, then z. A second instance of a named hole gets ``_2`` etc.

A bore cut open along its length by a key slot (the gap above ``MAX_GAP_RAD``) is a keyed hole when
its boundary edges along the axis are the sides of a slot with a planar wall on each side
(``_key_slot``: direction, width, depth beyond the radius); other partial cylinders stay skipped.

Square and rectangular holes come from the planar faces (``step_prism.py``: two pairs of facing
walls at right angles, their sides within the diameter range), their entry and depth as above.

Not handled as one feature: a counterbore is reported as two coaxial holes (the bore, blind, its
floor the step; and the hole below, its entry on the step); threads are only their cylinder.

The mesh is ``BRepMesh_IncrementalMesh`` of the solids with linear deflection
``MESH_DEFLECTION_FRACTION * tolerance_m`` (the mesher overshoots its deflection by up to ~1.2x,
so the mesh stays within ``tolerance_m`` of the exact surface: measured <= 0.9 tolerance_m on the
panel's curved top for 0.02..0.2 mm; its vertices lie on the surface) and angular deflection
``angular_tolerance_rad``; shared edges get one discretisation, so the merged mesh of a closed
solid is watertight.
"""

from __future__ import annotations

import contextlib
import fnmatch
import functools
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from peghole.cad.detect import slot_geometry
from peghole.cad.workpiece import Hole, Workpiece
from peghole.errors import WorkpieceError

log = logging.getLogger(__name__)

OCP_REQUIREMENT = "cadquery-ocp-novtk==8.0.1.1.0"
STEP_SUFFIXES = (".step", ".stp")
IGES_SUFFIXES = (".iges", ".igs")
CAD_SUFFIXES = STEP_SUFFIXES + IGES_SUFFIXES

ANGLE_TOL_RAD = 1e-6  # coaxial: axis directions parallel within this
AXIS_TOL_M = 1e-6  # coaxial: axis lines within this of each other
FIT_TOL_M = 1e-6  # a free-form face counts as a cylinder/cone when it deviates less than this
MAX_GAP_RAD = math.radians(30.0)  # a hole wall covers the circle with no larger gap (unless a key slot cut it)
AXIAL_COS = 0.95  # a boundary edge this parallel to a bore's axis is a key slot's side
DEFAULT_TOLERANCE_M = 5e-5  # tessellation: chord deviation from the exact surface
MESH_DEFLECTION_FRACTION = 0.75  # BRepMesh overshoots its deflection by up to ~1.2x (measured on the panel)
DEFAULT_ANGULAR_TOLERANCE_RAD = math.radians(10.0)  # tessellation: normal change per triangle
DEFAULT_MIN_DIAMETER_M = 0.002
DEFAULT_MAX_DIAMETER_M = 0.05

def require_ocp() -> None:
    """Import OpenCascade (OCP) or fail with how to install it."""
    try:
        import OCP.STEPControl  # noqa: F401
    except ImportError as e:
        raise WorkpieceError(
            "reading STEP/IGES files needs OpenCascade, which is not installed: "
            f"pip install {OCP_REQUIREMENT} (or, in a peghole checkout, pip install -e '.[cad]'); "
            "or give a mesh YAML workpiece instead") from e


@contextlib.contextmanager
def quiet_kernel():
    """Detach the kernel's console printers for the duration (its readers and writers print
    statistics and parse messages to stdout); our own errors say what went wrong."""
    require_ocp()
    from OCP.Message import Message

    msgr = Message.DefaultMessenger_s()
    seq = msgr.Printers()
    printers = [seq.Value(i) for i in range(1, seq.Length() + 1)]
    for p in printers:
        msgr.RemovePrinter(p)
    try:
        yield
    finally:
        for p in printers:
            msgr.AddPrinter(p)


@dataclass(frozen=True)
class HoleFeature:
    """A hole read from the B-rep, with what the Hole record does not carry (metres, radians)."""

    hole: Hole
    through: bool
    chamfer_m: float  # radial width of the entry chamfer / countersink (0 without one)
    chamfer_angle_rad: float  # its half-angle to the axis (0 without one)
    entry_diameter_m: float  # diameter where the hole meets the entry face
    face_names: tuple[str, ...]  # names of the hole's faces in the file ('' parts dropped)
    solid: str  # name of the solid it belongs to ('' if unnamed)
    n_faces: int  # B-rep faces in the hole (walls, cones)


@dataclass
class StepPart:
    """Everything :func:`read_step` found in one file."""

    path: Path
    workpiece: Workpiece
    features: list[HoleFeature]
    length_units: tuple[str, ...]  # the file's length unit name(s), as stated
    metres_per_unit: float  # kernel unit after transfer (mm) to metres
    tolerance_m: float
    angular_tolerance_rad: float
    skipped: list[str] = field(default_factory=list)  # holes found but filtered out, one line each


# --------------------------------------------------------------------------------- reading


def _read_shape(path: Path):
    """(shape, length unit names, metres per kernel unit, {face/solid TShape: name}) of a file."""
    require_ocp()
    if not path.is_file():
        raise WorkpieceError(f"CAD file {path} not found; give the path of an existing STEP/IGES file")
    if path.stat().st_size == 0:
        raise WorkpieceError(f"{path}: the file is empty; export the part again as STEP (AP203/AP214/AP242)")
    suffix = path.suffix.lower()
    if suffix in STEP_SUFFIXES:
        with quiet_kernel():
            return _read_step_file(path)
    if suffix in IGES_SUFFIXES:
        with quiet_kernel():
            return _read_iges_file(path)
    raise WorkpieceError(f"{path}: unknown CAD suffix {path.suffix!r}; use .step/.stp or .iges/.igs")


def _read_step_file(path: Path):
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.OCP.collections import Sequence_TCollection_AsciiString as Seq
    from OCP.STEPControl import STEPControl_Reader

    reader = STEPControl_Reader()
    status = reader.ReadFile(str(path))
    if status != IFSelect_RetDone:
        raise WorkpieceError(f"{path}: not readable as STEP ({status.name}); check it is an ISO 10303-21 "
                             "file and export it again from the CAD system")
    lengths, angles, solid_angles = Seq(), Seq(), Seq()
    reader.FileUnits(lengths, angles, solid_angles)
    units = tuple(sorted({lengths.Value(i).ToCString() for i in range(1, lengths.Length() + 1)}))
    if reader.NbRootsForTransfer() == 0:
        raise WorkpieceError(f"{path}: the STEP file contains no shape (no product, no B-rep); "
                             "export the part's solid body")
    if not units:
        raise WorkpieceError(f"{path}: the STEP file does not state its length unit (no LENGTH_UNIT in its "
                             "GLOBAL_UNIT_ASSIGNED_CONTEXT), so mm and m cannot be told apart; export it "
                             "again with units set (mm), or convert it with a mesh YAML and `units:`")
    reader.TransferRoots()
    if reader.NbShapes() == 0:
        raise WorkpieceError(f"{path}: the STEP file's entities translated to no shape; export the part's "
                             "solid body again")
    shape = reader.OneShape()
    metres_per_unit = reader.SystemLengthUnit() * 1e-3  # the kernel's unit, stated in mm
    names = _step_names(reader, shape)
    return shape, units, metres_per_unit, names


def _step_names(reader, shape) -> dict:
    """{_TKey of each named face or solid: its STEP name} (representation item names)."""
    from OCP.TopAbs import TopAbs_FACE, TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer

    tr = reader.WS().TransferReader()
    names = {}
    for kind in (TopAbs_SOLID, TopAbs_FACE):
        ex = TopExp_Explorer(shape, kind)
        while ex.More():
            s = ex.Current()
            ent = tr.EntityFromShapeResult(s, 1)  # as located here, else (an assembly instance)
            if ent is None:  # the representation's shape, without the instance's location
                ent = tr.EntityFromShapeResult(s, -1)
            if ent is not None and hasattr(ent, "Name"):
                n = ent.Name()
                text = n.ToCString() if n is not None else ""
                if text and text.upper() not in ("NONE", "$"):
                    names[_TKey(s)] = text
            ex.Next()
    return names


def _read_iges_file(path: Path):
    from OCP.IFSelect import IFSelect_RetDone
    from OCP.IGESControl import IGESControl_Reader

    reader = IGESControl_Reader()
    status = reader.ReadFile(str(path))
    if status != IFSelect_RetDone:
        raise WorkpieceError(f"{path}: not readable as IGES ({status.name}); export it again from the CAD system")
    gs = reader.IGESModel().GlobalSection()
    flag = gs.UnitFlag()
    unit = gs.UnitName().ToCString() if gs.UnitName() is not None else ""
    if flag < 1 or flag > 11 or (flag == 3 and not unit):
        raise WorkpieceError(f"{path}: the IGES global section states no valid length unit (flag {flag}); "
                             "export it again with units set (mm)")
    if reader.NbRootsForTransfer() == 0:
        raise WorkpieceError(f"{path}: the IGES file contains no shape; export the part's solid body")
    reader.TransferRoots()
    if reader.NbShapes() == 0:
        raise WorkpieceError(f"{path}: the IGES file's entities translated to no shape")
    shape = reader.OneShape()
    metres_per_unit = _cascade_unit_m()
    return _sew_if_surfaces(path, shape), (unit or f"flag {flag}",), metres_per_unit, {}


def _cascade_unit_m() -> float:
    """Metres per unit of the shapes the IGES translator produces (``xstep.cascade.unit``)."""
    from OCP.Interface import Interface_Static

    name = (Interface_Static.CVal_s("xstep.cascade.unit") or "MM").upper()
    scale = {"MM": 1e-3, "M": 1.0, "CM": 1e-2, "INCH": 0.0254, "IN": 0.0254, "FT": 0.3048,
             "MI": 1609.344, "KM": 1e3, "MIL": 2.54e-5, "UM": 1e-6, "MC": 1e-6, "NM": 1e-9}
    if name not in scale:
        raise WorkpieceError(f"unknown kernel length unit xstep.cascade.unit = {name!r}")
    return scale[name]


def _sew_if_surfaces(path: Path, shape, tolerance: float = 1e-3):
    """IGES files often carry a solid as loose trimmed surfaces: sew them (``tolerance`` in
    kernel units, mm) and make a solid of every closed shell. Returns ``shape`` unchanged when it
    has solids already or nothing closes."""
    from OCP.BRep import BRep_Builder, BRep_Tool
    from OCP.BRepBuilderAPI import BRepBuilderAPI_MakeSolid, BRepBuilderAPI_Sewing
    from OCP.BRepLib import BRepLib
    from OCP.TopAbs import TopAbs_FACE, TopAbs_SHELL, TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS, TopoDS_Compound

    if TopExp_Explorer(shape, TopAbs_SOLID).More() or not TopExp_Explorer(shape, TopAbs_FACE).More():
        return shape
    sew = BRepBuilderAPI_Sewing(tolerance)
    ex = TopExp_Explorer(shape, TopAbs_FACE)
    while ex.More():
        sew.Add(ex.Current())
        ex.Next()
    sew.Perform()
    comp, builder, n = TopoDS_Compound(), BRep_Builder(), 0
    builder.MakeCompound(comp)
    ex = TopExp_Explorer(sew.SewedShape(), TopAbs_SHELL)
    while ex.More():
        shell = TopoDS.Shell(ex.Current())
        if BRep_Tool.IsClosed_s(shell):
            solid = BRepBuilderAPI_MakeSolid(shell).Solid()
            BRepLib.OrientClosedSolid_s(solid)
            builder.Add(comp, solid)
            n += 1
        ex.Next()
    if n == 0:
        return shape
    log.warning("%s: the IGES file has surfaces but no solid; sewed them into %d closed solid(s)", path, n)
    return comp


class _TKey:
    """Dictionary key of a sub-shape: same TShape and location (orientation ignored)."""

    __slots__ = ("s", "h")

    def __init__(self, s):
        from OCP.TopAbs import TopAbs_FORWARD

        self.s = s
        self.h = hash(s.Oriented(TopAbs_FORWARD))

    def __hash__(self) -> int:
        return self.h

    def __eq__(self, other) -> bool:
        return self.s.IsSame(other.s)


def _solids(path: Path, shape) -> list:
    """The closed solids of ``shape``; an error naming the file when there are none."""
    from OCP.BRep import BRep_Tool
    from OCP.TopAbs import TopAbs_FACE, TopAbs_SHELL, TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    def count(kind, avoid=None):
        ex = TopExp_Explorer(shape, kind) if avoid is None else TopExp_Explorer(shape, kind, avoid)
        n = 0
        while ex.More():
            n += 1
            ex.Next()
        return n

    solids = []
    ex = TopExp_Explorer(shape, TopAbs_SOLID)
    while ex.More():
        solids.append(TopoDS.Solid(ex.Current()))
        ex.Next()
    if not solids:
        shells, faces = count(TopAbs_SHELL), count(TopAbs_FACE)
        raise WorkpieceError(f"{path}: no solid in the file, only {shells} shell(s) and {faces} face(s) "
                             "(a surface model); holes need the material side, so export the part as a "
                             "solid body (or sew the surfaces into a closed solid in the CAD system)")
    for i, s in enumerate(solids):
        ex = TopExp_Explorer(s, TopAbs_SHELL)
        while ex.More():
            if not BRep_Tool.IsClosed_s(ex.Current()):
                raise WorkpieceError(f"{path}: solid {i + 1} is bounded by an open shell (free edges), so "
                                     "inside and outside are undefined; repair or re-export it as a closed solid")
            ex.Next()
    loose = count(TopAbs_FACE, TopAbs_SHELL)
    if loose:
        log.warning("%s: %d face(s) outside any solid are ignored", path, loose)
    return solids


# ---------------------------------------------------------------------------- hole finding


@dataclass
class _Cand:
    face: object  # TopoDS_Face
    kind: str  # "cyl" or "cone"
    p0: np.ndarray  # a point on the axis
    axis: np.ndarray  # unit axis direction (of the surface's frame)
    radius: float  # cylinder radius; cone: reference radius at p0
    semi_angle: float  # cone half-angle (rad), 0 for a cylinder


def _vec(p) -> np.ndarray:
    return np.array(p.Coord(), dtype=np.float64)


def _face_normal(face, u: float, v: float) -> np.ndarray | None:
    """Unit normal of ``face`` at (u, v), pointing out of the material (face orientation applied)."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.gp import gp_Pnt, gp_Vec
    from OCP.TopAbs import TopAbs_REVERSED

    s = BRepAdaptor_Surface(face)
    p, du, dv = gp_Pnt(), gp_Vec(), gp_Vec()
    s.D1(u, v, p, du, dv)
    n = np.cross(_vec(du), _vec(dv))
    nn = np.linalg.norm(n)
    if nn < 1e-12:
        return None
    n /= nn
    return -n if face.Orientation() == TopAbs_REVERSED else n


def _candidate(face, fit_tol: float) -> _Cand | None:
    """Step 2: the face as a concave cylinder/cone candidate, or None. A face on a B-spline or
    revolved surface (IGES surface models, some STEP exporters) counts when the kernel recognises
    it as a cylinder or cone within ``fit_tol`` (kernel units)."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepTools import BRepTools
    from OCP.GeomAbs import GeomAbs_BezierSurface, GeomAbs_BSplineSurface, GeomAbs_Cone, GeomAbs_Cylinder, \
        GeomAbs_SurfaceOfRevolution
    from OCP.gp import gp_Cone, gp_Cylinder
    from OCP.ShapeAnalysis import ShapeAnalysis_CanonicalRecognition

    s = BRepAdaptor_Surface(face)
    t = s.GetType()
    if t == GeomAbs_Cylinder:
        g = s.Cylinder()
        kind, r, ang = "cyl", g.Radius(), 0.0
    elif t == GeomAbs_Cone:
        g = s.Cone()
        kind, r, ang = "cone", g.RefRadius(), g.SemiAngle()
    elif t in (GeomAbs_BSplineSurface, GeomAbs_BezierSurface, GeomAbs_SurfaceOfRevolution):
        rec = ShapeAnalysis_CanonicalRecognition(face)
        g = gp_Cylinder()
        if rec.IsCylinder(fit_tol, g):
            kind, r, ang = "cyl", g.Radius(), 0.0
        else:
            g = gp_Cone()
            if not rec.IsCone(fit_tol, g):
                return None
            kind, r, ang = "cone", g.RefRadius(), g.SemiAngle()
    else:
        return None
    ax = g.Axis()
    p0, a = _vec(ax.Location()), _vec(ax.Direction())
    u0, u1, v0, v1 = BRepTools.UVBounds_s(face)
    um, vm = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
    n = _face_normal(face, um, vm)
    if n is None:
        return None
    p = _vec(s.Value(um, vm))
    radial = (p - p0) - ((p - p0) @ a) * a
    if np.linalg.norm(radial) < 1e-9:
        return None
    if n @ radial >= 0:  # normal points away from the axis: material inside (boss, pin, shaft)
        return None
    return _Cand(face, kind, p0, a, r, ang)


def _coaxial(a: _Cand, b: _Cand, dist_tol: float) -> bool:
    if np.linalg.norm(np.cross(a.axis, b.axis)) > ANGLE_TOL_RAD:
        return False
    d = b.p0 - a.p0
    return float(np.linalg.norm(d - (d @ a.axis) * a.axis)) <= dist_tol


def _edge_samples(edge, n: int = 17) -> np.ndarray:
    """(n, 3) points along an edge (kernel units)."""
    from OCP.BRepAdaptor import BRepAdaptor_Curve

    c = BRepAdaptor_Curve(edge)
    ts = np.linspace(c.FirstParameter(), c.LastParameter(), n)
    return np.array([_vec(c.Value(float(t))) for t in ts])


def _normal_beyond(edge, face) -> np.ndarray | None:
    """Normal (out of the material) of ``face`` at the middle of ``edge``, through its pcurve."""
    from OCP.BRepAdaptor import BRepAdaptor_Curve2d

    try:
        c2 = BRepAdaptor_Curve2d(edge, face)
    except Exception:  # no pcurve on this face
        return None
    t = 0.5 * (c2.FirstParameter() + c2.LastParameter())
    uv = c2.Value(t)
    return _face_normal(face, uv.X(), uv.Y())


def _axis_hit(faces: list, p0: np.ndarray, axis: np.ndarray, t_near: float) -> float | None:
    """Axial coordinate (from p0 along axis) where the axis line meets the surfaces of ``faces``,
    the hit nearest ``t_near``; None if it meets none."""
    from OCP.BRep import BRep_Tool
    from OCP.Geom import Geom_Line
    from OCP.GeomAPI import GeomAPI_IntCS
    from OCP.gp import gp_Dir, gp_Pnt

    line = Geom_Line(gp_Pnt(*map(float, p0)), gp_Dir(*map(float, axis)))
    best = None
    for f in faces:
        inter = GeomAPI_IntCS(line, BRep_Tool.Surface_s(f))
        if not inter.IsDone():
            continue
        for i in range(1, inter.NbPoints() + 1):
            t = float((_vec(inter.Point(i)) - p0) @ axis)
            if best is None or abs(t - t_near) < abs(best - t_near):
                best = t
    return best


def _rim_plane_t(points: np.ndarray, p0: np.ndarray, axis: np.ndarray) -> float:
    """Axial coordinate at the axis of the plane t = a + b.u fitted to rim points (fallback)."""
    d = points - p0
    t = d @ axis
    perp = d - t[:, None] * axis
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    A = np.column_stack([np.ones(len(t)), perp @ e1, perp @ e2])
    return float(np.linalg.lstsq(A, t, rcond=None)[0][0])


def _max_gap(faces_cyl: list[_Cand], p0: np.ndarray, axis: np.ndarray) -> float:
    """Largest angular gap (rad) around the axis left by the cylinder faces' parameter ranges."""
    from OCP.BRepAdaptor import BRepAdaptor_Surface
    from OCP.BRepTools import BRepTools

    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    angles = []
    for c in faces_cyl:
        s = BRepAdaptor_Surface(c.face)
        u0, u1, v0, v1 = BRepTools.UVBounds_s(c.face)
        for u in np.linspace(u0, u1, 73):  # a uv grid: free-form faces need not run around in u
            for v in np.linspace(v0, v1, 3):
                d = _vec(s.Value(float(u), float(v))) - p0
                angles.append(math.atan2(d @ e2, d @ e1))
    a = np.sort(np.mod(angles, 2 * np.pi))
    return float(np.max(np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))))


def _holes_of_solid(solid, approach: np.ndarray, dist_tol: float, fit_tol: float) -> list[dict]:
    """Steps 2-5 for one solid: list of raw hole dicts in kernel units."""
    from OCP.BRep import BRep_Tool
    from OCP.OCP.collections import IndexedDataMap_TopoDS_Shape_List_TopoDS_Shape_TopTools_ShapeMapHasher as EFMap
    from OCP.TopAbs import TopAbs_EDGE, TopAbs_FACE
    from OCP.TopExp import TopExp, TopExp_Explorer
    from OCP.TopoDS import TopoDS

    cands: list[_Cand] = []
    ex = TopExp_Explorer(solid, TopAbs_FACE)
    seen = set()
    while ex.More():
        f = TopoDS.Face(ex.Current())
        k = _TKey(f)
        if k not in seen:
            seen.add(k)
            c = _candidate(f, fit_tol)
            if c is not None:
                cands.append(c)
        ex.Next()
    if not cands:
        return []
    index = {_TKey(c.face): i for i, c in enumerate(cands)}
    ef = EFMap()
    TopExp.MapShapesAndAncestors_s(solid, TopAbs_EDGE, TopAbs_FACE, ef)

    # Step 3: union-find over candidates sharing an edge and an axis.
    parent = list(range(len(cands)))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    edge_faces = []  # (edge, [face, ...]) for every edge of a candidate face
    for i in range(1, ef.Extent() + 1):
        edge = TopoDS.Edge(ef.FindKey(i))
        faces = [TopoDS.Face(f) for f in ef.FindFromIndex(i)]
        ids = {index[_TKey(f)] for f in faces if _TKey(f) in index}
        if not ids:
            continue
        edge_faces.append((edge, faces, ids))
        ids = sorted(ids)
        for j in ids[1:]:
            if _coaxial(cands[ids[0]], cands[j], dist_tol):
                parent[find(j)] = find(ids[0])
    groups: dict[int, list[int]] = {}
    for i in range(len(cands)):
        groups.setdefault(find(i), []).append(i)

    raw = []
    for members in groups.values():
        cyls = [cands[i] for i in members if cands[i].kind == "cyl"]
        if not cyls:
            continue
        ref = cyls[0]
        p0, axis, r = ref.p0, ref.axis, min(c.radius for c in cyls)
        mem = set(members)
        key = _key_slot(edge_faces, mem, index, p0, axis, r)
        if key is None and _max_gap(cyls, p0, axis) > MAX_GAP_RAD:
            continue  # a partial cylinder: fillet, slot end, cut-open hole
        slot_sides = {id(e) for e in key[2]} if key else set()
        # Step 4: boundary edges (shared with a face outside the group), by end.
        rims = []  # (points (n, 3), t (n,), edge length, [outside faces], edge)
        t_all = []  # axial extent of the whole group: every edge, and the apex of a cone
        cyl_t = []  # axial coordinates on the cylinder faces' edges
        for edge, faces, ids in edge_faces:
            if not (ids & mem) or id(edge) in slot_sides:  # a key slot's sides are not rims
                continue
            if BRep_Tool.Degenerated_s(edge):
                t_all.append(np.array([(_vec(BRep_Tool.Pnt_s(TopExp.FirstVertex_s(edge))) - p0) @ axis]))
                continue
            pts = _edge_samples(edge)
            t = (pts - p0) @ axis
            t_all.append(t)
            if any(cands[i].kind == "cyl" for i in ids & mem):
                cyl_t.append(t)
            outside = [f for f in faces if _TKey(f) not in index or index[_TKey(f)] not in mem]
            if outside:
                length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
                rims.append((pts, t, max(length, 1e-12), outside, edge))
        if not rims:
            continue
        t_cat = np.concatenate(t_all)
        mid = 0.5 * (t_cat.min() + t_cat.max())
        ends = []
        for sign in (1.0, -1.0):
            sel = [rm for rm in rims if sign * (rm[1].mean() - mid) > 0]
            d = sign * axis
            if not sel:
                ends.append({"dir": d, "open": False, "rims": []})
                continue
            agree, w = 0.0, 0.0
            for pts, t, length, outside, edge in sel:
                for f in outside:
                    n = _normal_beyond(edge, f)
                    if n is not None:
                        agree += length * float(n @ d)
                        w += length
            ends.append({"dir": d, "open": w > 0 and agree / w > 0.0, "rims": sel})
        open_ends = [e for e in ends if e["open"]]
        if not open_ends:
            continue  # an internal void
        entry = max(open_ends, key=lambda e: float(e["dir"] @ approach))
        other = ends[1] if entry is ends[0] else ends[0]
        out = entry["dir"]
        # Step 5: centre and depth (axial coordinates t measured along ``out`` from p0).
        def end_t(e):
            pts = np.concatenate([rm[0] for rm in e["rims"]])
            faces = []
            for rm in e["rims"]:
                for f in rm[3]:
                    if not any(f.IsSame(g) for g in faces):
                        faces.append(f)
            t_near = float(((pts - p0) @ out).mean())
            hit = _axis_hit(faces, p0, out, t_near)
            if hit is None or abs(hit - t_near) > 2.0 * r + 1e-9 + np.ptp((pts - p0) @ out):
                hit = _rim_plane_t(pts, p0, out)
            return hit

        t_entry = end_t(entry)
        through = other["open"]
        s_out = float(out @ axis)  # +1 or -1: axial coordinates along ``out``
        t_wall = np.concatenate(cyl_t) * s_out
        t_far = end_t(other) if through else float(t_wall.min())
        depth = t_entry - t_far
        if depth <= 0:
            continue
        centre = p0 + t_entry * out
        # chamfer: the entry cones (above the cylinder's top along ``out``)
        cyl_top = float(t_wall.max())
        chamfer, chamfer_ang = 0.0, 0.0
        for i in members:
            c = cands[i]
            if c.kind != "cone":
                continue
            for edge, faces, ids in edge_faces:
                if i not in ids or BRep_Tool.Degenerated_s(edge):
                    continue
                pts = _edge_samples(edge, 9)
                d = pts - p0
                t = d @ out
                if t.mean() < cyl_top - 1e-9:
                    continue  # a drill point or a cone below the wall
                rad = np.linalg.norm(d - np.outer(d @ axis, axis), axis=1)
                if rad.max() - r > chamfer:
                    chamfer, chamfer_ang = float(rad.max() - r), abs(float(c.semi_angle))
        raw.append({"centre": centre, "axis": out.copy(), "diameter": 2.0 * r, "depth": depth,
                    "through": through, "chamfer": chamfer, "chamfer_angle": chamfer_ang,
                    "faces": [cands[i].face for i in members], **({"key": key[:2]} if key else {})})
    return raw


def _key_slot(edge_faces: list, mem: set, index: dict, p0: np.ndarray, axis: np.ndarray, r: float):
    """A bore cut open by a key slot (cad/detect.py's step 6 on the B-rep, its geometry
    ``detect.slot_geometry``): the group's boundary edges that run along the axis are the slot's
    sides, the planes beyond them its walls.
    (direction (3,), (width, depth beyond the radius) in kernel units, the side edges) or None."""
    from OCP.BRep import BRep_Tool
    from OCP.TopAbs import TopAbs_VERTEX
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopoDS import TopoDS

    sides = []  # (radial offset of the edge (3,), its normal beyond, the wall face, the edge)
    for edge, faces, ids in edge_faces:
        if not (ids & mem) or BRep_Tool.Degenerated_s(edge):
            continue
        pts = _edge_samples(edge, 5)
        d = pts[-1] - pts[0]
        if np.linalg.norm(d) < 1e-9 or abs(d @ axis) < AXIAL_COS * np.linalg.norm(d):
            continue
        u = pts.mean(axis=0) - p0
        for f in faces:
            if _TKey(f) not in index or index[_TKey(f)] not in mem:
                sides.append((u - (u @ axis) * axis, _normal_beyond(edge, f), f, edge))
    if len(sides) < 2 or any(n is None for _, n, _, _ in sides):
        return None
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    E = np.stack([e1, np.cross(axis, e1)])  # the plane across the axis: rows e1, e2 = axis × e1
    wall = []
    for _, _, f, _ in sides:
        ex = TopExp_Explorer(f, TopAbs_VERTEX)
        while ex.More():
            wall.append(_vec(BRep_Tool.Pnt_s(TopoDS.Vertex(ex.Current()))) - p0)
            ex.Next()
    slot = slot_geometry(np.array([u for u, *_ in sides]) @ E.T, np.array([n for _, n, _, _ in sides]) @ E.T,
                         np.array(wall) @ E.T, r, 1e-4 * r)
    if slot is None:
        return None
    x, width, depth = slot
    return x @ E, (width, depth), [e for *_, e in sides]


# ---------------------------------------------------------------------------- tessellation


def tessellate(shape, tolerance: float, angular_tolerance_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of ``shape`` meshed with linear deflection
    ``tolerance`` (kernel units) and angular deflection ``angular_tolerance_rad``; triangles wound
    counter-clockwise seen from outside the material. Vertices are not merged across faces."""
    from OCP.BRep import BRep_Tool
    from OCP.BRepMesh import BRepMesh_IncrementalMesh
    from OCP.TopAbs import TopAbs_FACE, TopAbs_REVERSED
    from OCP.TopExp import TopExp_Explorer
    from OCP.TopLoc import TopLoc_Location
    from OCP.TopoDS import TopoDS

    mesher = BRepMesh_IncrementalMesh(shape, float(tolerance), False, float(angular_tolerance_rad), True)
    mesher.Perform()
    verts, tris, off = [], [], 0
    ex = TopExp_Explorer(shape, TopAbs_FACE)
    while ex.More():
        f = TopoDS.Face(ex.Current())
        loc = TopLoc_Location()
        tri = BRep_Tool.Triangulation_s(f, loc)
        ex.Next()
        if tri is None or tri.NbTriangles() == 0:
            continue
        trsf = loc.Transformation()
        nn = tri.NbNodes()
        v = np.empty((nn, 3))
        for i in range(nn):
            v[i] = tri.Node(i + 1).Transformed(trsf).Coord()
        t = np.array([tri.Triangle(i + 1).Get() for i in range(tri.NbTriangles())], dtype=np.int64) - 1
        if f.Orientation() == TopAbs_REVERSED:
            t = t[:, ::-1]
        verts.append(v)
        tris.append(t + off)
        off += nn
    if not tris:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.vstack(verts), np.vstack(tris)


def _mesh_of(path: Path, solids: list, deflection: float, angular_tolerance_rad: float,
             m_per_unit: float) -> trimesh.Trimesh:
    """The solids (loose faces would leave it open) tessellated at ``deflection`` (kernel units),
    merged and in metres; an error naming the file when nothing tessellates."""
    from OCP.BRep import BRep_Builder
    from OCP.TopoDS import TopoDS_Compound

    comp, builder = TopoDS_Compound(), BRep_Builder()
    builder.MakeCompound(comp)
    for s in solids:
        builder.Add(comp, s)
    v, f = tessellate(comp, MESH_DEFLECTION_FRACTION * deflection, angular_tolerance_rad)
    if len(f) == 0:
        raise WorkpieceError(f"{path}: the solid could not be tessellated (no triangles); check the "
                             "shape in the CAD system (degenerate faces?)")
    mesh = trimesh.Trimesh(v * m_per_unit, f, process=False)
    mesh.merge_vertices(digits_vertex=9)
    f = mesh.faces  # drop the triangles that collapse at a cone apex or a pole once merged
    mesh.update_faces((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    mesh.remove_unreferenced_vertices()
    return mesh


# ------------------------------------------------------------------------------ public API


def read_step(path: str | os.PathLike, min_diameter: float = DEFAULT_MIN_DIAMETER_M,
              max_diameter: float = DEFAULT_MAX_DIAMETER_M, names: list[str] | tuple[str, ...] | None = None,
              tolerance_m: float = DEFAULT_TOLERANCE_M,
              angular_tolerance_rad: float = DEFAULT_ANGULAR_TOLERANCE_RAD,
              approach=(0.0, 0.0, 1.0)) -> StepPart:
    """Holes, mesh and details of a STEP/IGES part (method in the module docstring).

    min_diameter, max_diameter: metres; holes outside are left out (and listed in ``skipped``).
    names: glob patterns (case-insensitive); when given, keep only holes whose face names, hole
      name or solid name match one of them.
    tolerance_m: tessellation chord tolerance, metres; angular_tolerance_rad: radians.
    approach: (3,) side the part is worked from: picks the entry of a through hole, and becomes
      the Workpiece's approach.
    Every refusal is a WorkpieceError naming the file and the fix."""
    path = Path(path)
    if not (0 < min_diameter <= max_diameter):
        raise WorkpieceError(f"{path}: diameter range {min_diameter} .. {max_diameter} m is empty or "
                             "not positive; give 0 < min_diameter <= max_diameter in metres")
    if not (tolerance_m > 0 and angular_tolerance_rad > 0):
        raise WorkpieceError(f"{path}: tessellation tolerances must be positive (tolerance_m "
                             f"{tolerance_m}, angular_tolerance_rad {angular_tolerance_rad})")
    approach = np.asarray(approach, float)
    if approach.shape != (3,) or not np.isfinite(approach).all() or np.linalg.norm(approach) < 1e-9:
        raise WorkpieceError(f"{path}: approach {approach.tolist()} must be a non-zero 3-vector")
    approach = approach / np.linalg.norm(approach)

    shape, units, m_per_unit, step_names = _read_shape(path)
    solids = _solids(path, shape)
    unit_per_m = 1.0 / m_per_unit

    mesh = _mesh_of(path, solids, tolerance_m * unit_per_m, angular_tolerance_rad, m_per_unit)
    from peghole.cad.step_prism import step_prismatic_holes

    found = []  # raw hole dicts (kernel units) with the names the file gives
    for k, solid in enumerate(solids):
        solid_name = step_names.get(_TKey(solid), "")
        # round holes from the cylinders and cones, square/rect ones from the planar walls (step_prism.py)
        holes = _holes_of_solid(solid, approach, AXIS_TOL_M * unit_per_m, FIT_TOL_M * unit_per_m)
        holes += step_prismatic_holes(solid, mesh, m_per_unit, approach, min_diameter, max_diameter)
        for h in holes:
            fnames = tuple(dict.fromkeys(n for f in h["faces"] if (n := step_names.get(_TKey(f)))))
            found.append(dict(h, face_names=fnames, solid=solid_name, solid_index=k))

    # Step 6: filters, names, Hole records (metres).
    found.sort(key=lambda h: (round(float(h["centre"][0] * m_per_unit), 6),
                              round(float(h["centre"][1] * m_per_unit), 6),
                              round(float(h["centre"][2] * m_per_unit), 6)))
    for i, h in enumerate(found):
        h["name"] = h["face_names"][0] if h["face_names"] else f"hole{i + 1}"
    pats = [p.lower() for p in names] if names else None
    kept, skipped = [], []
    for h in found:
        d_m = h["diameter"] * m_per_unit
        label = f"{h['name']} (d = {d_m * 1e3:.3f} mm)"
        if "size" not in h and not (min_diameter <= d_m <= max_diameter):  # square/rect: sides checked
            skipped.append(f"{label}: diameter outside {min_diameter * 1e3:g} .. {max_diameter * 1e3:g} mm")
            continue
        if pats is not None:
            cands = [h["name"], *h["face_names"], *( [h["solid"]] if h["solid"] else [])]
            if not any(fnmatch.fnmatchcase(c.lower(), p) for c in cands for p in pats):
                skipped.append(f"{label}: no name matches {list(names)}")
                continue
        kept.append(h)
    if not kept:
        what = (f"{len(found)} hole(s) found: " + "; ".join(skipped)) if found else "no holes found in the B-rep"
        raise WorkpieceError(
            f"{path}: no holes with diameter {min_diameter * 1e3:g} .. {max_diameter * 1e3:g} mm"
            + (f" and names matching {list(names)}" if names else "") + f" ({what}); widen the "
            "diameter range or the name filter, or annotate the holes in a YAML workpiece")
    used: dict[str, int] = {}
    features = []
    for h in kept:
        name = h["name"]
        if name in used:
            used[name] += 1
            name = f"{name}_{used[name]}"
        else:
            used[name] = 1
        if "size" in h:
            hole = Hole.prismatic(name, h["centre"] * m_per_unit, h["axis"], tuple(np.multiply(h["size"], m_per_unit)),
                                  h["depth"] * m_per_unit, x_axis=h["x_axis"], through=bool(h["through"]))
        else:
            slot = {} if "key" not in h else {"x_axis": h["key"][0],
                                              "key": tuple(np.multiply(h["key"][1], m_per_unit))}
            hole = Hole(name, h["centre"] * m_per_unit, h["axis"], h["diameter"] * m_per_unit,
                        h["depth"] * m_per_unit, through=bool(h["through"]), **slot)
        features.append(HoleFeature(
            hole=hole, through=bool(h["through"]), chamfer_m=h["chamfer"] * m_per_unit,
            chamfer_angle_rad=h["chamfer_angle"], entry_diameter_m=(h["diameter"] + 2 * h["chamfer"]) * m_per_unit,
            face_names=h["face_names"], solid=h["solid"], n_faces=len(h["faces"])))
    part_name = next((h["solid"] for h in found if h["solid"]), "") or path.stem
    try:
        wp = Workpiece(part_name, mesh, [ft.hole for ft in features], approach)
    except WorkpieceError as e:
        raise WorkpieceError(f"{path}: {e}") from e
    return StepPart(path, wp, features, units, m_per_unit, tolerance_m, angular_tolerance_rad, skipped)


def load_step(path: str | os.PathLike, min_diameter: float = DEFAULT_MIN_DIAMETER_M,
              max_diameter: float = DEFAULT_MAX_DIAMETER_M, names: list[str] | tuple[str, ...] | None = None,
              tolerance_m: float = DEFAULT_TOLERANCE_M,
              angular_tolerance_rad: float = DEFAULT_ANGULAR_TOLERANCE_RAD,
              approach=(0.0, 0.0, 1.0)) -> Workpiece:
    """A Workpiece (metres, the file's frame) from a STEP/IGES file: holes from the B-rep, mesh
    tessellated at ``tolerance_m``. Arguments as :func:`read_step`. The result of reading a file
    is kept while the file is unchanged (size, mtime); each call returns its own copy."""
    path = Path(path)
    try:
        st = path.stat()
        stamp = (st.st_mtime_ns, st.st_size)
    except OSError:
        stamp = None  # read_step says what is wrong with the path
    args = (float(min_diameter), float(max_diameter), tuple(names) if names else None, float(tolerance_m),
            float(angular_tolerance_rad), tuple(float(x) for x in np.asarray(approach, float).reshape(-1)))
    if stamp is None:
        wp = read_step(path, *args).workpiece
    else:
        wp = _read_cached(str(path.resolve()), stamp, args).workpiece
    return Workpiece(wp.name, wp.mesh.copy(), list(wp.holes), wp.approach.copy())


@functools.lru_cache(maxsize=8)
def _read_cached(path: str, stamp: tuple, args: tuple) -> StepPart:
    return read_step(Path(path), *args)
