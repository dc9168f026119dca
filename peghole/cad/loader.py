"""User workpieces from YAML: a mesh file plus hole annotations, in mm or m.

Format (lengths in ``units``; the axis is unitless)::

    name: bracket            # optional, default: the YAML file's stem
    mesh: bracket.stl        # STL / OBJ / PLY, relative to the YAML file
    units: mm                # required: mm or m
    approach: [0, 0, 1]      # optional: the side the part is worked from (default +z)
    resting_face: top        # optional: the face it lies on (top, bottom, +x, ... or a stable pose
                             # index, peghole.cad.resting), or rest_normal: [0, 0, 1], the part-frame
                             # direction onto the table; default: the face opposite approach
    holes:                   # optional: when absent or empty, holes are detected from the mesh
      - {name: h1, center: [10, 20, 0], axis: [0, 0, 1], diameter: 8, depth: 12}
      - {name: h2, center: [30, 20, 0], axis: [0, 0, 1], diameter: 6, depth: 20,
         through: false, insert_fraction: 0.7}   # a blind hole, the peg 14 mm in
      - {name: h3, center: [50, 20, 0], axis: [0, 0, 1], diameter: 6, depth: 12, insert_depth: 8}

``through`` (optional): the hole goes through the part; absent, it is read from the mesh (is
there material just beyond the hole's depth on its axis?). ``insert_depth`` (optional, in
``units``): how deep the peg goes; absent, a through hole its whole depth, a blind hole
``insert_fraction`` (default 0.8) of its depth (peghole.control.insert_plan).

Square and rectangular holes (``shape``, default ``round``)::

      - {name: s1, shape: square, size: [10, 10], center: [70, 20, 0], axis: [0, 0, 1], depth: 12,
         yaw_deg: 15}             # the w side turned 15 deg about the axis from the reference x
      - {name: r1, shape: rect, width: 12, height: 6, center: [90, 20, 0], axis: [0, 0, 1], depth: 12,
         x_axis: [0, 1, 0]}       # the w (width) side along the part's +y

``size: [w, h]`` or ``width`` + ``height`` (in ``units``); the w side's direction either as
``x_axis`` (part frame, perpendicular to the axis; it is projected onto the entry plane) or as
``yaw_deg`` about the axis (right hand) from the reference x: the part's +x projected onto the
entry plane (+y when the axis lies within 26° of ±x; ``spatial.frame_from_axis``); neither: the
reference x itself. A square/rect hole's ``diameter`` is its circumscribed circle's √(w² + h²);
leave it out (it is computed) or give exactly that.

A keyed round bore (issue #17; the plug issue's slot): ``key: [width, depth]`` in ``units`` — a
notch in the bore wall ``width`` wide reaching ``depth`` beyond the radius, the bore's whole
depth — towards ``x_axis`` or ``yaw_deg`` (one of them required)::

      - {name: k1, center: [110, 20, 0], axis: [0, 0, 1], diameter: 12, depth: 15, key: [3, 2],
         yaw_deg: 90}

A round hole's ``x_axis``/``yaw_deg`` is refused without a key (it would mean nothing).

``center`` is the centre of the hole's entry circle; ``axis`` the unit vector out of the material.
Everything is converted to metres on load; every refusal is a WorkpieceError naming the file and
the fix.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh
import yaml
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, ValidationError

from peghole.cad.workpiece import Hole, Workpiece
from peghole.errors import WorkpieceError

log = logging.getLogger(__name__)

UNIT_SCALE = {"mm": 1e-3, "m": 1.0}  # metres per unit
EXTENT_RANGE_M = (0.005, 5.0)  # plausible largest bounding-box side of a part, metres
CENTER_SLACK_M = 0.002  # a hole centre may lie at most 0.5 * diameter + this from the surface

Vec3 = tuple[float, float, float]


class HoleSpec(BaseModel):
    """One annotated hole, lengths in the file's units."""

    model_config = ConfigDict(extra="forbid")
    name: str
    center: Vec3
    axis: Vec3
    diameter: float | None = Field(None, gt=0, allow_inf_nan=False)
    depth: float = Field(gt=0, allow_inf_nan=False)
    through: bool | None = None
    insert_depth: PositiveFloat | None = None
    insert_fraction: float = Field(0.8, gt=0.0, le=1.0)
    shape: Literal["round", "square", "rect"] = "round"
    size: tuple[PositiveFloat, PositiveFloat] | None = None
    width: PositiveFloat | None = None
    height: PositiveFloat | None = None
    x_axis: Vec3 | None = None
    yaw_deg: float | None = Field(None, ge=-360.0, le=360.0, allow_inf_nan=False)
    key: tuple[PositiveFloat, PositiveFloat] | None = None


