"""Contact geometry of the workcell: hole modules and pegs, added to an ``MjSpec`` body.

A *hole module* is what the peg really touches. It is built in the hole frame (origin at the
centre of the entry circle, z along the axis, out of the material; ``Hole.frame()``), so a hole
on a sloped or curved surface is the same module placed at a tilted pose. It is (DESIGN.md,
"Contact simulation"):

* a ring of ``n_segments`` ≥ 24 boxes whose inner faces lie at the nominal radius R and run the
  module depth down. Each box is wide enough that neighbours overlap outside the circle, so
  the bore is the regular polygon circumscribed about the circle (corners R/cos(π/n): 0.02 mm
  wider than the circle for R = 5 mm, n = 32) and the top face has no gaps;
* an annulus of boxes around the ring, out to ``footprint_radius`` (the entry surface the peg
  slides on while it searches), flush with the ring's top;
* for a blind hole, a floor box closing the bore at its depth (a through hole stays open: its
  far side is the table or air).

A *peg* is a cylinder (a MuJoCo primitive) with its tip chamfer as a convex frustum mesh: a
0.5 mm × 45° chamfer lets the peg catch the rim and self-centre as a real chamfered pin does.
The peg frame has its origin at the centre of the tip face and z along the peg axis, pointing
out of the tip (the direction the peg moves to go in), as the controller's tool frame z_e.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from peghole.errors import ConfigError

#: Collision bits. Hole modules and the table collide with the hand, fingers and peg; the rest of
#: the part (a large heightfield) only with the peg: the hand's mesh against it costs ~100 µs a
#: step. Robot geoms never collide with each other, nor the part's geoms with each other.
WORK_BIT, ROBOT_BIT, SURFACE_BIT, PEG_BIT = 1, 2, 4, 8
PEG_TYPE, PEG_AFFINITY = ROBOT_BIT | PEG_BIT, WORK_BIT | SURFACE_BIT


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z) of a rotation matrix."""
    return Rotation.from_matrix(R).as_quat(scalar_first=True)


@dataclass(frozen=True)
class ContactMaterial:
    """Contact parameters shared by the peg and the part (DESIGN.md: stiff, no margin)."""

    friction: float = 0.2
    solref: tuple[float, float] = (0.002, 1.0)
    solimp: tuple[float, float, float] = (0.0, 0.99, 0.0002)

    def apply(self, geom) -> None:
        geom.friction = [self.friction, 0.005, 0.0001]
        geom.solref = list(self.solref)
        geom.solimp = [*self.solimp, 0.5, 2.0]
        geom.margin = 0.0
        geom.gap = 0.0


