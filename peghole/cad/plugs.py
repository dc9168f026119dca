"""Built-in plug workpieces of seed 002's cell: an XLR/Neutrik-like pair.

``plug_b`` (workpiece B, female) is a receptacle that lies on the table: a 34 x 28 x 14 mm
housing with a latch tab on its +x side and a notched -x/+y corner (so no rotation or mirror
maps it onto itself), a 26 mm collar on top and a keyed bore of 19.5 mm diameter and 18 mm
depth; the key is a 3 mm wide, 1.5 mm deep slot in the bore wall towards +y. Its one hole,
``bore``, is the mating axis: centre on the collar's top face, axis +z (out of the material).

``plug_a`` (workpiece A, male) is the plug the robot holds: a 19.0 mm shell, 40 mm long, with
its key rib (2.6 x 1.2 mm) along +y and a 24 mm cable boot. Its annotated "hole" ``mate`` is the
mating axis of the peg: centre at the tip, axis pointing out of the tip (the peg goes in along
-axis of B's bore, i.e. A's axis is anti-parallel to B's when mated).

The simulated workcell builds hole modules as rings of boxes; ``bore`` carries its key slot
(``Hole.key`` = (3.0, 1.5) mm towards its ``x_axis`` = +y, issue #22), so in MuJoCo B's bore is
the ring with the notch and A is the workcell's chamfered cylindrical peg with a key rib (the
slot less ``workcell.key_clearance_m`` = 0.4 mm in width and reach: 2.6 mm wide to 10.85 mm
from the axis, as A's 2.6 mm rib).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import trimesh

from peghole import spatial
from peghole.cad.workpiece import Hole, Workpiece

B_HOUSING = (0.034, 0.028, 0.014)  # x, y, z (m)
B_COLLAR_RADIUS, B_COLLAR_TOP = 0.013, 0.024
B_BORE_DIAMETER, B_BORE_DEPTH = 0.0195, 0.018
B_KEY_WIDTH, B_KEY_DEPTH = 0.003, 0.0015
A_DIAMETER, A_LENGTH, A_BOOT_RADIUS, A_BOOT_LENGTH = 0.0190, 0.040, 0.012, 0.030


def _box(size, centre) -> trimesh.Trimesh:
    return trimesh.creation.box(size, spatial.transform_from(p=centre))


def _cyl(radius: float, z0: float, z1: float, sections: int = 96) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=radius, height=z1 - z0, sections=sections,
                                     transform=spatial.transform_from(p=[0.0, 0.0, 0.5 * (z0 + z1)]))


@lru_cache(maxsize=1)
def _b_mesh() -> trimesh.Trimesh:
    sx, sy, sz = B_HOUSING
    housing = _box(B_HOUSING, [0.0, 0.0, 0.5 * sz])
    tab = _box((0.008, 0.010, 0.006), [0.5 * sx + 0.003, -0.004, 0.003])  # latch tab, off centre in y
    solid = trimesh.boolean.union([housing, tab, _cyl(B_COLLAR_RADIUS, sz - 0.001, B_COLLAR_TOP)], engine="manifold")
    notch = _box((0.010, 0.010, 0.010), [-0.5 * sx, 0.5 * sy, sz])  # the notched corner (top, -x/+y)
    r = 0.5 * B_BORE_DIAMETER
    bore = _cyl(r, B_COLLAR_TOP - B_BORE_DEPTH, B_COLLAR_TOP + 0.002)
    key = _box((B_KEY_WIDTH, 2 * B_KEY_DEPTH, B_BORE_DEPTH + 0.002),
               [0.0, r, B_COLLAR_TOP - 0.5 * B_BORE_DEPTH + 0.001])
    solid = trimesh.boolean.difference([solid, notch, bore, key], engine="manifold")
    solid.remove_unreferenced_vertices()
    return solid


@lru_cache(maxsize=1)
def _a_mesh() -> trimesh.Trimesh:
    r = 0.5 * A_DIAMETER
    shell = _cyl(r, 0.0, A_LENGTH)
    rib = _box((0.0026, 0.0024, A_LENGTH - 0.002), [0.0, r, 0.5 * A_LENGTH + 0.001])
    boot = _cyl(A_BOOT_RADIUS, A_LENGTH, A_LENGTH + A_BOOT_LENGTH)
    solid = trimesh.boolean.union([shell, rib, boot], engine="manifold")
    # tip at z = 0 pointing down (-z); the frame origin is the tip centre
    solid.remove_unreferenced_vertices()
    return solid


def bore_hole() -> Hole:
    """B's mating axis (part frame)."""
    return Hole("bore", np.array([0.0, 0.0, B_COLLAR_TOP]), np.array([0.0, 0.0, 1.0]), B_BORE_DIAMETER, B_BORE_DEPTH,
                x_axis=key_direction_b(), key=(B_KEY_WIDTH, B_KEY_DEPTH))


def key_direction_b() -> np.ndarray:
    """Unit vector (part frame of B) from the bore axis towards its key slot."""
    return np.array([0.0, 1.0, 0.0])


def plug_b() -> Workpiece:
    """Workpiece B, the female receptacle (see module docstring)."""
    return Workpiece("plug_b", _b_mesh().copy(), [bore_hole()])


def plug_a() -> Workpiece:
    """Workpiece A, the male plug (see module docstring); tip at the origin, axis -z."""
    return Workpiece("plug_a", _a_mesh().copy(),
                     [Hole("mate", np.zeros(3), np.array([0.0, 0.0, -1.0]), A_DIAMETER, A_LENGTH)],
                     approach=np.array([1.0, 0.0, 0.0]))


PLUGS = {"plug_a": plug_a, "plug_b": plug_b}