class WorkpieceSpec(BaseModel):
    """The YAML file's top level."""

    model_config = ConfigDict(extra="forbid")
    name: str | None = None
    mesh: str
    units: Literal["mm", "m"]
    approach: Vec3 | None = None
    resting_face: str | int | None = None
    rest_normal: Vec3 | None = None
    holes: list[HoleSpec] | None = None


def _validation_message(path: Path, err: ValidationError) -> str:
    """One line per problem, each with the fix."""
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        if e["loc"] == ("units",):
            fix = "add `units: mm` or `units: m` (the unit of the mesh and of every hole length)"
        elif e["type"] == "extra_forbidden":
            fix = ("unknown key (a typo?); allowed keys: name, mesh, units, approach, resting_face, rest_normal, holes; "
                   "per hole: name, center, axis, diameter, depth, through, insert_depth, insert_fraction, "
                   "shape, size, width, height, x_axis, yaw_deg, key")
        elif e["type"] == "missing":
            fix = "this key is required"
        else:
            fix = e["msg"]
        lines.append(f"  {loc}: {fix}")
    return f"{path}: invalid workpiece YAML:\n" + "\n".join(lines)


def _read_spec(path: Path) -> WorkpieceSpec:
    if not path.is_file():
        raise WorkpieceError(f"workpiece YAML {path} not found; give the path of an existing file "
                             "or a built-in part name (panel, plate)")
    try:
        raw = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise WorkpieceError(f"{path}: not readable as YAML ({e}); fix the syntax") from e
    if not isinstance(raw, dict):
        raise WorkpieceError(f"{path}: the YAML must be a mapping with keys mesh, units, holes; "
                             f"got {type(raw).__name__}")
    try:
        return WorkpieceSpec.model_validate(raw)
    except ValidationError as e:
        raise WorkpieceError(_validation_message(path, e)) from e


def _load_mesh(yaml_path: Path, mesh_path: Path) -> trimesh.Trimesh:
    """The mesh file as one Trimesh in file units (a scene's geometries are merged)."""
    where = f"{yaml_path}: mesh {mesh_path}"
    if not mesh_path.is_file():
        raise WorkpieceError(f"{where} not found; `mesh:` is relative to the YAML file's folder")
    try:
        loaded = trimesh.load(str(mesh_path), process=True)
    except Exception as e:  # trimesh raises many kinds on a corrupt or unknown file
        raise WorkpieceError(f"{where} could not be read ({type(e).__name__}: {e}); "
                             "export it again as STL, OBJ or PLY") from e
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if not geoms:
            raise WorkpieceError(f"{where} contains no triangle geometry (an empty or unreadable "
                                 "file, or a scene with no meshes); export the part's solid body "
                                 "as a triangle mesh (STL, OBJ or PLY)")
        loaded = trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise WorkpieceError(f"{where} has no triangles (empty mesh or a point cloud); "
                             "export the part's solid body as a triangle mesh")
    if not np.isfinite(loaded.vertices).all():
        raise WorkpieceError(f"{where} has NaN or infinite vertices; repair or re-export the mesh")
    return weld(loaded, where)


def weld(mesh: trimesh.Trimesh, where: str = "mesh") -> trimesh.Trimesh:
    """The mesh with coincident vertices merged whatever their normals or texture coordinates
    (an OBJ or GLB split at its UV/normal seams, an STL's triangle soup, a PLY with per-face
    vertices all become one connected surface), degenerate and duplicate faces dropped and the
    winding made consistent (normals out of the solid). Hole detection needs this: it follows
    faces across shared edges, and a seam-split wall is a thousand separate pieces.

    A mesh that is still not watertight afterwards (a real gap) is kept, with a warning naming
    the number of open edges: detection may miss the holes whose walls the gaps cut."""
    mesh = trimesh.Trimesh(mesh.vertices.copy(), mesh.faces.copy(), process=False)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    trimesh.repair.fix_normals(mesh)
    if not mesh.is_watertight:
        open_edges = int(len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)))
        log.warning("%s is not watertight after welding (%d open edges): hole detection may miss holes "
                    "whose walls these gaps cut; repair the mesh or annotate the holes", where, open_edges)
    return mesh


