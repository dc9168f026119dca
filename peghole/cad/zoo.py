"""A procedural part zoo: seeded parts of every size the cell should handle (after dm_control's
seeded tasks), each a pure function of (family, seed).

Families (sizes in mm; the part frame has its top face at z = 0, centred on it, approach +z):

========  =================================================================  =====================
family    shape                                                               holes
========  =================================================================  =====================
plate     thin plate 80-200 x 60-150, 3-12 thick, an orientation notch        2-4 through, Ø3-20
block     50-100 x 40-80, 20-50 tall, a step on one side                       1-3 blind, Ø4-20
bracket   base plate 80-140 x 50-90, 6-12 thick, a 40-80 tall wall on one     2-3 through the base,
          long edge                                                           Ø5-16, 12-40 off the wall
insert    30-60 x 30-60, 10-25 tall (small inserts), a corner notch           1-2 blind or through, Ø3-12
panel     300-600 x 200-400, 6-10 thick, a rib along one end                  3-6 through, Ø10-40
========  =================================================================  =====================

Holes are round (``Hole.through`` and depth as built); from seed ``SHAPED_FROM`` (100) on, block and
insert parts make about a third of their holes square or rectangular (side 0.7 of the drawn
diameter, a rectangle's other side 50-80 % of it, no side under 4 mm, yawed 0-90° / 0-180° about the axis, drawn from
the part's own second stream) — seeds below 100 are the parts they always were. From seed
``KEYED_FROM`` (200) on, half of their round holes of Ø8 mm and more also get a key slot (Hole.key: a
notch in the bore wall 25-35 % of the diameter wide, 1.5-3 mm beyond the radius, turned 0-360°). Placed by rejection sampling with at least
6 mm of wall to edges, notches and walls and 15 mm between holes. Blind holes are 35-70 % of the part's height
deep. Every part is a CSG recipe (boxes united, boxes and cylinders cut) built with manifold3d's
exact booleans (as cad/builtin.py); ``export`` writes it as mesh + holes YAML (and STEP through
OpenCascade when cadquery-ocp is installed). ``peghole run --workpiece zoo:plate:3``.
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from peghole import spatial
from peghole.cad.workpiece import Hole, Workpiece
from peghole.errors import WorkpieceError

FAMILIES = ("plate", "block", "bracket", "insert", "panel")
MM = 1e-3
WALL_M = 0.006  # material kept between a hole and any edge, notch or wall
HOLE_GAP_M = 0.015  # between two holes (the simulated hole module covers 14 mm around its bore)
SECTIONS = 64  # cylinder tessellation (vertices on the circle, as builtin.py)
SHAPED_FROM = 100  # block and insert seeds from here on draw square/rect holes (below: the round-hole zoo as it was)
SHAPED_SHARE = 1 / 3  # the share of their holes that are square or rectangular
SIDE_SHARE = 0.7  # a square/rect hole's w side, of the diameter drawn for it (circumscribed ≤ the draw)
MIN_SIDE_MM = 4.0  # no side below this (a 0.5 mm chamfered peg needs a few mm)
KEYED_FROM = 200  # block and insert seeds from here on also key some round holes (below: as they were)
KEYED_SHARE = 0.5  # the share of their round holes of KEYED_MIN_D_MM and more that get a key slot
KEYED_MIN_D_MM = 8.0
KEY_WIDTH_SHARE = (0.25, 0.35)  # the slot's width, of the bore's diameter (at least MIN_KEY_MM)
KEY_DEPTH_MM = (1.5, 3.0)  # how far the slot reaches beyond the bore's radius
MIN_KEY_MM = 2.0


@dataclass
class Recipe:
    """A part as constructive solid geometry (metres, part frame): ``add`` boxes (size (3,),
    centre (3,)) united, then ``cut`` boxes and ``drills`` (centre (3,) of the cylinder's axis
    segment, axis (3,), radius, length) subtracted."""

    name: str
    add: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    cut: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)
    drills: list[tuple[np.ndarray, np.ndarray, float, float]] = field(default_factory=list)
    prisms: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (size (3,), T_part_box): cut
    holes: list[Hole] = field(default_factory=list)

    def mesh(self) -> trimesh.Trimesh:
        """The solid as a closed triangle mesh (manifold3d booleans)."""
        solid = trimesh.boolean.union([trimesh.creation.box(s, spatial.transform_from(p=c)) for s, c in self.add],
                                      engine="manifold") if len(self.add) > 1 else \
            trimesh.creation.box(self.add[0][0], spatial.transform_from(p=self.add[0][1]))
        tools = [trimesh.creation.box(s, spatial.transform_from(p=c)) for s, c in self.cut]
        tools += [trimesh.creation.cylinder(radius=r, height=length, sections=SECTIONS,
                                            transform=spatial.frame_from_axis(a, c)) for c, a, r, length in self.drills]
        tools += [trimesh.creation.box(size, T) for size, T in self.prisms]
        if tools:
            solid = trimesh.boolean.difference([solid, *tools], engine="manifold")
        solid.remove_unreferenced_vertices()
        return solid


def _rng(family: str, seed: int) -> np.random.Generator:
    """The part's own generator: a stable function of (family, seed)."""
    return np.random.default_rng(np.random.SeedSequence([zlib.crc32(family.encode()), int(seed)]))


