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
    """

    name: str
    center: np.ndarray
    axis: np.ndarray
    diameter: float
    depth: float
    through: bool = True
    insert_depth: float | None = None
    insert_fraction: float = 0.8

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
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "axis", a / n)
        object.__setattr__(self, "diameter", float(self.diameter))
        object.__setattr__(self, "depth", float(self.depth))

    def transformed(self, T_to_part: np.ndarray) -> "Hole":
        """The same hole expressed in another frame."""
        return self.moved(spatial.apply(T_to_part, self.center[None])[0], spatial.rotate(T_to_part, self.axis))

    def moved(self, center: np.ndarray, axis: np.ndarray | None = None) -> "Hole":
        """The same hole (size, kind, insertion) at another centre (and axis)."""
        return replace(self, center=np.asarray(center, float), axis=self.axis if axis is None else axis)

    def frame(self) -> np.ndarray:
        """T_part_hole: origin at the entry centre, z along the axis (out of the material)."""
        return spatial.frame_from_axis(self.axis, self.center)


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