def _check_extent(yaml_path: Path, mesh: trimesh.Trimesh, units: str) -> None:
    """Refuse a mesh (already in metres) whose size is implausible for a part: the mm/m mix-up."""
    lo, hi = EXTENT_RANGE_M
    ext = float(np.max(mesh.extents))
    if ext > hi:
        fix = "the mesh is probably in mm: set `units: mm`" if units == "m" else "check the mesh scale"
    elif ext < lo:
        fix = "the mesh is probably in metres: set `units: m`" if units == "mm" else "check the mesh scale"
    else:
        return
    raise WorkpieceError(f"{yaml_path}: with `units: {units}` the mesh's largest extent is {ext:.4g} m, "
                         f"outside the plausible {lo * 1e3:.0f} mm .. {hi:.0f} m; {fix}")


def is_through(mesh: trimesh.Trimesh, center: np.ndarray, axis: np.ndarray, depth: float) -> bool:
    """A hole is through when the point on its axis 1 mm beyond its depth is outside the solid
    (a blind hole's floor has material there). Needs a watertight mesh (see ``weld``); an open
    mesh is taken as through."""
    if not mesh.is_watertight:
        return True
    beyond = np.asarray(center, float) - (depth + 1e-3) * np.asarray(axis, float)
    return not bool(mesh.contains(beyond[None])[0])


def _make_hole(yaml_path: Path, spec: HoleSpec, scale: float, units: str,
               mesh: trimesh.Trimesh | None = None) -> Hole:
    axis = np.asarray(spec.axis, float)
    n = float(np.linalg.norm(axis))
    if n < 1e-9:
        raise WorkpieceError(f"{yaml_path}: hole {spec.name!r}: axis is zero; give the unit vector "
                             "pointing out of the material, e.g. [0, 0, 1]")
    if abs(n - 1.0) > 1e-3:
        unit = np.round(axis / n, 6).tolist()
        raise WorkpieceError(f"{yaml_path}: hole {spec.name!r}: axis {axis.tolist()} has length {n:.4f}, "
                             f"not 1 (the axis is unitless, not in {units}); use {unit}")
    center, axis = np.asarray(spec.center, float) * scale, axis / n
    through = spec.through
    if through is None:
        through = True if mesh is None else is_through(mesh, center, axis, spec.depth * scale)
    kw = dict(through=through, insert_depth=None if spec.insert_depth is None else spec.insert_depth * scale,
              insert_fraction=spec.insert_fraction)
    try:
        if spec.shape == "round":
            slot = {} if spec.key is None else {"key": (spec.key[0] * scale, spec.key[1] * scale),
                                                "x_axis": _x_axis(yaml_path, spec, axis)}
            return Hole(spec.name, center, axis, _round_diameter(yaml_path, spec) * scale, spec.depth * scale,
                        **kw, **slot)
        if spec.key is not None:
            raise WorkpieceError(f"hole {spec.name!r}: a key slot is for a round bore, not a {spec.shape} hole")
        w, h = _prismatic_size(yaml_path, spec)
        hole = Hole.prismatic(spec.name, center, axis, (w * scale, h * scale), spec.depth * scale,
                              x_axis=_x_axis(yaml_path, spec, axis), **kw)
    except WorkpieceError as e:
        raise WorkpieceError(f"{yaml_path}: {e}") from e
    if spec.shape == "square" and hole.shape != "square":
        raise WorkpieceError(f"{yaml_path}: hole {spec.name!r}: shape square but size {w:g} x {h:g} {units}; "
                             "give w = h or shape: rect")
    if spec.diameter is not None and abs(spec.diameter * scale - hole.diameter) > 1e-3 * hole.diameter:
        raise WorkpieceError(f"{yaml_path}: hole {spec.name!r}: a {spec.shape} hole's diameter is its circumscribed "
                             f"circle's √(w² + h²) = {hole.diameter / scale:.4g} {units}, not {spec.diameter:g}; "
                             "leave `diameter` out")
    return hole


