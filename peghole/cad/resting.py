"""The stable resting poses of a part on a flat table (issue #17: any face may be up).

A pose is named by the part-frame direction that points down onto the table, ``normal`` (the
outward normal of the face the part stands on), and given as ``T_rest_part``: the rotation
taking the part frame into the *rest frame* (z up, the table at z = 0 under the part's lowest
point), the part-frame origin kept above the rest frame's origin. A placement on the table is
then ``T_base_part = Rz(yaw) · T_rest_part`` moved to (x, y, table z).

Which faces are stable, and how likely each is, come from trimesh's quasi-static analysis
(``trimesh.poses.compute_stable_poses``: the convex hull's faces, the toppling graph from the
centre of mass, each face's probability the solid angle of orientations that end on it). Kept
are the faces with a real support polygon (``min_area_fraction`` of the largest one) whose centre
of mass projects at least ``min_margin_fraction`` of the polygon's size inside it and that a
dropped part meets at least ``min_probability`` of the time; the probabilities are renormalised
over those. Pure functions of the mesh.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import trimesh

from peghole import spatial
from peghole.errors import WorkpieceError

#: face names of ``resting_face``: the axis whose direction points down onto the table
AXIS_NAMES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0), "+z": (0, 0, 1), "-z": (0, 0, -1),
              "top": (0, 0, 1), "bottom": (0, 0, -1)}
NAME_TOL_DEG = 1.0  # a normal this close to an axis is named after it
SNAP_DEG = 25.0  # a named face resolves to the stable pose within this of the axis


@dataclass(frozen=True)
class RestingPose:
    """One stable way the part lies on the table."""

    name: str  # "-z" (on its bottom, the CAD's upright), "+z" (upside down), "+x", ... or "face<k>"
    normal: np.ndarray  # (3,) part frame: the support face's outward normal, pointing down onto the table
    T_rest_part: np.ndarray  # (4, 4): part frame -> rest frame (z up, table at z = 0)
    probability: float  # quasi-static probability of landing so, over the kept poses
    support_area_m2: float  # area of the support polygon (the convex hull's face)
    margin_m: float  # distance of the centre of mass's projection inside the support polygon's edge

    @property
    def up(self) -> np.ndarray:
        """The part-frame direction that points up (the side a camera above sees)."""
        return -self.normal


def rest_rotation(normal: np.ndarray) -> np.ndarray:
    """The smallest rotation R taking the part-frame ``normal`` to -z (R @ normal = [0, 0, -1]);
    exactly the identity for -z, a half turn about x for +z."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    down = np.array([0.0, 0.0, -1.0])
    c = float(n @ down)
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        return spatial.rotvec_to_matrix([np.pi, 0.0, 0.0])
    axis = np.cross(n, down)
    return spatial.rotvec_to_matrix(axis / np.linalg.norm(axis) * np.arccos(np.clip(c, -1.0, 1.0)))


def rest_transform(mesh: trimesh.Trimesh, normal: np.ndarray) -> np.ndarray:
    """T_rest_part: ``rest_rotation(normal)``, lifted so that the mesh's lowest point is at z = 0."""
    R = rest_rotation(normal)
    zmin = float((np.asarray(mesh.vertices) @ R.T)[:, 2].min())
    return spatial.transform_from(R, [0.0, 0.0, -zmin])


def face_name(normal: np.ndarray, k: int) -> str:
    """``+x``/``-x``/... when ``normal`` lies within NAME_TOL_DEG of an axis, else ``face<k>``."""
    n = np.asarray(normal, float)
    for name, a in list(AXIS_NAMES.items())[:6]:
        if spatial.angle_between(n, a) < np.radians(NAME_TOL_DEG):
            return name
    return f"face{k}"


