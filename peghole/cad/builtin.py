"""Built-in workpieces, made from closed meshes with exact booleans (manifold3d via trimesh).

``panel`` (the default) is like seed 000's carbon-fibre safety-cell portion: a doubly curved
shell about 400 x 300 mm, 4 mm thick, with a bent-down flange on one long edge and a ramp that
rises at one end, so the part has no symmetry. Three through holes of 10, 12 and 14 mm sit in
bosses under the shell (18 mm deep, enough for an 8 mm insertion); their axes follow the surface
normal and differ by 16.6-28.8 degrees; hole ``h3`` lies on the ramp, tilted 17.6 degrees (the seed's tilted hole 3).

``plate`` is a flat 180 x 120 x 12 mm plate with three holes and a corner block, for tests.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import trimesh

from peghole import spatial
from peghole.cad.workpiece import Hole, Workpiece

# Panel surface: z = f(x, y), metres. A doubly curved shell with unequal, rotated principal
# curvatures (no axis of revolution: a paraboloid of revolution lets registration slide and spin
# on it) plus a cubic ramp for x > RAMP_X0.
SURF_A, SURF_B, SURF_C = 1.0, 0.45, 0.35
PANEL_HALF = (0.200, 0.150)
PANEL_THICKNESS = 0.004
RAMP_X0, RAMP_K = 0.04, 8.0
FLANGE_DEPTH = 0.025
BOSS_LENGTH = 0.018
BOSS_WALL = 0.007

PANEL_HOLES = (  # name, (x, y) on the surface, diameter (m)
    ("h1", (-0.080, -0.090), 0.010),
    ("h2", (0.000, 0.090), 0.012),
    ("h3", (0.110, -0.060), 0.014),
)


def panel_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Top-surface height f(x, y) of the panel (m)."""
    ramp = RAMP_K * np.maximum(0.0, x - RAMP_X0) ** 3
    return SURF_A * x**2 + SURF_B * y**2 + SURF_C * x * y + ramp


def panel_normal(x: float, y: float) -> np.ndarray:
    """Unit upward normal of the top surface at (x, y)."""
    fx = 2 * SURF_A * x + SURF_C * y + 3 * RAMP_K * max(0.0, x - RAMP_X0) ** 2
    fy = 2 * SURF_B * y + SURF_C * x
    n = np.array([-fx, -fy, 1.0])
    return n / np.linalg.norm(n)