def _round_diameter(yaml_path: Path, spec: HoleSpec) -> float:
    """A round hole's diameter (file units); size, width and height refused, x_axis and yaw_deg
    without a key."""
    extra = [k for k in ("size", "width", "height") + (("x_axis", "yaw_deg") if spec.key is None else ())
             if getattr(spec, k) is not None]
    if extra:
        raise WorkpieceError(f"{yaml_path}: hole {spec.name!r}: {', '.join(extra)} given for a round hole; "
                             "add `shape: square` or `shape: rect` (or `key: [width, depth]` for a keyed bore's "
                             "direction), or leave them out")
    if spec.key is not None and spec.x_axis is None and spec.yaw_deg is None:
        raise WorkpieceError(f"{yaml_path}: hole {spec.name!r}: a keyed bore needs the key's direction: "
                             "`x_axis` (part frame) or `yaw_deg` about the axis")
    if spec.diameter is None:
        raise WorkpieceError(f"{yaml_path}: hole {spec.name!r}: a round hole needs `diameter`")
    return spec.diameter


def _prismatic_size(yaml_path: Path, spec: HoleSpec) -> tuple[float, float]:
    """(w, h) of a square/rect hole in file units, from ``size`` or ``width`` + ``height``."""
    if spec.size is not None and (spec.width is not None or spec.height is not None):
        raise WorkpieceError(f"{yaml_path}: hole {spec.name!r}: give `size: [w, h]` or `width` + `height`, not both")
    if spec.size is not None:
        return float(spec.size[0]), float(spec.size[1])
    if spec.width is not None and spec.height is not None:
        return float(spec.width), float(spec.height)
    if spec.shape == "square" and (spec.width or spec.height):
        side = float(spec.width or spec.height)
        return side, side
    raise WorkpieceError(f"{yaml_path}: hole {spec.name!r}: a {spec.shape} hole needs `size: [w, h]` "
                         "(or `width` and `height`) in the file's units")


def _x_axis(yaml_path: Path, spec: HoleSpec, axis: np.ndarray) -> np.ndarray | None:
    """The w side's direction (part frame) from ``x_axis`` or ``yaw_deg`` about the axis from the
    reference x (``spatial.frame_from_axis``); None: the reference x."""
    from peghole import spatial

    if spec.x_axis is not None and spec.yaw_deg is not None:
        raise WorkpieceError(f"{yaml_path}: hole {spec.name!r}: give `x_axis` or `yaw_deg`, not both")
    if spec.x_axis is not None:
        return np.asarray(spec.x_axis, float)
    if spec.yaw_deg is None:
        return None
    F = spatial.frame_from_axis(axis)
    a = np.radians(spec.yaw_deg)
    return np.cos(a) * F[:3, 0] + np.sin(a) * F[:3, 1]


def _check_centers(yaml_path: Path, mesh: trimesh.Trimesh, holes: list[Hole], units: str) -> None:
    """Each entry centre lies in its opening, so the nearest surface point (the rim) is about one
    radius away: refuse a centre farther than 0.5 * diameter + CENTER_SLACK_M from the surface."""
    centers = np.array([h.center for h in holes])
    _, dist, _ = trimesh.proximity.closest_point(mesh, centers)
    scale = UNIT_SCALE[units]
    for h, d in zip(holes, dist):
        allowed = 0.5 * h.diameter + CENTER_SLACK_M
        if d > allowed:
            raise WorkpieceError(
                f"{yaml_path}: hole {h.name!r}: center {np.round(h.center / scale, 4).tolist()} {units} is "
                f"{d / scale:.4g} {units} from the mesh surface (allowed {allowed / scale:.4g}); "
                f"give the centre of the hole's entry circle in the mesh's frame and units ({units})")


def _ring(hole: Hole, radius: float, n: int = 16) -> np.ndarray:
    """(n, 3) points on a circle of ``radius`` about the hole's axis, in its entry plane, from the
    hole frame's x (a square/rect hole's w side) counter-clockwise."""
    F = hole.frame()
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return hole.center + radius * (np.outer(np.cos(a), F[:3, 0]) + np.outer(np.sin(a), F[:3, 1]))


def wall_distance(hole: Hole, angles: np.ndarray) -> np.ndarray:
    """Distance (m) from the axis to the wall in the directions ``angles`` (rad from the hole
    frame's x): the radius of a round hole; min(w/2 / |cos|, h/2 / |sin|) of a square/rect one."""
    angles = np.asarray(angles, float)
    if hole.size is None:
        return np.full(angles.shape, 0.5 * hole.diameter)
    c, s = np.abs(np.cos(angles)), np.abs(np.sin(angles))
    with np.errstate(divide="ignore"):
        return np.minimum(np.where(c > 1e-12, 0.5 * hole.size[0] / c, np.inf),
                          np.where(s > 1e-12, 0.5 * hole.size[1] / s, np.inf))