@dataclass(frozen=True)
class HoleModuleGeometry:
    """Dimensions of one hole module (metres)."""

    radius: float
    depth: float
    n_segments: int = 32
    ring_width: float = 0.006
    patch_width: float = 0.008
    patch_thickness: float = 0.004
    floor: bool = False  # a blind hole: a floor box closes the bore at ``depth``
    floor_thickness: float = 0.003

    def __post_init__(self) -> None:
        if self.n_segments < 24:
            raise ConfigError(f"hole module n_segments={self.n_segments}: use at least 24 boxes (fewer makes the "
                              "polygon's corners up to 0.1 mm wider than the circle)")
        if not 0.0005 < self.radius < 0.05:
            raise ConfigError(f"hole radius {self.radius} m is outside (0.5 mm, 50 mm); lengths are metres")
        if not self.depth > 0.0:
            raise ConfigError(f"hole module depth {self.depth} m must be positive")
        if not self.patch_width > 0.0:
            raise ConfigError(f"patch_width={self.patch_width} m must be positive")

    @property
    def outer_radius(self) -> float:
        """Inscribed radius of the ring's outer polygon, m."""
        return self.radius + self.ring_width

    def ring_boxes(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(half_sizes (3,), centre (3,), R (3, 3)) of each ring box in the hole frame."""
        n, R0, w = self.n_segments, self.radius, self.ring_width
        # tangential half-width: neighbours meet at the outer polygon, so they overlap inside
        half_t = (R0 + w) * np.tan(np.pi / n)
        boxes = []
        for i in range(n):
            th = 2 * np.pi * i / n
            radial = np.array([np.cos(th), np.sin(th), 0.0])
            tangent = np.array([-np.sin(th), np.cos(th), 0.0])
            R = np.column_stack([radial, tangent, [0.0, 0.0, 1.0]])
            centre = (R0 + 0.5 * w) * radial + np.array([0.0, 0.0, -0.5 * self.depth])
            boxes.append((np.array([0.5 * w, half_t, 0.5 * self.depth]), centre, R))
        return boxes

    def patch_boxes(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The entry surface around the ring: a second ring of ``n_segments`` boxes, ``patch_width``
        wide and ``patch_thickness`` thick, from the ring's outer polygon out to
        ``footprint_radius``, flush with the ring's top. An annulus rather than a square, so the
        module stays within ``footprint_radius`` of its axis and never covers a neighbouring
        hole 15 mm away (a 60 mm square patch plugged the holes of a small insert)."""
        n, r0, w, t = self.n_segments, self.outer_radius, self.patch_width, self.patch_thickness
        half_t = (r0 + w) * np.tan(np.pi / n)
        boxes = []
        for i in range(n):
            th = 2 * np.pi * i / n
            radial = np.array([np.cos(th), np.sin(th), 0.0])
            R = np.column_stack([radial, [-np.sin(th), np.cos(th), 0.0], [0.0, 0.0, 1.0]])
            boxes.append((np.array([0.5 * w, half_t, 0.5 * t]), (r0 + 0.5 * w) * radial + np.array([0.0, 0.0, -0.5 * t]),
                          R))
        return boxes

    @property
    def footprint_radius(self) -> float:
        """Inscribed radius of the module's outer polygon (its surface covers this disc), m."""
        return self.outer_radius + self.patch_width

    def floor_boxes(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """A blind hole's floor: one box under the ring, its top face at z = −depth (none for a
        through hole)."""
        if not self.floor:
            return []
        half = self.outer_radius
        return [(np.array([half, half, 0.5 * self.floor_thickness]),
                 np.array([0.0, 0.0, -self.depth - 0.5 * self.floor_thickness]), np.eye(3))]

    def boxes(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Every box of the module (ring, patch, floor)."""
        return self.ring_boxes() + self.patch_boxes() + self.floor_boxes()

    def bore_radius_max(self) -> float:
        """Largest distance from the axis to the bore wall (the polygon's corners), m."""
        return self.radius / np.cos(np.pi / self.n_segments)


def add_hole_module(body, geometry: HoleModuleGeometry, material: ContactMaterial, name: str,
                    rgba=(0.55, 0.55, 0.6, 1.0)) -> None:
    """Add the module's boxes to an MjSpec body whose frame is the hole frame."""
    import mujoco

    for k, (half, centre, R) in enumerate(geometry.boxes()):
        g = body.add_geom()
        g.name = f"{name}_box{k}"
        g.type = mujoco.mjtGeom.mjGEOM_BOX
        g.size = half
        g.pos = centre
        g.quat = quat_wxyz(R)
        g.contype, g.conaffinity = WORK_BIT, ROBOT_BIT
        g.rgba = rgba
        material.apply(g)


@dataclass(frozen=True)
class PegGeometry:
    """A cylindrical peg with a 45° tip chamfer (metres)."""

    radius: float
    length: float = 0.05
    chamfer: float = 0.0005
    n_facets: int = 32

    def __post_init__(self) -> None:
        if not 0.0005 < self.radius < 0.05:
            raise ConfigError(f"peg radius {self.radius} m is outside (0.5 mm, 50 mm); lengths are metres")
        if not 0.0 < self.chamfer < self.radius:
            raise ConfigError(f"peg chamfer {self.chamfer} m must be positive and below the radius {self.radius} m")
        if self.length <= 2 * self.chamfer:
            raise ConfigError(f"peg length {self.length} m is too short for its chamfer")

    def frustum_vertices(self) -> np.ndarray:
        """(2 n, 3) vertices of the chamfer in the peg frame: the tip circle (r − c) at z = 0 and
        the full circle at z = −c (the peg body lies at z < 0: z points out of the tip)."""
        th = 2 * np.pi * np.arange(self.n_facets) / self.n_facets
        ring = np.column_stack([np.cos(th), np.sin(th)])
        r_tip = self.radius - self.chamfer
        tip = np.column_stack([r_tip * ring, np.zeros(self.n_facets)])
        top = np.column_stack([self.radius * ring, np.full(self.n_facets, -self.chamfer)])
        return np.vstack([tip, top])


def add_peg(spec, body, geometry: PegGeometry, material: ContactMaterial, T_body_peg: np.ndarray,
            name: str = "peg", density: float = 7850.0) -> None:
    """Add the peg (cylinder + chamfer mesh) to ``body`` at ``T_body_peg`` (steel by default)."""
    import mujoco

    mesh = spec.add_mesh()
    mesh.name = f"{name}_chamfer"
    mesh.uservert = geometry.frustum_vertices().ravel()
    R, p = T_body_peg[:3, :3], T_body_peg[:3, 3]
    q = quat_wxyz(R)
    tip = body.add_geom()
    tip.name = f"{name}_tip"
    tip.type = mujoco.mjtGeom.mjGEOM_MESH
    tip.meshname = mesh.name
    tip.pos, tip.quat = p, q
    shaft_len = geometry.length - geometry.chamfer
    shaft = body.add_geom()
    shaft.name = f"{name}_shaft"
    shaft.type = mujoco.mjtGeom.mjGEOM_CYLINDER
    shaft.size = [geometry.radius, 0.5 * shaft_len, 0.0]
    shaft.pos = p + R @ np.array([0.0, 0.0, -geometry.chamfer - 0.5 * shaft_len])
    shaft.quat = q
    for g in (tip, shaft):
        g.contype, g.conaffinity = PEG_TYPE, PEG_AFFINITY
        g.density = density
        g.rgba = (0.75, 0.75, 0.8, 1.0)
        material.apply(g)
