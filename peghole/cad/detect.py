"""Hole detection from a triangle mesh alone, so a user's CAD without hole annotations works.

Method (pure functions over the mesh arrays, part frame, metres):

1. Split the surface into smooth patches: faces joined across edges whose dihedral angle is
   below ``crease_angle`` (default 40 deg, so cylinders tessellated with >= 10 sections stay in
   one patch while the sharp rim of a hole separates its wall from the faces around it).
2. Keep the patches that are full cylinders: the face normals all lie in one plane (the axis is
   the normal-scatter eigenvector of smallest eigenvalue), they cover the whole circle, and the
   vertices fit a circle in the plane across the axis.
3. Keep inner walls only: every face normal points towards the axis (material outside the
   cylinder). A boss's or pin's outer surface points away and is rejected.
4. Look at both ends of the wall. An end is *open* when the faces just beyond its rim face away
   from the hole (their normals agree with the end's outward direction): the part surface around
   an opening. A closed end is the floor of a blind hole (its normal points back into the hole).
   The entry is the open end whose outward direction has the larger dot product with ``approach``
   (for a through hole the end on the approach side; for a blind hole its only open end).
5. Describe the hole: axis = the entry end's outward direction (out of the material); centre =
   the fitted circle centre on the axis, at the entry rim (a plane fitted to the rim vertices,
   evaluated on the axis, so a rim on a sloped or curved face still gives the on-axis point);
   diameter = fitted circle through the wall vertices (the vertices of a tessellated cylinder lie
   on the true circle, so this is the circumscribed diameter, not the polygon's inscribed one);
   depth = wall length along the axis at the axis (entry rim to the other rim); through when
   the other end is open too, blind when it is a floor.

Accuracy on the built-in parts (64-section cylinders): centre < 0.5 mm, axis < 0.5 deg and
diameter < 0.2 mm from the annotations (measured far better; see tests/test_cad_detect.py).
A chamfer or counterbore at the entry is a separate patch: the centre is then reported at the
top of the cylindrical wall, below the chamfer.

6. A key slot (``key_slot``): a bore whose wall is cut open along its whole length by a
   rectangular notch has border edges that run along the axis. The notch's two side walls are
   the planes beside them; the key's direction is the mean of their radial directions, its width
   the distance between the two walls, its depth how far the walls reach beyond the radius. Only
   a slot with a wall on each side, narrower than the bore and reaching no more than a radius
   beyond it, is a key; anything else leaves the bore round.
"""

from __future__ import annotations

import numpy as np
import trimesh

from peghole import spatial
from peghole.cad.workpiece import Hole
from peghole.errors import WorkpieceError

MAX_COVERAGE_GAP = np.radians(60.0)  # largest angular gap between wall faces around the axis
AXIAL_COS = 0.95  # a border edge this parallel to the axis is a key slot's side, not a rim


def smooth_patches(mesh: trimesh.Trimesh, crease_angle: float) -> list[np.ndarray]:
    """Step 1: face-index arrays of the patches joined across edges flatter than crease_angle (rad)."""
    smooth = mesh.face_adjacency[mesh.face_adjacency_angles < crease_angle]
    comps = trimesh.graph.connected_components(smooth, nodes=np.arange(len(mesh.faces)), min_len=8)
    return [np.sort(np.asarray(c)) for c in comps]


def fit_axis(normals: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Step 2a: (unit axis (3,), ascending eigenvalues (3,)) of the weighted normal scatter.

    For a full cylinder the eigenvalues are (0, 0.5, 0.5) and the axis is the first eigenvector."""
    S = (normals * weights[:, None]).T @ normals / weights.sum()
    ev, vec = np.linalg.eigh(S)
    return vec[:, 0], ev


def fit_circle(points_2d: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Step 2b: algebraic (Kasa) least-squares circle of (N, 2) points: (centre (2,), radius, rms)."""
    A = np.column_stack([2.0 * points_2d, np.ones(len(points_2d))])
    b = (points_2d**2).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    r = float(np.sqrt(max(sol[2] + c @ c, 0.0)))
    rms = float(np.sqrt(np.mean((np.linalg.norm(points_2d - c, axis=1) - r) ** 2)))
    return c, r, rms


def max_angular_gap(angles: np.ndarray) -> float:
    """Step 2c: largest gap (rad) between sorted angles on the circle."""
    a = np.sort(np.mod(angles, 2 * np.pi))
    return float(np.max(np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))))


def rim_height(points_2d: np.ndarray, t: np.ndarray, centre_2d: np.ndarray) -> float:
    """Step 5a: axial coordinate of a rim at the axis: plane t = a + b.u fitted to the rim points."""
    A = np.column_stack([np.ones(len(t)), points_2d - centre_2d])
    sol, *_ = np.linalg.lstsq(A, t, rcond=None)
    return float(sol[0])