def _check_against_mesh(yaml_path: Path, mesh: trimesh.Trimesh, holes: list[Hole], units: str) -> None:
    """What a careless annotation gets wrong, checked on the mesh where it has the bore:
    the diameter (rays from the axis, half a depth in, outward to the wall) and the axis's sign
    (out of the material: just below the entry ring is material, just above is not)."""
    scale = UNIT_SCALE[units]
    extent = float(np.max(mesh.extents))
    for h in holes:
        r = 0.5 * h.diameter
        if h.diameter > extent:
            raise WorkpieceError(f"{yaml_path}: hole {h.name!r}: diameter {h.diameter / scale:.4g} {units} is larger "
                                 f"than the whole part ({extent / scale:.4g} {units}); check the value and the units")
        # the bore's radius where the hole is: rays in the plane half a depth in, from the axis out
        inside = h.center - h.axis * min(0.5 * h.depth, 0.01)
        dirs = _ring(h, 1.0) - h.center
        locs, ray_idx, _ = mesh.ray.intersects_location(np.repeat(inside[None], len(dirs), 0), dirs, multiple_hits=False)
        if len(ray_idx) >= 0.75 * len(dirs) and h.size is not None:
            # a square/rect bore: each ray against the opening's own wall distance (checks the yaw too)
            expected = wall_distance(h, np.linspace(0.0, 2 * np.pi, len(dirs), endpoint=False)[ray_idx])
            off = float(np.median(np.abs(np.linalg.norm(locs - inside, axis=1) - expected)))
            if off > max(0.0002, 0.03 * h.min_width):  # an exact prism measures to rounding; fillets move 4 rays in 16
                w, hh = (x / scale for x in h.size)
                raise WorkpieceError(
                    f"{yaml_path}: hole {h.name!r}: a {h.shape} opening {w:.4g} x {hh:.4g} {units} with x_axis "
                    f"{np.round(h.x_axis, 3).tolist()} does not fit the mesh's bore (walls off by {off / scale:.3g} "
                    f"{units} median); check size, x_axis / yaw_deg and the units")
        elif len(ray_idx) >= 0.75 * len(dirs):
            dist = np.linalg.norm(locs - inside, axis=1)
            measured = float(np.median(dist))
            if abs(measured - r) > max(0.0005, 0.25 * r):
                raise WorkpieceError(
                    f"{yaml_path}: hole {h.name!r}: diameter {h.diameter / scale:.4g} {units}, but the mesh's bore "
                    f"there measures {2 * measured / scale:.4g} {units}; give the diameter of the hole at its centre")
        if not mesh.is_watertight:
            continue
        eps = min(0.001, 0.25 * h.depth)
        ring = _ring(h, r + max(0.001, 0.25 * r))
        below, above = mesh.contains(ring - eps * h.axis), mesh.contains(ring + eps * h.axis)
        right, flipped = int(np.sum(below & ~above)), int(np.sum(above & ~below))
        if flipped >= 4 and flipped > right:
            raise WorkpieceError(
                f"{yaml_path}: hole {h.name!r}: axis {np.round(h.axis, 4).tolist()} points into the material "
                f"(the material lies on its + side around the rim); the axis points out of the hole: use "
                f"{np.round(-h.axis, 4).tolist()}, and give the centre of the entry on that side")


def load_yaml(path: str | os.PathLike) -> Workpiece:
    """A Workpiece (metres, part frame) from a YAML file (format in the module docstring).

    Without ``holes:`` the holes are detected from the mesh (peghole.cad.detect.detect_holes)
    and a warning is logged; detection finding none is an error."""
    path = Path(path)
    spec = _read_spec(path)
    scale = UNIT_SCALE[spec.units]
    mesh = _load_mesh(path, path.parent / spec.mesh)
    mesh.apply_scale(scale)
    _check_extent(path, mesh, spec.units)
    approach = np.array([0.0, 0.0, 1.0] if spec.approach is None else spec.approach, float)
    if np.linalg.norm(approach) < 1e-9:
        raise WorkpieceError(f"{path}: approach is zero; give the direction the part is worked "
                             "from, e.g. [0, 0, 1]")
    approach /= np.linalg.norm(approach)
    if spec.holes:
        holes = [_make_hole(path, h, scale, spec.units, mesh) for h in spec.holes]
        _check_centers(path, mesh, holes, spec.units)
        _check_against_mesh(path, mesh, holes, spec.units)
    else:
        from peghole.cad.detect import detect_holes

        holes = detect_holes(mesh, approach)
        if not holes:
            raise WorkpieceError(f"{path}: no holes annotated and none detected in mesh {spec.mesh}; "
                                 "add a `holes:` list (name, center, axis, diameter, depth)")
        log.warning("%s: no holes annotated; detected %d from the mesh: %s — check them and add a "
                    "`holes:` list to make them explicit", path, len(holes),
                    ", ".join(f"{h.name} (d={h.diameter * 1e3:.1f} mm)" for h in holes))
    rest = _rest_normal(path, spec, mesh, holes, approach)
    try:
        return Workpiece(spec.name or path.stem, mesh, holes, approach, rest)
    except WorkpieceError as e:
        raise WorkpieceError(f"{path}: {e}") from e