def _u(rng: np.random.Generator, lo_mm: float, hi_mm: float) -> float:
    """A length drawn uniform in [lo, hi] mm, rounded to 0.1 mm, in metres."""
    return round(float(rng.uniform(lo_mm, hi_mm)), 1) * MM


def _place(rng: np.random.Generator, n: int, diameters: tuple[float, float], region: tuple[float, float, float, float],
           keep_out: list[tuple[float, float, float, float]], tries: int = 400) -> list[tuple[float, float, float]]:
    """Up to ``n`` holes (x, y, diameter) in the xy ``region`` (x0, x1, y0, y1), each WALL_M clear
    of the region's edges and of the ``keep_out`` rectangles, HOLE_GAP_M of each other."""
    out: list[tuple[float, float, float]] = []
    x0, x1, y0, y1 = region
    for _ in range(tries):
        if len(out) == n:
            break
        d = _u(rng, *diameters)
        r = 0.5 * d + WALL_M
        if x1 - x0 <= 2 * r or y1 - y0 <= 2 * r:
            continue
        x, y = rng.uniform(x0 + r, x1 - r), rng.uniform(y0 + r, y1 - r)
        if any(a - r < x < b + r and c - r < y < e + r for a, b, c, e in keep_out):
            continue
        if any(np.hypot(x - px, y - py) < 0.5 * (d + pd) + HOLE_GAP_M for px, py, pd in out):
            continue
        out.append((round(float(x), 4), round(float(y), 4), d))
    if not out:
        raise WorkpieceError("zoo: no room for a hole on this part (a bug in the family's ranges)")
    return out


def _drill(rec: Recipe, x: float, y: float, d: float, top_z: float, depth: float | None, bottom_z: float,
           key: tuple[float, float, float] | None = None) -> None:
    """A round hole from the face at ``top_z`` down: ``depth`` (blind) or through to ``bottom_z``;
    ``key`` (width, depth beyond the radius, direction rad about +z): a slot in the bore wall, the
    hole's whole depth."""
    through = depth is None
    z_end = bottom_z - 0.002 if through else top_z - depth
    z_start = top_z + 0.005
    rec.drills.append((np.array([x, y, 0.5 * (z_start + z_end)]), np.array([0.0, 0.0, 1.0]), 0.5 * d,
                       z_start - z_end))
    slot = {}
    if key is not None:  # a box from the bore's centre out to radius + depth, ``width`` wide
        kw, kd, yaw = key
        R = spatial.rotvec_to_matrix([0.0, 0.0, yaw])
        reach = 0.5 * d + kd
        mid = np.array([x, y, 0.5 * (z_start + z_end)]) + R[:, 0] * 0.5 * reach
        rec.prisms.append((np.array([reach, kw, z_start - z_end]), spatial.transform_from(R, mid)))
        slot = {"key": (kw, kd), "x_axis": R[:, 0]}
    k = len(rec.holes) + 1
    rec.holes.append(Hole(f"h{k}", np.array([x, y, top_z]), np.array([0.0, 0.0, 1.0]), d,
                          top_z - bottom_z if through else depth, through=through, **slot))