def wall_ends(mesh: trimesh.Trimesh, faces: np.ndarray, axis: np.ndarray) -> list[dict]:
    """Step 4: the two ends of a wall patch, each {"dir": outward unit direction (3,),
    "open": bool, "verts": rim vertex indices}. Rim edges are the patch's border edges; an edge
    belongs to the end nearer to it along the axis."""
    in_wall = np.zeros(len(mesh.faces), bool)
    in_wall[faces] = True
    adj = mesh.face_adjacency
    border = in_wall[adj[:, 0]] != in_wall[adj[:, 1]]
    pairs, edges = adj[border], mesh.face_adjacency_edges[border]
    v = mesh.vertices
    rim = ~_axial(v, edges, axis)  # a key slot's sides run along the axis: not an end
    pairs, edges = pairs[rim], edges[rim]
    outside = np.where(in_wall[pairs[:, 0]], pairs[:, 1], pairs[:, 0])
    t_edge = 0.5 * (v[edges[:, 0]] + v[edges[:, 1]]) @ axis
    t_wall = v[np.unique(mesh.faces[faces])] @ axis
    high = t_edge > 0.5 * (t_wall.min() + t_wall.max())
    lengths = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    ends = []
    for sel, d in ((high, axis), (~high, -axis)):
        if not sel.any():
            return []
        agree = mesh.face_normals[outside[sel]] @ d
        ends.append({"dir": d, "open": float(np.average(agree, weights=lengths[sel])) > 0.0,
                     "verts": np.unique(edges[sel])})
    return ends


