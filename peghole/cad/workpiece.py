"""The workpiece: a triangle mesh in metres plus named holes, all in the part (CAD) frame."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import trimesh

from peghole import spatial
from peghole.errors import WorkpieceError


@dataclass(frozen=True)
class Hole:
    """A hole in the part frame (metres).

    center: (3,) centre of the hole's entry circle, on the entry face.
    axis: (3,) unit vector pointing out of the material; the peg goes in along -axis.
    diameter, depth: metres (depth: entry face to the floor of a blind hole, or to the far face of
    a through hole, i.e. the plate's thickness there).
    through: the hole goes through the part (the peg may go in its whole depth) or is blind.
    insert_depth: the stated insertion depth (m, tip below the entry face); None: derived from the
    hole (peghole.control.insert_plan: a through hole its depth, a blind one ``insert_fraction``
    of it).
    insert_fraction: for a blind hole, the share of its depth the peg goes in, (0, 1].
    shape: ``round`` (a bore of ``diameter``), ``square`` or ``rect`` (a prismatic hole of
    ``size`` = (w, h), w along ``x_axis``, h along axis × x_axis; square: w = h).
    size: (w, h) metres for square/rect (None for round). For these ``diameter`` is the
    circumscribed circle's, √(w² + h²): every use of it as an envelope (the module footprint, the
    hand's clearance, the rim annulus) stays conservative; ``min_width`` is the narrow side.
    x_axis: (3,) unit, perpendicular to ``axis``: the direction of the w side (the hole's yaw about
    its axis); None for round holes (``frame()`` then picks x deterministically). For a
    square/rect hole given none, the deterministic x of ``spatial.frame_from_axis``.
    key: a round bore's key slot (issue #22), (width, depth) metres: a rectangular notch in the
    bore wall ``width`` wide (tangentially) reaching ``depth`` beyond the bore radius, towards
    ``x_axis`` (required then), the whole depth of the bore; the opening then maps onto itself
    only under a full turn (``symmetry`` 1).
    """

    name: str
    center: np.ndarray
    axis: np.ndarray
    diameter: float
    depth: float
    through: bool = True
    insert_depth: float | None = None
    insert_fraction: float = 0.8
    shape: str = "round"
    size: tuple[float, float] | None = None
    x_axis: np.ndarray | None = None
    key: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        c = np.asarray(self.center, dtype=np.float64).reshape(-1)
        a = np.asarray(self.axis, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise WorkpieceError(f"hole {self.name!r}: center must be 3 finite numbers, got {self.center!r}")
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise WorkpieceError(f"hole {self.name!r}: axis must be 3 finite numbers, got {self.axis!r}")
        n = np.linalg.norm(a)
        if n < 1e-9:
            raise WorkpieceError(f"hole {self.name!r}: axis is zero; give the unit vector pointing out of the material")
        if abs(n - 1.0) > 1e-3:
            raise WorkpieceError(
                f"hole {self.name!r}: axis {a.tolist()} has length {n:.4f}, not 1; give a unit vector"
            )
        if not (self.diameter > 0 and self.depth > 0):
            raise WorkpieceError(f"hole {self.name!r}: diameter and depth must be positive")
        if self.insert_depth is not None and not 0.0 < self.insert_depth <= self.depth + 1e-9:
            raise WorkpieceError(f"hole {self.name!r}: insert_depth {self.insert_depth} m must be positive and at "
                                 f"most the hole's depth {self.depth} m")
        if not 0.0 < self.insert_fraction <= 1.0:
            raise WorkpieceError(f"hole {self.name!r}: insert_fraction {self.insert_fraction} must be in (0, 1] "
                                 "(the share of a blind hole's depth the peg goes in)")
        object.__setattr__(self, "through", bool(self.through))
        self._check_shape(a / n)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "axis", a / n)
        object.__setattr__(self, "diameter", float(self.diameter))
        object.__setattr__(self, "depth", float(self.depth))

    def _check_shape(self, axis: np.ndarray) -> None:
        """shape, size and x_axis consistent; size and x_axis normalised (diameter: √(w² + h²))."""
        if self.shape not in SHAPES:
            raise WorkpieceError(f"hole {self.name!r}: shape {self.shape!r} is not one of {', '.join(SHAPES)}")
        if self.shape == "round":
            if self.size is not None:
                raise WorkpieceError(f"hole {self.name!r}: a round hole has a diameter, not a size {self.size!r}; "
                                     "give shape: square or rect for a prismatic hole")
            if self.x_axis is not None:
                object.__setattr__(self, "x_axis", _perpendicular_unit(self.name, self.x_axis, axis))
            if self.key is not None:
                k = np.asarray(self.key, dtype=np.float64).reshape(-1)
                if k.shape != (2,) or not np.all(np.isfinite(k)) or not np.all(k > 0) or k[0] >= self.diameter:
                    raise WorkpieceError(f"hole {self.name!r}: key needs (width, depth), two positive lengths in "
                                         f"metres, the width below the diameter; got {self.key!r}")
                if self.x_axis is None:
                    raise WorkpieceError(f"hole {self.name!r}: a keyed bore needs x_axis (the key's direction)")
                object.__setattr__(self, "key", (float(k[0]), float(k[1])))
            return
        if self.key is not None:
            raise WorkpieceError(f"hole {self.name!r}: only a round bore takes a key slot, not a {self.shape} hole")
        size = np.asarray(self.size if self.size is not None else (), dtype=np.float64).reshape(-1)
        if size.shape != (2,) or not np.all(np.isfinite(size)) or not np.all(size > 0):
            raise WorkpieceError(f"hole {self.name!r}: a {self.shape} hole needs size (w, h), two positive "
                                 f"lengths in metres; got {self.size!r}")
        w, h = float(size[0]), float(size[1])
        if self.shape == "square" and abs(w - h) > 1e-6 * max(w, h):
            raise WorkpieceError(f"hole {self.name!r}: a square hole has w = h, got {w} x {h} m; use shape: rect")
        x = spatial.frame_from_axis(axis)[:3, 0] if self.x_axis is None else self.x_axis
        object.__setattr__(self, "x_axis", _perpendicular_unit(self.name, x, axis))
        object.__setattr__(self, "size", (w, h))
        d = float(np.hypot(w, h))
        if abs(self.diameter - d) > max(1e-9, 1e-3 * d):
            raise WorkpieceError(f"hole {self.name!r}: a {self.shape} hole's diameter is its circumscribed "
                                 f"circle's √(w² + h²) = {d:.6g} m, got {self.diameter}; build it with "
                                 "Hole.prismatic or give diameter = √(w² + h²)")

    @classmethod
    def prismatic(cls, name: str, center, axis, size: tuple[float, float], depth: float,
                  x_axis=None, **kw) -> "Hole":
        """A square (w = h) or rectangular hole of ``size`` (w, h), w along ``x_axis``."""
        w, h = float(size[0]), float(size[1])
        shape = "square" if abs(w - h) <= 1e-6 * max(w, h) else "rect"
        return cls(name, center, axis, float(np.hypot(w, h)), depth, shape=shape, size=(w, h), x_axis=x_axis, **kw)

    @property
    def min_width(self) -> float:
        """The narrowest width of the opening, m (a round hole's diameter, a rect's short side)."""
        return self.diameter if self.size is None else float(min(self.size))

    @property
    def symmetry(self) -> int:
        """Turns about the axis that map the opening onto itself: 4 square, 2 rect, 1 a keyed bore
        (only the full turn), 0 round (any)."""
        if self.key is not None:
            return 1
        return {"round": 0, "square": 4, "rect": 2}[self.shape]

    def transformed(self, T_to_part: np.ndarray) -> "Hole":
        """The same hole expressed in another frame."""
        moved = self.moved(spatial.apply(T_to_part, self.center[None])[0], spatial.rotate(T_to_part, self.axis))
        if self.x_axis is None:
            return moved
        return replace(moved, x_axis=spatial.rotate(T_to_part, self.x_axis))

    def moved(self, center: np.ndarray, axis: np.ndarray | None = None) -> "Hole":
        """The same hole (size, kind, insertion) at another centre (and axis); a new axis takes
        the x_axis along with it (projected perpendicular to it)."""
        if axis is None or self.x_axis is None:
            return replace(self, center=np.asarray(center, float), axis=self.axis if axis is None else axis)
        a = np.asarray(axis, float) / np.linalg.norm(axis)
        return replace(self, center=np.asarray(center, float), axis=a, x_axis=self.x_axis - (self.x_axis @ a) * a)

    def turned(self, yaw_rad: float) -> "Hole":
        """The same hole with its x_axis turned by ``yaw_rad`` about its axis (right hand)."""
        if self.x_axis is None:
            return self
        R = spatial.rotvec_to_matrix(self.axis * float(yaw_rad))
        return replace(self, x_axis=R @ self.x_axis)

    def frame(self) -> np.ndarray:
        """T_part_hole: origin at the entry centre, z along the axis (out of the material); x along
        ``x_axis`` where the hole has one (the yaw of a square/rect opening)."""
        if self.x_axis is None:
            return spatial.frame_from_axis(self.axis, self.center)
        return spatial.transform_from(np.column_stack([self.x_axis, np.cross(self.axis, self.x_axis), self.axis]),
                                      self.center)


SHAPES = ("round", "square", "rect")


def _perpendicular_unit(name: str, x, axis: np.ndarray) -> np.ndarray:
    """x made exactly perpendicular to ``axis`` and unit; refused when (nearly) along the axis."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    if x.shape != (3,) or not np.all(np.isfinite(x)):
        raise WorkpieceError(f"hole {name!r}: x_axis must be 3 finite numbers, got {x!r}")
    p = x - (x @ axis) * axis
    if np.linalg.norm(p) < 0.1 * max(np.linalg.norm(x), 1e-12):
        raise WorkpieceError(f"hole {name!r}: x_axis {np.round(x, 4).tolist()} lies (nearly) along the axis "
                             f"{np.round(axis, 4).tolist()}; give the direction of the opening's w side, "
                             "perpendicular to the axis")
    return p / np.linalg.norm(p)


@dataclass
class Workpiece:
    """A part: mesh (metres, part frame) and its holes. ``approach`` is the side the part is seen
    and worked from (unit vector, part frame). ``rest_normal``: the part-frame direction that
    points down onto the table when the part lies on its own resting face (None: -approach, the
    face opposite the side it is worked from; peghole.cad.resting)."""

    name: str
    mesh: trimesh.Trimesh
    holes: list[Hole]
    approach: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    rest_normal: np.ndarray | None = None

    def __post_init__(self) -> None:
        if len(self.mesh.faces) == 0:
            raise WorkpieceError(f"workpiece {self.name!r}: the mesh has no triangles")
        if not self.holes:
            raise WorkpieceError(f"workpiece {self.name!r}: no holes; annotate at least one hole "
                                 "or use hole detection (peghole.cad.detect)")
        names = [h.name for h in self.holes]
        if len(set(names)) != len(names):
            raise WorkpieceError(f"workpiece {self.name!r}: duplicate hole names {names}")
        if self.rest_normal is not None:
            n = np.asarray(self.rest_normal, dtype=np.float64).reshape(-1)
            if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) < 1e-9:
                raise WorkpieceError(f"workpiece {self.name!r}: rest_normal {self.rest_normal!r} must be a non-zero "
                                     "3-vector (the part-frame direction onto the table)")
            self.rest_normal = n / np.linalg.norm(n)

    def hole(self, name: str) -> Hole:
        for h in self.holes:
            if h.name == name:
                return h
        raise WorkpieceError(f"workpiece {self.name!r} has no hole {name!r}; holes: {[h.name for h in self.holes]}")

    @property
    def extent(self) -> float:
        """Largest bounding-box side, metres."""
        return float(np.max(self.mesh.extents))

    def distance_to_surface(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (m) from (N, 3) part-frame points to the mesh surface."""
        _, d, _ = trimesh.proximity.closest_point(self.mesh, np.asarray(points, float))
        return np.asarray(d)
