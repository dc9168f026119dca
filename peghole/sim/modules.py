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

A square or rectangular hole (``half_size`` = (w/2, h/2), w along the hole frame's x) is the
same three layers as rectangles: four wall boxes whose inner faces are the bore's four sides
(the x walls run the full outer length, so the corners are closed), four patch boxes around
them out to ``patch_width``, and the floor.

A keyed bore (``key`` = (width, depth), issue #22) is the ring with a rectangular notch
towards the hole frame's +x: the ring boxes that would cross the notch are left out, two cheek
boxes (their inner faces on the plane x = R, just outside the circle) frame its sides from
|y| = width/2 outwards, and a back box closes it at x = R + depth; the whole module depth.
A keyed peg (``PegGeometry.key``) carries a rib along its +x, from its tip face back; with
``key_chamfer`` its tip edges (the two sides and the outer face) are chamfered as the peg's tip
is (a convex mesh), so a rib that comes down within the chamfer of the slot is guided in.

A *peg* is a cylinder (a MuJoCo primitive) with its tip chamfer as a convex frustum mesh: a
0.5 mm × 45° chamfer lets the peg catch the rim and self-centre as a real chamfered pin does.
A square/rectangular peg (``half_size``) is a box with the same chamfer as a truncated pyramid
(the tip rectangle (w − 2c) × (h − 2c), the full one c behind it), its w side along the peg
frame's x.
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
    half_size: tuple[float, float] | None = None  # a square/rect bore: (w/2, h/2) along the frame's x, y
    key: tuple[float, float] | None = None  # a keyed bore's slot (width, depth beyond the radius) towards +x

    def __post_init__(self) -> None:
        if self.key is not None and not (0.0 < self.key[0] < self.radius and 0.0 < self.key[1] < self.ring_width):
            raise ConfigError(f"key slot {self.key} m: width below the bore radius {self.radius} m and depth below "
                              f"the ring width {self.ring_width} m")
        if self.half_size is not None and not (0.00025 < min(self.half_size) and max(self.half_size) < 0.05):
            raise ConfigError(f"hole half sizes {self.half_size} m are outside (0.25 mm, 50 mm); lengths are metres")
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
        """Inscribed radius of the ring's outer polygon (a rectangle's: its short half side), m."""
        if self.half_size is not None:
            return min(self.half_size) + self.ring_width
        return self.radius + self.ring_width

    def _rect_layer(self, hx: float, hy: float, w: float, z_top: float, thickness: float):
        """Four boxes framing the rectangle ±hx × ±hy, ``w`` wide, top at ``z_top``: the x walls
        (normal ±x) run the whole outer length and close the corners."""
        zc, t2 = z_top - 0.5 * thickness, 0.5 * thickness
        eye = np.eye(3)
        return [(np.array([0.5 * w, hy + w, t2]), np.array([sx * (hx + 0.5 * w), 0.0, zc]), eye) for sx in (1, -1)] + \
               [(np.array([hx, 0.5 * w, t2]), np.array([0.0, sy * (hy + 0.5 * w), zc]), eye) for sy in (1, -1)]

    def ring_boxes(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """(half_sizes (3,), centre (3,), R (3, 3)) of each ring box in the hole frame."""
        if self.half_size is not None:
            return self._rect_layer(*self.half_size, self.ring_width, 0.0, self.depth)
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
        return boxes if self.key is None else self._keyed(boxes)

    def _keyed(self, boxes):
        """The ring with the key notch towards +x: the boxes whose span reaches |y| < width/2 on
        the +x side left out, the cheeks and the back box added (module docstring)."""
        n, R0, w = self.n_segments, self.radius, self.ring_width
        kw, kd = self.key
        half_t = (R0 + w) * np.tan(np.pi / n)
        out = []
        for (half, centre, R) in boxes:
            th = np.arctan2(centre[1], centre[0])
            # the box's tangential span at its inner face reaches this far round from its centre line
            y_lo = abs(R0 * np.sin(th)) - half_t * abs(np.cos(th))
            if np.cos(th) > 0 and y_lo < 0.5 * kw:
                continue
            out.append((half, centre, R))
        # the cheeks reach from the notch's side out past the first kept box's inner edge
        y_far = (R0 + w) * np.sin(self._keyed_half_angle()) + half_t
        x_in, x_out = R0, R0 + w
        zc, hz = -0.5 * self.depth, 0.5 * self.depth
        for sy in (1, -1):
            out.append((np.array([0.5 * (x_out - x_in), 0.5 * (y_far - 0.5 * kw), hz]),
                        np.array([0.5 * (x_in + x_out), sy * 0.5 * (y_far + 0.5 * kw), zc]), np.eye(3)))
        out.append((np.array([0.5 * (x_out - R0 - kd), 0.5 * kw, hz]), np.array([0.5 * (x_out + R0 + kd), 0.0, zc]),
                    np.eye(3)))
        return out

    def _keyed_half_angle(self) -> float:
        """The angle from +x of the farthest ring box left out for the notch (rad)."""
        n, R0, w = self.n_segments, self.radius, self.ring_width
        half_t = (R0 + w) * np.tan(np.pi / n)
        th = 2 * np.pi * np.arange(n) / n
        th = np.where(th > np.pi, th - 2 * np.pi, th)
        cut = (np.cos(th) > 0) & (np.abs(R0 * np.sin(th)) - half_t * np.abs(np.cos(th)) < 0.5 * self.key[0])
        return float(np.abs(th[cut]).max()) if cut.any() else 0.0

    def patch_boxes(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The entry surface around the ring: a second ring of ``n_segments`` boxes, ``patch_width``
        wide and ``patch_thickness`` thick, from the ring's outer polygon out to
        ``footprint_radius``, flush with the ring's top. An annulus rather than a square, so the
        module stays within ``footprint_radius`` of its axis and never covers a neighbouring
        hole 15 mm away (a 60 mm square patch plugged the holes of a small insert)."""
        if self.half_size is not None:
            hx, hy = (h + self.ring_width for h in self.half_size)
            return self._rect_layer(hx, hy, self.patch_width, 0.0, self.patch_thickness)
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
        hx = hy = self.outer_radius
        if self.half_size is not None:
            hx, hy = (h + self.ring_width for h in self.half_size)
        return [(np.array([hx, hy, 0.5 * self.floor_thickness]),
                 np.array([0.0, 0.0, -self.depth - 0.5 * self.floor_thickness]), np.eye(3))]

    def boxes(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Every box of the module (ring, patch, floor)."""
        return self.ring_boxes() + self.patch_boxes() + self.floor_boxes()

    def bore_radius_max(self) -> float:
        """Largest distance from the axis to the bore wall (the polygon's corners), m."""
        if self.half_size is not None:
            return float(np.hypot(*self.half_size))
        return self.radius / np.cos(np.pi / self.n_segments)

    def footprint_half_size(self) -> tuple[float, float] | None:
        """A rectangular module's outer half sides (its surface covers this rectangle), m."""
        if self.half_size is None:
            return None
        return tuple(h + self.ring_width + self.patch_width for h in self.half_size)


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
    """A cylindrical peg with a 45° tip chamfer (metres); with ``half_size`` (w/2, h/2) a box peg
    (square or rectangular, w along the peg frame's x; ``radius`` is then its circumscribed one)."""

    radius: float
    length: float = 0.05
    chamfer: float = 0.0005
    n_facets: int = 32
    half_size: tuple[float, float] | None = None
    key: tuple[float, float] | None = None  # a keyed peg's rib (width, outer radius) along +x from the tip face
    key_length: float = 0.03
    key_chamfer: float = 0.0  # the rib's tip edges chamfered (45°) this much; 0: a sharp box

    def __post_init__(self) -> None:
        if self.key is not None and not (0.0 < self.key[0] < self.radius < self.key[1] < self.radius + 0.01
                                         and self.key_length < self.length
                                         and 0.0 <= self.key_chamfer < min(0.5 * self.key[0], self.key_length,
                                                                           self.key[1] - self.radius)):
            raise ConfigError(f"peg key rib {self.key} m: (width below the radius {self.radius} m, outer radius "
                              "beyond it by under 10 mm), key_length below the peg's length, key_chamfer below "
                              "half the rib's width, its length and its reach beyond the peg")
        if not 0.0005 < self.radius < 0.05:
            raise ConfigError(f"peg radius {self.radius} m is outside (0.5 mm, 50 mm); lengths are metres")
        smallest = self.radius if self.half_size is None else min(self.half_size)
        if not 0.0 < self.chamfer < smallest:
            raise ConfigError(f"peg chamfer {self.chamfer} m must be positive and below the peg's half width "
                              f"{smallest} m")
        if self.length <= 2 * self.chamfer:
            raise ConfigError(f"peg length {self.length} m is too short for its chamfer")

    def rib_vertices(self) -> np.ndarray:
        """(12, 3) vertices of the chamfered key rib in the peg frame: the tip face (z = 0) narrowed
        by ``key_chamfer`` on its sides and outer edge, the full section ``key_chamfer`` behind it,
        and the back face at z = −key_length (the rib starts inside the shaft: r_in = r − chamfer)."""
        (kw, r_out), c = self.key, self.key_chamfer
        r_in = self.radius - self.chamfer

        def rect(x1, hy, z):
            return [[r_in, -hy, z], [x1, -hy, z], [x1, hy, z], [r_in, hy, z]]
        return np.array(rect(r_out - c, 0.5 * kw - c, 0.0) + rect(r_out, 0.5 * kw, -c)
                        + rect(r_out, 0.5 * kw, -self.key_length), float)

    def cross_section_m2(self) -> float:
        """The shaft's cross-section area, m² (π r² for a round peg, w h for a box one)."""
        if self.half_size is None:
            return np.pi * self.radius**2
        return 4.0 * self.half_size[0] * self.half_size[1]

    def frustum_vertices(self) -> np.ndarray:
        """(2 n, 3) vertices of the chamfer in the peg frame: the tip circle (r − c) at z = 0 and
        the full circle at z = −c (the peg body lies at z < 0: z points out of the tip); a box
        peg's: the tip rectangle and the full one (8 vertices)."""
        if self.half_size is not None:
            c, (hx, hy) = self.chamfer, self.half_size
            corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float)
            return np.vstack([np.column_stack([corners * [hx - c, hy - c], np.zeros(4)]),
                              np.column_stack([corners * [hx, hy], np.full(4, -c)])])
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
    if geometry.half_size is None:
        shaft.type = mujoco.mjtGeom.mjGEOM_CYLINDER
        shaft.size = [geometry.radius, 0.5 * shaft_len, 0.0]
    else:
        shaft.type = mujoco.mjtGeom.mjGEOM_BOX
        shaft.size = [*geometry.half_size, 0.5 * shaft_len]
    shaft.pos = p + R @ np.array([0.0, 0.0, -geometry.chamfer - 0.5 * shaft_len])
    shaft.quat = q
    geoms = [tip, shaft]
    if geometry.key is not None:  # the key rib along +x, its bottom face flush with the tip face
        kw, r_out = geometry.key
        r_in = geometry.radius - geometry.chamfer  # inside the shaft: no step at the tip
        rib = body.add_geom()
        rib.name = f"{name}_key"
        if geometry.key_chamfer > 0.0:  # a convex mesh with the chamfered tip edges
            rib_mesh = spec.add_mesh()
            rib_mesh.name = f"{name}_key_rib"
            rib_mesh.uservert = geometry.rib_vertices().ravel()
            rib.type = mujoco.mjtGeom.mjGEOM_MESH
            rib.meshname = rib_mesh.name
            rib.pos = p
        else:
            rib.type = mujoco.mjtGeom.mjGEOM_BOX
            rib.size = [0.5 * (r_out - r_in), 0.5 * kw, 0.5 * geometry.key_length]
            rib.pos = p + R @ np.array([0.5 * (r_in + r_out), 0.0, -0.5 * geometry.key_length])
        rib.quat = q
        geoms.append(rib)
    for g in geoms:
        g.contype, g.conaffinity = PEG_TYPE, PEG_AFFINITY
        g.density = density
        g.rgba = (0.75, 0.75, 0.8, 1.0)
        material.apply(g)