def _axial(v: np.ndarray, edges: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Which ``edges`` (n, 2) run along ``axis`` (within acos(AXIAL_COS))."""
    e = v[edges[:, 1]] - v[edges[:, 0]]
    return np.abs(e @ axis) > AXIAL_COS * np.linalg.norm(e, axis=1)


def key_slot(mesh: trimesh.Trimesh, faces: np.ndarray, T_part_cyl: np.ndarray, centre_2d: np.ndarray,
             r: float) -> tuple[np.ndarray, tuple[float, float]] | None:
    """Step 6: (the key's direction (3,), part frame, (width, depth beyond the radius)) of a bore
    wall ``faces`` (axis: T_part_cyl's z, centre_2d and radius r in its xy), or None."""
    in_wall = np.zeros(len(mesh.faces), bool)
    in_wall[faces] = True
    adj = mesh.face_adjacency
    border = in_wall[adj[:, 0]] != in_wall[adj[:, 1]]
    pairs, edges = adj[border], mesh.face_adjacency_edges[border]
    axial = _axial(mesh.vertices, edges, T_part_cyl[:3, 2])
    if axial.sum() < 2:
        return None
    side = np.unique(np.where(in_wall[pairs[axial, 0]], pairs[axial, 1], pairs[axial, 0]))  # the slot's walls
    T_cyl_part = spatial.invert(T_part_cyl)
    q = spatial.apply(T_cyl_part, mesh.vertices[np.unique(edges[axial])])[:, :2] - centre_2d
    n_side = spatial.rotate(T_cyl_part, mesh.face_normals[side])[:, :2]
    w = spatial.apply(T_cyl_part, mesh.vertices[np.unique(mesh.faces[side])])[:, :2] - centre_2d
    slot = slot_geometry(q, n_side, w, r, 1e-4)
    if slot is None:
        return None
    x, width, depth = slot
    return spatial.rotate(T_part_cyl, np.array([x[0], x[1], 0.0])), (width, depth)


def slot_geometry(radial: np.ndarray, normals: np.ndarray, wall: np.ndarray, r: float,
                  min_depth: float) -> tuple[np.ndarray, float, float] | None:
    """Step 6's geometry in the plane across a bore's axis (2D, the bore's centre at the origin;
    the mesh's and the B-rep's, cad/step.py): ``radial`` (n, 2) points on the slot's side edges,
    ``normals`` (m, 2) its walls' normals, ``wall`` (k, 2) the walls' vertices. (the key's
    direction (2,), width, depth beyond ``r``), or None when they make no slot: a wall on each
    side of the direction, both facing across it, narrower than the bore, reaching more than
    ``min_depth`` and at most a radius beyond it."""
    x = (radial / np.linalg.norm(radial, axis=1, keepdims=True)).mean(axis=0)
    if np.linalg.norm(x) < 0.5:  # the sides do not bound one gap
        return None
    x /= np.linalg.norm(x)
    y = np.array([-x[1], x[0]])  # axis × x
    across = radial @ y
    if not ((across > 0).any() and (across < 0).any()) or np.abs(normals @ y).min() < AXIAL_COS:
        return None  # a wall on each side, both facing across the slot
    width = float(np.abs(across).mean() * 2.0)
    depth = float((wall @ x).max() - r)
    if not (0.0 < width < 2.0 * r and min_depth < depth <= r):
        return None
    return x, width, depth


def detect_holes(mesh: trimesh.Trimesh, approach=(0.0, 0.0, 1.0), min_diameter: float = 0.002,
                 max_diameter: float = 0.05, crease_angle: float = np.radians(40.0),
                 max_fit_rms: float = 0.02) -> list[Hole]:
    """Cylindrical holes of a mesh (metres, part frame), and square/rectangular ones
    (``detect_prism``), named ``hole1..N`` by centre x, then y.

    approach: (3,) side the part is worked from (picks the entry of a through hole).
    min_diameter, max_diameter: metres; walls outside this range are ignored.
    crease_angle: rad; edges sharper than this end a smooth patch (step 1).
    max_fit_rms: circle-fit residual allowed, as a fraction of the radius (step 2).
    Returns [] when the mesh has no hole; see the module docstring for the method and accuracy."""
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise WorkpieceError("detect_holes needs a non-empty trimesh.Trimesh; load the mesh first")
    approach = np.asarray(approach, float)
    if approach.shape != (3,) or not np.isfinite(approach).all() or np.linalg.norm(approach) < 1e-9:
        raise WorkpieceError(f"detect_holes: approach {approach.tolist()} must be a non-zero 3-vector")
    approach = approach / np.linalg.norm(approach)
    found = []
    for faces in smooth_patches(mesh, crease_angle):
        holes = _hole_from_patch(mesh, faces, approach, max_fit_rms)
        if holes is not None and min_diameter <= holes[2] <= max_diameter:
            found.append(holes)
    from peghole.cad.detect_prism import detect_prismatic_holes

    # square and rectangular holes: four planar walls facing each other (cad/detect_prism.py)
    prisms = detect_prismatic_holes(mesh, approach, min_diameter, max_diameter)
    both = [(h[0], ("round", h)) for h in found] + [(p[0], ("prism", p)) for p in prisms]
    both.sort(key=lambda e: (round(float(e[0][0]), 6), round(float(e[0][1]), 6)))
    out = []
    for i, (_, (kind, h)) in enumerate(both):
        if kind == "round":
            c, a, d, depth, through, key = h
            slot = {} if key is None else {"x_axis": key[0], "key": key[1]}
            out.append(Hole(f"hole{i + 1}", c, a, d, depth, through=through, **slot))
        else:
            c, a, size, depth, through, x = h
            out.append(Hole.prismatic(f"hole{i + 1}", c, a, size, depth, x_axis=x, through=through))
    return out


def _hole_from_patch(mesh: trimesh.Trimesh, faces: np.ndarray, approach: np.ndarray,
                     max_fit_rms: float) -> tuple | None:
    """Steps 2-6 for one patch: (centre (3,), axis (3,), diameter, depth, through, key) or None if
    no hole; through: both ends of the wall are open; key: ``key_slot``'s or None."""
    normals, areas = mesh.face_normals[faces], mesh.area_faces[faces]
    if areas.sum() <= 0:
        return None
    axis, ev = fit_axis(normals, areas)
    if ev[0] > 1e-3 or ev[1] < 0.3:  # normals not coplanar, or not spread around the axis
        return None
    T_part_cyl = spatial.frame_from_axis(axis)
    verts = np.unique(mesh.faces[faces])
    p_cyl = spatial.apply(spatial.invert(T_part_cyl), mesh.vertices[verts])
    centre_2d, r, rms = fit_circle(p_cyl[:, :2])
    if r <= 0 or rms > max_fit_rms * r:
        return None
    # Step 3: inner wall: normals point towards the axis; the wall goes all the way round.
    c_cyl = spatial.apply(spatial.invert(T_part_cyl), mesh.triangles_center[faces])
    radial = c_cyl[:, :2] - centre_2d
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    n_cyl = spatial.rotate(spatial.invert(T_part_cyl), normals)[:, :2]
    if np.average((n_cyl * radial).sum(axis=1), weights=areas) > -0.9:
        return None
    if max_angular_gap(np.arctan2(radial[:, 1], radial[:, 0])) > MAX_COVERAGE_GAP:
        return None
    ends = wall_ends(mesh, faces, axis)
    open_ends = [e for e in ends if e["open"]]
    if not open_ends:
        return None
    entry = max(open_ends, key=lambda e: float(e["dir"] @ approach))
    other = ends[1] if entry is ends[0] else ends[0]
    # Step 5: centre on the axis at the entry rim; depth between the rims at the axis.
    heights = []
    for e in (entry, other):
        q = spatial.apply(spatial.invert(T_part_cyl), mesh.vertices[e["verts"]])
        heights.append(rim_height(q[:, :2], q[:, 2], centre_2d))
    centre = spatial.apply(T_part_cyl, np.array([[*centre_2d, heights[0]]]))[0]
    depth = abs(heights[0] - heights[1])
    if depth <= 0:
        return None
    return centre, entry["dir"].copy(), 2.0 * r, depth, bool(other["open"]), key_slot(mesh, faces, T_part_cyl,
                                                                                      centre_2d, r)