def _key(shapes: np.random.Generator, d: float) -> tuple[float, float, float] | None:
    """A key slot (width, depth, direction rad) for a round bore of diameter ``d``, or None."""
    if d / MM < KEYED_MIN_D_MM or shapes.uniform() >= KEYED_SHARE:
        return None
    kw = max(round(float(shapes.uniform(*KEY_WIDTH_SHARE)) * d / MM, 1), MIN_KEY_MM) * MM
    return kw, _u(shapes, *KEY_DEPTH_MM), np.radians(round(float(shapes.uniform(0.0, 360.0))))


def _cut_prism(rec: Recipe, x: float, y: float, size: tuple[float, float], yaw: float, top_z: float,
               depth: float | None, bottom_z: float) -> None:
    """A square/rect hole (w, h) yawed by ``yaw`` (rad) about +z from the face at ``top_z`` down:
    ``depth`` (blind) or through to ``bottom_z``."""
    through = depth is None
    z_end = bottom_z - 0.002 if through else top_z - depth
    z_start = top_z + 0.005
    R = spatial.rotvec_to_matrix([0.0, 0.0, yaw])
    rec.prisms.append((np.array([size[0], size[1], z_start - z_end]),
                       spatial.transform_from(R, [x, y, 0.5 * (z_start + z_end)])))
    k = len(rec.holes) + 1
    rec.holes.append(Hole.prismatic(f"h{k}", np.array([x, y, top_z]), np.array([0.0, 0.0, 1.0]), size,
                                    top_z - bottom_z if through else depth, x_axis=R[:, 0], through=through))


def _hole(rec: Recipe, shapes: np.random.Generator | None, x: float, y: float, d: float, top_z: float,
          depth: float | None, bottom_z: float, keyed: bool = False) -> None:
    """A round hole, or (drawn from the part's second stream ``shapes``) a square/rect one;
    ``keyed``: a round one may get a key slot (drawn from the same stream, after the shape)."""
    if shapes is None or shapes.uniform() >= SHAPED_SHARE:
        _drill(rec, x, y, d, top_z, depth, bottom_z, _key(shapes, d) if keyed else None)
        return
    w = max(round(SIDE_SHARE * d / MM, 1), MIN_SIDE_MM) * MM
    if shapes.uniform() < 0.5:  # square, yawed within its 90° period
        size, yaw = (w, w), np.radians(round(float(shapes.uniform(0.0, 90.0))))
    else:  # rectangle, the other side 50-80 % of w (at least MIN_SIDE_MM), yawed within 180°
        size = (w, max(round(float(shapes.uniform(0.5, 0.8)) * w / MM, 1), MIN_SIDE_MM) * MM)
        yaw = np.radians(round(float(shapes.uniform(0.0, 180.0))))
    _cut_prism(rec, x, y, size, yaw, top_z, depth, bottom_z)


def _shapes(family: str, seed: int) -> np.random.Generator | None:
    """The part's second stream (hole shapes), from seed SHAPED_FROM on; None below it."""
    return _rng(f"{family}:shapes", seed) if seed >= SHAPED_FROM else None