def _rest_normal(path: Path, spec: WorkpieceSpec, mesh: trimesh.Trimesh, holes: list[Hole],
                 approach: np.ndarray) -> np.ndarray | None:
    """The YAML's resting face as the part-frame direction onto the table (None: the default,
    opposite approach): ``resting_face`` resolved on the mesh's stable poses, or ``rest_normal``."""
    from peghole.cad.resting import resolve_face

    if spec.resting_face is not None and spec.rest_normal is not None:
        raise WorkpieceError(f"{path}: give resting_face or rest_normal, not both")
    if spec.resting_face is not None:
        try:
            return resolve_face(mesh, spec.resting_face)
        except WorkpieceError as e:
            raise WorkpieceError(f"{path}: {e}") from e
    if spec.rest_normal is None:
        if holes_away := [h.name for h in holes if float(h.axis @ approach) < -0.5]:
            log.warning("%s: holes %s open away from approach %s: on the face opposite approach the part lies on "
                        "them; set `approach` to the side they open to, or `resting_face`", path, holes_away,
                        np.round(approach, 3).tolist())
        return None
    n = np.asarray(spec.rest_normal, float)
    if not np.linalg.norm(n) > 1e-9:
        raise WorkpieceError(f"{path}: rest_normal is zero; give the part-frame direction that points down onto the "
                             "table, e.g. [0, 0, 1] for a part lying on its top face")
    return n / np.linalg.norm(n)


def save_yaml(workpiece: Workpiece, path: str | os.PathLike, mesh_filename: str | None = None,
              units: str = "mm") -> Path:
    """Write ``workpiece`` as a YAML file plus its mesh (binary STL) that load_yaml reads back.

    mesh_filename: the STL's path, relative to the YAML's folder (default: ``<yaml stem>.stl``).
    units: ``mm`` or ``m``, for the mesh and every hole length. Returns the YAML path."""
    if units not in UNIT_SCALE:
        raise WorkpieceError(f"save_yaml: units {units!r} must be 'mm' or 'm'")
    path = Path(path)
    mesh_filename = mesh_filename or f"{path.stem}.stl"
    mesh_path = path.parent / mesh_filename
    mesh_path.parent.mkdir(parents=True, exist_ok=True)
    k = 1.0 / UNIT_SCALE[units]  # units per metre
    mesh = workpiece.mesh.copy()
    mesh.apply_scale(k)
    mesh.export(str(mesh_path), file_type="stl")

    def vec(v: np.ndarray, f: float = 1.0) -> list[float]:
        return [float(x) * f for x in v]

    doc = {
        "name": workpiece.name,
        "mesh": Path(mesh_filename).as_posix(),
        "units": units,
        "approach": vec(workpiece.approach),
        **({} if workpiece.rest_normal is None else {"rest_normal": vec(workpiece.rest_normal)}),
        "holes": [{"name": h.name, "center": vec(h.center, k), "axis": vec(h.axis),
                   **({"diameter": h.diameter * k} if h.size is None else
                      {"shape": h.shape, "size": [h.size[0] * k, h.size[1] * k], "x_axis": vec(h.x_axis)}),
                   **({} if h.key is None else {"key": [h.key[0] * k, h.key[1] * k], "x_axis": vec(h.x_axis)}),
                   "depth": h.depth * k, "through": h.through,
                   **({} if h.insert_depth is None else {"insert_depth": h.insert_depth * k}),
                   **({} if h.insert_fraction == 0.8 else {"insert_fraction": h.insert_fraction})}
                  for h in workpiece.holes],
    }
    path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    return path