def _heightfield_solid(xs: np.ndarray, ys: np.ndarray, top: np.ndarray, bottom: np.ndarray) -> trimesh.Trimesh:
    """A closed solid between two height grids (ny, nx) over the same xy grid."""
    ny, nx = top.shape
    X, Y = np.meshgrid(xs, ys)
    vt = np.column_stack([X.ravel(), Y.ravel(), top.ravel()])
    vb = np.column_stack([X.ravel(), Y.ravel(), bottom.ravel()])
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f_top = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    off = nx * ny
    f_bot = np.concatenate([np.column_stack([a, c, b]), np.column_stack([a, d, c])]) + off
    # side walls along the border loop (counter-clockwise seen from +z)
    border = np.concatenate([idx[0, :], idx[1:, -1], idx[-1, -2::-1], idx[-2:0:-1, 0]])
    nxt = np.roll(border, -1)
    f_side = np.concatenate([np.column_stack([border, border + off, nxt]),
                             np.column_stack([nxt, border + off, nxt + off])])
    mesh = trimesh.Trimesh(np.vstack([vt, vb]), np.vstack([f_top, f_bot, f_side]), process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _oriented_cylinder(radius: float, z0: float, z1: float, T_part_frame: np.ndarray, sections: int = 64) -> trimesh.Trimesh:
    """Cylinder along the frame's z from z0 to z1 (z0 < z1)."""
    T = T_part_frame @ spatial.transform_from(p=[0.0, 0.0, 0.5 * (z0 + z1)])
    return trimesh.creation.cylinder(radius=radius, height=z1 - z0, transform=T, sections=sections)


def _finish(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh.remove_unreferenced_vertices()
    return mesh


@lru_cache(maxsize=1)
def _panel_mesh_and_holes() -> tuple[trimesh.Trimesh, tuple[Hole, ...]]:
    hx, hy = PANEL_HALF
    xs = np.linspace(-hx, hx, 101)
    ys = np.linspace(-hy, hy, 76)
    X, Y = np.meshgrid(xs, ys)
    top = panel_height(X, Y)
    shell = _heightfield_solid(xs, ys, top, top - PANEL_THICKNESS)
    # Flange: a 4 mm wall bent down along the y = -hy edge.
    fy = np.array([-hy, -hy + PANEL_THICKNESS])
    ftop = panel_height(*np.meshgrid(xs, fy)) - 0.5 * PANEL_THICKNESS
    flange = _heightfield_solid(xs, fy, ftop, ftop - FLANGE_DEPTH)
    solid = trimesh.boolean.union([shell, flange], engine="manifold")
    holes = []
    bosses, drills = [], []
    for name, (x, y), d in PANEL_HOLES:
        c = np.array([x, y, float(panel_height(np.array(x), np.array(y)))])
        n = panel_normal(x, y)
        T = spatial.frame_from_axis(n, c)
        bosses.append(_oriented_cylinder(0.5 * d + BOSS_WALL, -BOSS_LENGTH, -0.001, T))
        drills.append(_oriented_cylinder(0.5 * d, -BOSS_LENGTH - 0.002, 0.005, T))
        holes.append(Hole(name, c, n, d, BOSS_LENGTH))
    solid = trimesh.boolean.union([solid, *bosses], engine="manifold")
    solid = trimesh.boolean.difference([solid, *drills], engine="manifold")
    return _finish(solid), tuple(holes)


def panel() -> Workpiece:
    """The default part (see module docstring)."""
    mesh, holes = _panel_mesh_and_holes()
    return Workpiece("panel", mesh.copy(), list(holes))


PLATE_SIZE = (0.180, 0.120, 0.012)
PLATE_HOLES = (("p1", (-0.050, -0.025), 0.008), ("p2", (0.010, 0.030), 0.010), ("p3", (0.055, -0.020), 0.012))


@lru_cache(maxsize=1)
def _plate_mesh_and_holes() -> tuple[trimesh.Trimesh, tuple[Hole, ...]]:
    sx, sy, sz = PLATE_SIZE
    plate = trimesh.creation.box((sx, sy, sz), spatial.transform_from(p=[0, 0, -sz / 2]))
    block = trimesh.creation.box((0.040, 0.030, 0.020), spatial.transform_from(p=[-sx / 2 + 0.020, sy / 2 - 0.015, 0.010]))
    solid = trimesh.boolean.union([plate, block], engine="manifold")
    holes, drills = [], []
    for name, (x, y), d in PLATE_HOLES:
        c = np.array([x, y, 0.0])
        drills.append(_oriented_cylinder(0.5 * d, -sz - 0.002, 0.005, spatial.transform_from(p=c)))
        holes.append(Hole(name, c, np.array([0.0, 0.0, 1.0]), d, sz))
    solid = trimesh.boolean.difference([solid, *drills], engine="manifold")
    return _finish(solid), tuple(holes)


def plate() -> Workpiece:
    """A flat test plate with three holes and a corner block (see module docstring)."""
    mesh, holes = _plate_mesh_and_holes()
    return Workpiece("plate", mesh.copy(), list(holes))


BUILTIN = {"panel": panel, "plate": plate}


def _plug(name: str) -> Workpiece:  # the plug pair of seed 002's cell lives in cad/plugs.py
    from peghole.cad import plugs

    return plugs.PLUGS[name]()


BUILTIN.update({n: (lambda n=n: _plug(n)) for n in ("plug_a", "plug_b")})