def plate(seed: int) -> Recipe:
    rng = _rng("plate", seed)
    sx, sy, t = _u(rng, 80, 200), _u(rng, 60, 150), _u(rng, 3, 12)
    rec = Recipe(f"zoo:plate:{seed}", add=[(np.array([sx, sy, t]), np.array([0.0, 0.0, -0.5 * t]))])
    notch = _u(rng, 12, 25)  # an orientation notch at the (+x, +y) corner: the plate has no symmetry
    rec.cut.append((np.array([2 * notch, 2 * notch, 3 * t]), np.array([0.5 * sx, 0.5 * sy, -0.5 * t])))
    keep = [(0.5 * sx - notch, 0.5 * sx, 0.5 * sy - notch, 0.5 * sy)]
    for x, y, d in _place(rng, int(rng.integers(2, 5)), (3, 20), (-0.5 * sx, 0.5 * sx, -0.5 * sy, 0.5 * sy), keep):
        _drill(rec, x, y, d, 0.0, None, -t)
    return rec


def block(seed: int) -> Recipe:
    rng = _rng("block", seed)
    sx, sy, h = _u(rng, 50, 100), _u(rng, 40, 80), _u(rng, 20, 50)
    step_w, step_h = _u(rng, 10, 20), _u(rng, 6, 0.5 * h / MM)
    rec = Recipe(f"zoo:block:{seed}", add=[(np.array([sx, sy, h]), np.array([0.0, 0.0, -0.5 * h]))])
    rec.cut.append((np.array([2 * step_w, sy + 0.01, 2 * step_h]), np.array([-0.5 * sx, 0.0, 0.0])))  # a step
    keep = [(-0.5 * sx, -0.5 * sx + step_w, -0.5 * sy, 0.5 * sy)]
    shapes = _shapes("block", seed)
    for x, y, d in _place(rng, int(rng.integers(1, 4)), (4, 20), (-0.5 * sx, 0.5 * sx, -0.5 * sy, 0.5 * sy), keep):
        _hole(rec, shapes, x, y, d, 0.0, round(float(rng.uniform(0.35, 0.7)) * h, 4), -h, seed >= KEYED_FROM)
    return rec


def bracket(seed: int) -> Recipe:
    rng = _rng("bracket", seed)
    sx, sy, t = _u(rng, 80, 140), _u(rng, 50, 90), _u(rng, 6, 12)
    wall_t, wall_h = _u(rng, 6, 10), _u(rng, 40, 80)
    rec = Recipe(f"zoo:bracket:{seed}", add=[
        (np.array([sx, sy, t]), np.array([0.0, 0.0, -0.5 * t])),
        (np.array([sx, wall_t, wall_h]), np.array([0.0, 0.5 * sy - 0.5 * wall_t, 0.5 * wall_h - t]))])
    wall_y = 0.5 * sy - wall_t
    region = (-0.5 * sx, 0.5 * sx, wall_y - 0.040 - WALL_M, wall_y - 0.012 + WALL_M)  # 12-40 mm off the wall
    region = (region[0], region[1], max(region[2], -0.5 * sy), region[3])
    for x, y, d in _place(rng, int(rng.integers(2, 4)), (5, 16), region, []):
        _drill(rec, x, y, d, 0.0, None, -t)
    return rec


def insert(seed: int) -> Recipe:
    rng = _rng("insert", seed)
    sx, sy, h = _u(rng, 30, 60), _u(rng, 30, 60), _u(rng, 10, 25)
    c = _u(rng, 6, 10)
    rec = Recipe(f"zoo:insert:{seed}", add=[(np.array([sx, sy, h]), np.array([0.0, 0.0, -0.5 * h]))])
    rec.cut.append((np.array([2 * c, 2 * c, 3 * h]), np.array([-0.5 * sx, 0.5 * sy, -0.5 * h])))
    keep = [(-0.5 * sx, -0.5 * sx + c, 0.5 * sy - c, 0.5 * sy)]
    shapes = _shapes("insert", seed)
    for x, y, d in _place(rng, int(rng.integers(1, 3)), (3, 12), (-0.5 * sx, 0.5 * sx, -0.5 * sy, 0.5 * sy), keep):
        blind = bool(rng.uniform() < 0.6)
        _hole(rec, shapes, x, y, d, 0.0, round(float(rng.uniform(0.35, 0.7)) * h, 4) if blind else None, -h,
              seed >= KEYED_FROM)
    return rec