def _support(hull: trimesh.Trimesh, normal: np.ndarray, com: np.ndarray) -> tuple[float, float]:
    """(area, margin) of the hull's support polygon for ``normal``: the hull vertices on the
    supporting plane, projected into it; the margin is the centre of mass's distance inside the
    polygon's nearest edge (negative outside)."""
    from scipy.spatial import ConvexHull, QhullError

    V = np.asarray(hull.vertices)
    h = V @ normal
    on = V[h > h.max() - 1e-5 * max(float(np.ptp(h)), 1e-9) - 1e-7]
    F = spatial.frame_from_axis(normal)
    uv = (on @ F[:3, :2])
    c = com @ F[:3, :2]
    try:
        poly = ConvexHull(uv)
    except (QhullError, ValueError):  # an edge or a vertex: no area
        return 0.0, -np.inf
    margin = -float(np.max(poly.equations[:, :2] @ c + poly.equations[:, 2]))
    return float(poly.volume), margin


_POSES: dict[tuple, list[RestingPose]] = {}


def stable_poses(mesh: trimesh.Trimesh, min_area_fraction: float = 0.005,
                 min_margin_fraction: float = 0.02, min_probability: float = 0.05) -> list[RestingPose]:
    """The stable resting poses of ``mesh`` (metres, part frame), most probable first (module
    docstring). ``min_area_fraction``: a support polygon smaller than this share of the largest
    is not a face to stand on (an edge, a chamfer); ``min_margin_fraction``: the centre of mass
    must project at least this share of the polygon's square-root area inside its edge;
    ``min_probability``: rarer poses are left out (a thin plate on its edge: 0.5-3 % on the zoo's
    plates, and a top-down scan sees only a featureless strip of it)."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise WorkpieceError("stable_poses needs a non-empty trimesh.Trimesh")
    key = (hashlib.sha1(np.ascontiguousarray(mesh.vertices).tobytes() + np.ascontiguousarray(mesh.faces).tobytes())
           .hexdigest(), min_area_fraction, min_margin_fraction, min_probability)
    if key not in _POSES:  # memoised on the mesh's content (the panel's hull analysis takes 0.2 s)
        if len(_POSES) > 16:
            _POSES.clear()
        _POSES[key] = _stable_poses(mesh, min_area_fraction, min_margin_fraction, min_probability)
    return list(_POSES[key])


def _stable_poses(mesh: trimesh.Trimesh, min_area_fraction: float, min_margin_fraction: float,
                  min_probability: float) -> list[RestingPose]:
    hull = mesh.convex_hull
    com = np.asarray(mesh.center_mass if mesh.is_watertight else hull.center_mass, float)
    # trimesh's toppling graph (one deterministic sample at the centre of mass)
    transforms, probs = trimesh.poses.compute_stable_poses(mesh, center_mass=com, sigma=0.0, n_samples=1, seed=0)
    found = []
    for T, p in zip(transforms, probs):
        n = np.asarray(T[:3, :3]).T @ np.array([0.0, 0.0, -1.0])  # part-frame direction onto the table
        n /= np.linalg.norm(n)
        area, margin = _support(hull, n, com)
        found.append((n, float(p), area, margin))
    if not found:
        raise WorkpieceError("stable_poses: the mesh has no stable face (is it a closed solid?)")
    a_max = max(f[2] for f in found)
    kept = [f for f in found if f[2] >= min_area_fraction * a_max and f[3] >= min_margin_fraction * np.sqrt(f[2])
            and f[1] >= min_probability * sum(g[1] for g in found)]
    total = sum(f[1] for f in kept)
    kept.sort(key=lambda f: -f[1])
    return [RestingPose(face_name(n, k), n, rest_transform(mesh, n), p / total, area, margin)
            for k, (n, p, area, margin) in enumerate(kept)]


def resolve_face(mesh: trimesh.Trimesh, face: str | int, where: str = "resting_face") -> np.ndarray:
    """The part-frame normal onto the table of a named face: ``top``/``bottom``/``+x``/... (the
    stable pose within SNAP_DEG of that axis: a part on its top whose bosses tilt it rests tilted)
    or an index into ``stable_poses`` (most probable first). WorkpieceError naming the stable
    faces when there is none such."""
    poses = stable_poses(mesh)
    listing = ", ".join(f"{k}: {p.name} (normal {np.round(p.normal, 3).tolist()}, p={p.probability:.2f})"
                        for k, p in enumerate(poses))
    if isinstance(face, (int, np.integer)) and not isinstance(face, bool):
        if not 0 <= face < len(poses):
            raise WorkpieceError(f"{where}: {face} is not a stable pose index; the part's stable poses: {listing}")
        return poses[face].normal.copy()
    key = str(face).strip().lower()
    if key.isdigit():
        return resolve_face(mesh, int(key), where)
    if key not in AXIS_NAMES:
        raise WorkpieceError(f"{where}: {face!r} is not a face; give top, bottom, +x, -x, +y, -y, +z, -z or a "
                             f"stable pose index ({listing})")
    axis = np.array(AXIS_NAMES[key], float)
    near = [p for p in poses if spatial.angle_between(p.normal, axis) < np.radians(SNAP_DEG)]
    if not near:
        raise WorkpieceError(f"{where}: the part cannot rest on its {key} face (no stable pose within {SNAP_DEG:.0f} "
                             f"deg of {axis.tolist()}); its stable poses: {listing}")
    return min(near, key=lambda p: spatial.angle_between(p.normal, axis)).normal.copy()


def rest_normal(workpiece) -> np.ndarray:
    """The part-frame direction onto the table of the part's own resting face: its
    ``rest_normal`` when given, else the face opposite its ``approach`` (holes up)."""
    n = getattr(workpiece, "rest_normal", None)
    n = -np.asarray(workpiece.approach, float) if n is None else np.asarray(n, float)
    return n / np.linalg.norm(n)


def own_rest(workpiece) -> np.ndarray:
    """T_rest_part of the part on its own resting face (``rest_normal``)."""
    return rest_transform(workpiece.mesh, rest_normal(workpiece))


def opens_towards_table(axis_base: np.ndarray, min_up: float = -0.05) -> bool:
    """A hole whose axis (out of the material, base frame) points down past ``min_up`` (its z)
    opens towards the table: no peg reaches it from above."""
    a = np.asarray(axis_base, float)
    return bool(a[2] / np.linalg.norm(a) < min_up)


def on_face(workpiece, face: str | int | None):
    """``workpiece`` resting on ``face`` (``resolve_face``) instead of its own; itself for None."""
    from dataclasses import replace

    if face is None:
        return workpiece
    return replace(workpiece, rest_normal=resolve_face(workpiece.mesh, face, f"{workpiece.name}: resting_face"))


def footprint_radius(workpiece, T_base_part: np.ndarray) -> float:
    """Half the diagonal of the part's bounding box on the table (its rest frame's x-y extents:
    the part frame's own for a part upright in its CAD) at ``T_base_part``."""
    R_rest = rest_rotation(T_base_part[:3, :3].T @ np.array([0.0, 0.0, -1.0]))
    V = np.asarray(workpiece.mesh.vertices)
    V = V if np.array_equal(R_rest, np.eye(3)) else V @ R_rest.T
    return 0.5 * float(np.linalg.norm(np.ptp(V, axis=0)[:2]))


def face_of(workpiece, T_base_part: np.ndarray, tol_deg: float = 5.0) -> str:
    """The name of the face the part lies on at ``T_base_part``: ``nominal`` for its own resting
    face (within ``tol_deg``: the panel's stable bottom is 1.8 deg off its CAD's), else the nearest
    stable pose's name within ``tol_deg``, else ``tilted``."""
    down = np.asarray(T_base_part)[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    if spatial.angle_between(down, rest_normal(workpiece)) < np.radians(tol_deg):
        return "nominal"
    best = min(stable_poses(workpiece.mesh), key=lambda p: spatial.angle_between(p.normal, down))
    return best.name if spatial.angle_between(best.normal, down) < np.radians(tol_deg) else "tilted"
