"""Randomisers as pure functions of a generator: where the part lands, how it was made."""

from __future__ import annotations

import numpy as np
import trimesh

from peghole import spatial
from peghole.cad.resting import RestingPose, own_rest, stable_poses
from peghole.cad.workpiece import Workpiece


def resting_pose(workpiece: Workpiece, xy: np.ndarray, yaw: float, table_z: float = 0.0,
                 T_rest_part: np.ndarray | None = None) -> np.ndarray:
    """T_base_part of the part lying on the table (lowest point on z = table_z) at (x, y), yaw,
    on the face ``T_rest_part`` puts down (peghole.cad.resting; default: its own resting face,
    which for a part worked from +z is the CAD frame upright)."""
    R = spatial.rotvec_to_matrix([0.0, 0.0, yaw])
    R_rest = (own_rest(workpiece) if T_rest_part is None else T_rest_part)[:3, :3]
    if not np.array_equal(R_rest, np.eye(3)):  # on another face: the rest rotation first
        R = R @ R_rest
    zmin = float((workpiece.mesh.vertices @ R.T)[:, 2].min())
    return spatial.transform_from(R, [xy[0], xy[1], table_z - zmin])


def yaw_on_table(T_base_part: np.ndarray, T_rest_part: np.ndarray) -> float:
    """The yaw (rad) about the table normal of a part resting on the face of ``T_rest_part``."""
    R = T_base_part[:3, :3] @ T_rest_part[:3, :3].T
    return float(np.arctan2(R[1, 0], R[0, 0]))


def random_placement(workpiece: Workpiece, T_base_nominal: np.ndarray, rng: np.random.Generator,
                     max_offset: float, max_yaw: float, table_z: float = 0.0) -> np.ndarray:
    """A person drops the part roughly where planned: uniform offset in a square of half-size
    ``max_offset`` (m) and yaw uniform in +-``max_yaw`` (rad) about the table normal, on its own
    resting face (the nominal pose's)."""
    T_rest = own_rest(workpiece)
    yaw0 = yaw_on_table(T_base_nominal, T_rest)
    xy = T_base_nominal[:2, 3] + rng.uniform(-max_offset, max_offset, size=2)
    return resting_pose(workpiece, xy, yaw0 + rng.uniform(-max_yaw, max_yaw), table_z, T_rest)


def draw_face(workpiece: Workpiece, rng: np.random.Generator) -> RestingPose:
    """One of the part's stable resting poses, drawn with its quasi-static probability."""
    poses = stable_poses(workpiece.mesh)
    return poses[int(rng.choice(len(poses), p=np.array([p.probability for p in poses])))]


def anywhere_placement(workpiece: Workpiece, T_base_nominal: np.ndarray, rng: np.random.Generator,
                       max_offset: float = 0.25, table_z: float = 0.0, faces: str = "own") -> np.ndarray:
    """A person drops the part anywhere near the work area, at any yaw (issue #16's
    ``--placement anywhere``): offset uniform in a square of half-size ``max_offset`` (m) around the
    nominal position, yaw uniform in [0, 2 pi), resting on its own face (``faces='own'``) or on
    any stable face drawn by its probability (``'any_stable'``; the face is drawn after the
    offset and yaw, so ``own`` keeps its stream of draws)."""
    xy = T_base_nominal[:2, 3] + rng.uniform(-max_offset, max_offset, size=2)
    yaw = rng.uniform(0.0, 2.0 * np.pi)
    T_rest = draw_face(workpiece, rng).T_rest_part if faces == "any_stable" else None
    return resting_pose(workpiece, xy, yaw, table_z, T_rest)


def random_distractors(rng: np.random.Generator, n: int, T_base_nominal: np.ndarray, half_size: float,
                       T_base_part: np.ndarray, part_radius: float, table_z: float = 0.0,
                       clearance: float = 0.03) -> list[tuple[trimesh.Trimesh, np.ndarray]]:
    """``n`` other objects on the table (issue #16): boxes (30-120 mm sides, 20-80 mm tall) or
    upright cylinders (diameter 30-100 mm), at random yaw and positions in the work area (+-
    ``half_size`` around the nominal position, plus the part's radius), each at least
    ``clearance`` clear of the part's footprint circle (``part_radius`` about its position) and of
    the others. Returns (mesh in its own frame, T_base_object) pairs."""
    out: list[tuple[trimesh.Trimesh, np.ndarray, float]] = []
    c = T_base_nominal[:2, 3]
    for _ in range(200 * max(n, 1)):
        if len(out) == n:
            break
        if rng.uniform() < 0.5:
            size = np.array([rng.uniform(0.03, 0.12), rng.uniform(0.03, 0.12), rng.uniform(0.02, 0.08)])
            mesh, r = trimesh.creation.box(size), 0.5 * float(np.linalg.norm(size[:2]))
        else:
            d, h = rng.uniform(0.03, 0.10), rng.uniform(0.02, 0.08)
            mesh, r = trimesh.creation.cylinder(0.5 * d, h, sections=32), 0.5 * d
        xy = c + rng.uniform(-half_size - part_radius, half_size + part_radius, size=2)
        if np.linalg.norm(xy - T_base_part[:2, 3]) < part_radius + r + clearance:
            continue
        if any(np.linalg.norm(xy - T[:2, 3]) < r + ro + clearance for _, T, ro in out):
            continue
        zmin = float(mesh.vertices[:, 2].min())
        out.append((mesh, spatial.transform_from_rotvec([0.0, 0.0, rng.uniform(0, 2 * np.pi)], [xy[0], xy[1], table_z - zmin]), r))
    return [(m, T) for m, T, _ in out]


def fabricate(workpiece: Workpiece, rng: np.random.Generator, max_deviation: float) -> Workpiece:
    """The part as made: each hole moved within its entry plane by up to ``max_deviation`` (m).

    The mesh is deformed around each hole (vertices within the boss move rigidly with the hole,
    a smooth falloff blends into the unchanged surface 15 mm further out), so the real rim moves
    while the CAD stays as drawn - the deviation that only a direct hole measurement removes.
    """
    if max_deviation <= 0:
        return Workpiece(workpiece.name, workpiece.mesh.copy(), list(workpiece.holes), workpiece.approach,
                         workpiece.rest_normal)
    V = np.array(workpiece.mesh.vertices, dtype=np.float64)
    holes = []
    for h in workpiece.holes:
        T = h.frame()
        # Uniform in the disc of radius max_deviation, in the hole's entry plane.
        r = max_deviation * np.sqrt(rng.uniform())
        phi = rng.uniform(0, 2 * np.pi)
        delta = spatial.rotate(T, np.array([r * np.cos(phi), r * np.sin(phi), 0.0]))
        rel = V - h.center
        radial = np.linalg.norm(rel - np.outer(rel @ h.axis, h.axis), axis=1)
        r_in, r_out = 0.5 * h.diameter + 0.008, 0.5 * h.diameter + 0.023
        s = np.clip((r_out - radial) / (r_out - r_in), 0.0, 1.0)
        w = s * s * (3 - 2 * s)  # smoothstep falloff
        V += w[:, None] * delta
        holes.append(h.moved(h.center + delta))
    mesh = trimesh.Trimesh(V, np.array(workpiece.mesh.faces), process=False)
    return Workpiece(workpiece.name, mesh, holes, workpiece.approach, workpiece.rest_normal)