def panel(seed: int) -> Recipe:
    rng = _rng("panel", seed)
    sx, sy, t = _u(rng, 300, 600), _u(rng, 200, 400), _u(rng, 6, 10)
    rib_w, rib_h = _u(rng, 8, 14), _u(rng, 12, 25)
    rib_len = round(float(rng.uniform(0.4, 0.8)), 2) * sy
    rec = Recipe(f"zoo:panel:{seed}", add=[
        (np.array([sx, sy, t]), np.array([0.0, 0.0, -0.5 * t])),
        (np.array([rib_w, rib_len, rib_h]), np.array([0.5 * sx - 0.02 - 0.5 * rib_w, 0.5 * (sy - rib_len), 0.5 * rib_h]))])
    keep = [(0.5 * sx - 0.02 - rib_w, 0.5 * sx - 0.02, 0.5 * sy - rib_len, 0.5 * sy)]
    region = (-0.5 * sx + 0.02, 0.5 * sx - 0.02, -0.5 * sy + 0.02, 0.5 * sy - 0.02)
    for x, y, d in _place(rng, int(rng.integers(3, 7)), (10, 40), region, keep):
        _drill(rec, x, y, d, 0.0, None, -t)
    return rec


RECIPES = {"plate": plate, "block": block, "bracket": bracket, "insert": insert, "panel": panel}


def recipe(family: str, seed: int) -> Recipe:
    """The CSG recipe of part ``family`` number ``seed``."""
    if family not in RECIPES:
        raise WorkpieceError(f"zoo: no family {family!r}; families: {', '.join(FAMILIES)}")
    if int(seed) < 0:
        raise WorkpieceError(f"zoo: seed {seed} must be a non-negative integer")
    return RECIPES[family](int(seed))


def part(family: str, seed: int) -> Workpiece:
    """Part ``family`` number ``seed`` (a pure function of the two) as a Workpiece (metres)."""
    rec = recipe(family, seed)
    return Workpiece(rec.name, rec.mesh(), list(rec.holes))


def parse(spec: str) -> tuple[str, int]:
    """``zoo:FAMILY:SEED`` -> (family, seed), or a WorkpieceError naming the form."""
    bits = spec.split(":")
    if len(bits) != 3 or bits[0] != "zoo" or not bits[2].isdigit():
        raise WorkpieceError(f"{spec!r}: a zoo part is zoo:FAMILY:SEED (families: {', '.join(FAMILIES)}; "
                             "SEED a non-negative integer), e.g. zoo:plate:3")
    return bits[1], int(bits[2])


def export(family: str, seed: int, folder: str | os.PathLike, step: bool = True) -> dict[str, Path]:
    """Write the part as ``<family>_<seed>.yaml`` + ``.stl`` (cad/loader.py's format, mm) and, when
    OpenCascade is installed and ``step``, ``.step``. Returns the paths written by kind."""
    from peghole.cad.loader import save_yaml

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"{family}_{seed}"
    out = {"yaml": save_yaml(part(family, seed), folder / f"{stem}.yaml")}
    out["mesh"] = folder / f"{stem}.stl"
    if step:
        try:
            from peghole.cad.occ_parts import recipe_step
        except ImportError:
            return out
        try:
            out["step"] = recipe_step(recipe(family, seed), folder / f"{stem}.step")
        except ImportError:  # cadquery-ocp is the optional ``cad`` extra
            pass
    return out
