"""The workcell's MjSpec: the FR3 of franky-sim on a table, holding a peg, in front of a part.

Built once per trial from a ``SceneSpec`` (pure data, SI units) and compiled by the workcell.

* The arm is franky-sim's ``fr3.xml`` with its finger joints removed (the fingers are fixed at
  the grasp width: the peg is held rigidly) and its actuators replaced by the real FR3's low
  level, a 1 kHz joint impedance that tracks a joint position and velocity command,
  ``τ = K (q_d − q) + D (q̇_d − q̇) + g(q)``: one position (K) and one velocity (D) actuator per
  joint, both integrated implicitly, and MuJoCo's gravity compensation routed through the
  actuators (the robot compensates gravity, and its torque limits clip the sum).
* Sites: ``flange`` (Franka's F frame), ``peg_tip`` (the peg's true tip frame, z out of the
  tip), ``camera`` (the eye-in-hand mount).
* The part: a heightfield of its top surface as it lies (its rest frame: z up, ``rest_frame``), with a pocket under each
  hole module, and one hole module per hole at the hole's *true* pose (``modules.py``).
* Contact options of DESIGN.md: 1 ms step, Newton, ``ccd_tolerance`` 1e-10, stiff
  solref/solimp, margin = gap = 0.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from peghole import spatial
from peghole.cad.workpiece import Hole, Workpiece
from peghole.errors import ConfigError
from peghole.robots.fr3 import T_FLANGE_HAND_TCP, load_fr3_mjcf
from peghole.sim.modules import (PEG_BIT, ROBOT_BIT, SURFACE_BIT, WORK_BIT, ContactMaterial, HoleModuleGeometry, PegGeometry,
                                 add_hole_module, add_peg, quat_wxyz)

ARM_BODIES = ("fr3_link1", "fr3_link2", "fr3_link3", "fr3_link4", "fr3_link5", "fr3_link6", "fr3_link7", "hand",
              "left_finger", "right_finger")
#: T_hand_flange: the hand body of the MJCF sits at the flange, rotated −45° about its z.
T_FLANGE_HAND = spatial.transform_from(T_FLANGE_HAND_TCP[:3, :3])


@dataclass
class SceneSpec:
    """Everything the scene depends on (metres, radians, base frame = MuJoCo world)."""

    workpiece: Workpiece
    T_base_part: np.ndarray
    peg: PegGeometry
    T_flange_peg: np.ndarray  # the true peg tip frame in the flange frame (grasp error included)
    joint_stiffness: np.ndarray  # (7,) N·m/rad
    joint_damping: np.ndarray  # (7,) N·m·s/rad
    material: ContactMaterial = field(default_factory=ContactMaterial)
    n_segments: int = 32
    finger_opening: float = 0.005  # each finger's opening, m
    T_flange_camera: np.ndarray = field(default_factory=lambda: spatial.transform_from(
        spatial.rotvec_to_matrix([0.0, 0.0, -np.pi / 4]), [0.05, -0.05, 0.03]))
    table_z: float = 0.0
    hfield_cell: float = 0.002
    dt: float = 1e-3
    friction_residual: float = 1.0  # joint frictionloss kept (the rest the robot compensates)
    visual: bool = False  # the arm's visual meshes (rendering only; compiling them takes ~1-2 s)
    # other objects on the table (the plug cell's distractors, issue #22): (name, trimesh mesh,
    # T_base_mesh) each, static; MuJoCo collides their convex hulls with the hand, fingers and peg
    obstacles: tuple = ()


def module_geometry(hole: Hole, spec: SceneSpec) -> HoleModuleGeometry:
    """The hole's module: its whole depth (a through hole's far face is open, a blind hole has
    its floor), so the peg goes exactly as deep as the part lets it."""
    half = None if hole.size is None else (0.5 * hole.size[0], 0.5 * hole.size[1])
    return HoleModuleGeometry(radius=0.5 * hole.diameter, depth=hole.depth, n_segments=spec.n_segments,
                              floor=not hole.through, half_size=half, key=hole.key)


_HEIGHT_CACHE: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def top_surface(workpiece: Workpiece, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Height map of the part's top surface in its own frame: (xs (ncol,), ys (nrow,),
    heights (nrow, ncol)), metres; cells the part does not cover get the part's lowest z.
    Cached per mesh and cell size within the process (``_height_map``; at most 16 maps)."""
    mesh = workpiece.mesh
    key = hashlib.sha1(np.asarray(mesh.vertices).tobytes() + np.asarray(mesh.faces).tobytes()
                       + np.float64(cell).tobytes()).hexdigest()
    if key not in _HEIGHT_CACHE:
        if len(_HEIGHT_CACHE) >= 16:  # a campaign fabricates a new part every trial: bounded, not a leak
            _HEIGHT_CACHE.clear()
        _HEIGHT_CACHE[key] = _height_map(mesh, cell)
    xs, ys, H = _HEIGHT_CACHE[key]
    return xs, ys, H.copy()


def _height_map(mesh, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertical rays down onto the (trimesh) mesh on a grid of ``cell``, trimesh's answer bit for
    bit in ~0.1 s instead of its ~1.7-3.5 s rtree search: Open3D's RaycastingScene (float32)
    finds the first triangle under each cell; the height is taken on that triangle by trimesh's
    own plane-line formula and kept where trimesh's barycentric test accepts the triangle. A ray
    along an edge or through a vertex, where Open3D took a neighbour that trimesh rejects, takes
    the nearest accepted triangle among those sharing a vertex with it; a ray exactly on the
    part's outline (a float32 miss, a trimesh hit) is cast again a micrometre inwards; any ray
    still unresolved goes to trimesh's own ray cast."""
    import open3d as o3d
    from trimesh import intersections
    from trimesh import triangles as triangles_mod
    from trimesh.constants import tol

    V, F, N = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces), np.asarray(mesh.face_normals)
    lo, hi = np.asarray(mesh.bounds, np.float64)
    xs = np.arange(lo[0] - cell, hi[0] + 1.5 * cell, cell)
    ys = np.arange(lo[1] - cell, hi[1] + 1.5 * cell, cell)
    X, Y = np.meshgrid(xs, ys)
    c = 0.5 * (lo + hi)  # float32 rays about the centre: the least rounding
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((V - c).astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    xy = np.column_stack([X.ravel(), Y.ravel()])
    z0 = hi[2] + 0.01
    down = np.array([0.0, 0.0, -1.0])

    def first_triangle(pts: np.ndarray) -> np.ndarray:
        rays = np.column_stack([pts - c[:2], np.full(len(pts), z0 - c[2]), np.zeros((len(pts), 2)),
                                -np.ones(len(pts))]).astype(np.float32)
        ids = scene.cast_rays(o3d.core.Tensor(rays))["primitive_ids"].numpy().astype(np.int64)
        return np.where(ids == scene.INVALID_ID, -1, ids)

    def heights(rays: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """trimesh's location z of each ray on each face, NaN where its test rejects the face."""
        z = np.full(len(rays), np.nan)
        loc, valid = intersections.planes_lines(plane_origins=V[F[faces, 0]], plane_normals=N[faces],
                                                line_origins=np.column_stack([xy[rays], np.full(len(rays), z0)]),
                                                line_directions=np.tile(down, (len(rays), 1)))
        if valid.any():
            bary = triangles_mod.points_to_barycentric(V[F[faces[valid]]], loc)
            ok = (bary > -tol.zero).all(axis=1) & (bary < 1 + tol.zero).all(axis=1)
            z[np.flatnonzero(valid)[ok]] = loc[ok, 2]
        return z

    tri = first_triangle(xy)
    miss = np.flatnonzero(tri < 0)
    if len(miss):
        tri[miss] = first_triangle(xy[miss] + 1e-6 * np.sign(c[:2] - xy[miss]))
    H = np.full(X.size, lo[2])
    hit = np.flatnonzero(tri >= 0)
    z = heights(hit, tri[hit])
    bad = hit[np.isnan(z)]
    H[hit[~np.isnan(z)]] = z[~np.isnan(z)]
    if len(bad):  # the faces around Open3D's pick; trimesh keeps the nearest hit (the highest z)
        vf = mesh.vertex_faces[F[tri[bad]]].reshape(len(bad), -1)  # (n, 3 * max degree), -1 padded
        rays, faces = np.repeat(bad, vf.shape[1]), vf.ravel()
        keep = faces >= 0
        zc = np.full(len(faces), np.nan)
        zc[keep] = heights(rays[keep], faces[keep])
        zc = zc.reshape(len(bad), -1)
        found = ~np.isnan(zc).all(axis=1)
        H[bad[found]] = np.nanmax(zc[found], axis=1)
        bad = bad[~found]
    if len(bad):  # anything else: trimesh itself
        loc, idx, _ = mesh.ray.intersects_location(np.column_stack([xy[bad], np.full(len(bad), z0)]),
                                                   np.tile(down, (len(bad), 1)), multiple_hits=False)
        H[bad[idx]] = loc[:, 2]
    return xs, ys, H.reshape(X.shape)


def _pocket(xs, ys, H, workpiece: Workpiece, spec: SceneSpec) -> np.ndarray:
    """Lower the height map under each hole module to below the module's deepest point, so the
    module is the only surface near the hole (part frame): within ``footprint_radius`` less two
    cell diagonals of the axis (seen from above), so the map's slope down into the pocket lies
    under the module's surface and leaves no trench around it, and is still 6 mm wider than the
    bore (the map's blurred rim is gone)."""
    X, Y = np.meshgrid(xs, ys)
    for hole in workpiece.holes:
        if hole.axis[2] < 0.0:  # it opens towards the table: the top stays whole above it
            continue
        geo = module_geometry(hole, spec)
        T = hole.frame()
        corners = []
        for half, centre, R in geo.boxes():
            signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
            corners.append(spatial.apply(T, (signs * half) @ R.T + centre))
        corners = np.vstack(corners)
        c = hole.center
        margin = 2 * np.sqrt(2.0) * spec.hfield_cell
        rect = geo.footprint_half_size()
        if rect is None:
            reach = (geo.footprint_radius - margin) * abs(float(hole.axis[2]))
            inside = np.hypot(X - c[0], Y - c[1]) <= reach
        else:  # a rectangular module: the rectangle it covers (seen from above, in its own x, y)
            d = np.stack([X - c[0], Y - c[1]], axis=-1)
            u, v = d @ T[:2, 0], d @ T[:2, 1]
            inside = ((np.abs(u) <= (rect[0] - margin) * np.linalg.norm(T[:2, 0]) ** 2)
                      & (np.abs(v) <= (rect[1] - margin) * np.linalg.norm(T[:2, 1]) ** 2))
        H[inside] = np.minimum(H[inside], corners[:, 2].min() - 0.002)
    return H


def rest_frame(T_base_part: np.ndarray) -> np.ndarray:
    """T_rest_part: the rotation taking the part frame to the frame it lies in on the table (z up,
    the smallest turn from the part's own z; identity for a part upright in its CAD frame), so that
    T_base_part = T_base_rest · T_rest_part with T_base_rest a yaw about the table normal."""
    from peghole.cad.resting import rest_rotation

    return spatial.transform_from(rest_rotation(T_base_part[:3, :3].T @ np.array([0.0, 0.0, -1.0])))


def _rested(workpiece: Workpiece, T_rest_part: np.ndarray) -> Workpiece:
    """The part's mesh and holes in its rest frame (the heightfield is of its top as it lies)."""
    from dataclasses import replace

    mesh = workpiece.mesh.copy()
    mesh.apply_transform(T_rest_part)
    return replace(workpiece, mesh=mesh, holes=[h.transformed(T_rest_part) for h in workpiece.holes])


def _set_arm(spec_mj, scene: SceneSpec) -> None:
    """Fingers fixed at the grasp, joint impedance actuators, gravity compensation."""
    import mujoco

    if not scene.visual:
        for g in list(spec_mj.geoms):
            if g.group == 2 and not (g.contype or g.conaffinity):
                spec_mj.delete(g)
        used = {g.meshname for g in spec_mj.geoms}
        for mesh in list(spec_mj.meshes):
            if mesh.name not in used:
                spec_mj.delete(mesh)
    for e in list(spec_mj.equalities):
        spec_mj.delete(e)
    for t in list(spec_mj.tendons):
        spec_mj.delete(t)
    for k in list(spec_mj.keys):
        spec_mj.delete(k)
    for a in list(spec_mj.actuators):
        spec_mj.delete(a)
    for j in list(spec_mj.joints):
        if "finger" in j.name:
            spec_mj.delete(j)
    if not 0.0 <= scene.finger_opening <= 0.04:
        raise ConfigError(f"finger_opening={scene.finger_opening} m is outside [0, 0.04] (each finger, metres)")
    spec_mj.body("left_finger").pos = [0.0, scene.finger_opening, 0.0584]
    spec_mj.body("right_finger").pos = [0.0, -scene.finger_opening, 0.0584]
    for name in ARM_BODIES:
        spec_mj.body(name).gravcomp = 1.0
    K = np.asarray(scene.joint_stiffness, float)
    D = np.asarray(scene.joint_damping, float)
    if K.shape != (7,) or D.shape != (7,) or np.any(K <= 0) or np.any(D < 0):
        raise ConfigError("joint_stiffness and joint_damping must be 7 positive numbers (N·m/rad, N·m·s/rad)")
    for i in range(7):
        j = spec_mj.joint(f"fr3_joint{i + 1}")
        j.actgravcomp = True
        j.frictionloss = j.frictionloss * scene.friction_residual
        lim = j.actfrcrange
        for kind, gain in (("position", K[i]), ("velocity", D[i])):
            a = spec_mj.add_actuator()
            a.name = f"{kind}{i + 1}"
            a.target = j.name
            a.trntype = mujoco.mjtTrn.mjTRN_JOINT
            if kind == "position":
                a.set_to_position(kp=float(gain), kv=0.0)
            else:
                a.set_to_velocity(kv=float(gain))
            a.ctrllimited = 0
            a.forcelimited = 1
            a.forcerange = list(lim)
    for g in spec_mj.geoms:  # arm links: no self-collision; hand and fingers may touch the part
        if g.contype or g.conaffinity:
            body = g.parent.name
            if body in ("hand", "left_finger", "right_finger"):
                g.contype, g.conaffinity = ROBOT_BIT, WORK_BIT
            else:
                g.contype, g.conaffinity = 0, 0


def build_spec(scene: SceneSpec):
    """The MjSpec of the workcell (uncompiled)."""
    import mujoco

    spec = load_fr3_mjcf()
    spec.option.timestep = scene.dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.ccd_tolerance = 1e-10
    _set_arm(spec, scene)

    link7, hand = spec.body("fr3_link7"), spec.body("hand")
    site = link7.add_site()
    site.name, site.pos = "flange", [0.0, 0.0, 0.107]
    T_hand_peg = spatial.invert(T_FLANGE_HAND) @ scene.T_flange_peg
    peg_body = hand.add_body()
    peg_body.name = "peg"
    peg_body.gravcomp = 1.0
    add_peg(spec, peg_body, scene.peg, scene.material, T_hand_peg)
    tip = peg_body.add_site()
    tip.name, tip.pos, tip.quat = "peg_tip", T_hand_peg[:3, 3], quat_wxyz(T_hand_peg[:3, :3])
    T_hand_cam = spatial.invert(T_FLANGE_HAND) @ scene.T_flange_camera
    cam = hand.add_site()
    cam.name, cam.pos, cam.quat = "camera", T_hand_cam[:3, 3], quat_wxyz(T_hand_cam[:3, :3])

    world = spec.worldbody
    table = world.add_geom()
    table.name, table.type = "table", mujoco.mjtGeom.mjGEOM_BOX
    table.size, table.pos = [0.6, 0.6, 0.02], [0.5, 0.0, scene.table_z - 0.02]
    table.contype, table.conaffinity = WORK_BIT, ROBOT_BIT
    table.rgba = (0.45, 0.35, 0.25, 1.0)

    # the rest of the part: its top surface as a heightfield, pocketed under the modules. The
    # map is of the part as it lies (its rest frame: z up), the body at T_base_rest.
    T_rest_part = rest_frame(scene.T_base_part)
    wp = scene.workpiece if np.array_equal(T_rest_part, np.eye(4)) else _rested(scene.workpiece, T_rest_part)
    T_base_body = scene.T_base_part @ spatial.invert(T_rest_part)
    xs, ys, H = top_surface(wp, scene.hfield_cell)
    H = _pocket(xs, ys, H, wp, scene)
    z0, z1 = float(H.min()), float(H.max())
    hf = spec.add_hfield()
    hf.name = "part_surface"
    hf.nrow, hf.ncol = H.shape
    base = 0.005
    hf.size = [0.5 * (xs[-1] - xs[0]), 0.5 * (ys[-1] - ys[0]), max(z1 - z0, 1e-4), base]
    hf.userdata = ((H - z0) / max(z1 - z0, 1e-4)).ravel().tolist()
    part = world.add_body()
    part.name = "part"
    part.pos = T_base_body[:3, 3]
    part.quat = quat_wxyz(T_base_body[:3, :3])
    g = part.add_geom()
    g.name, g.type, g.hfieldname = "part_surface", mujoco.mjtGeom.mjGEOM_HFIELD, hf.name
    g.pos = [0.5 * (xs[0] + xs[-1]), 0.5 * (ys[0] + ys[-1]), z0]
    g.contype, g.conaffinity = SURFACE_BIT, PEG_BIT
    g.rgba = (0.25, 0.25, 0.3, 1.0)
    scene.material.apply(g)
    for hole_cad, hole in zip(scene.workpiece.holes, wp.holes):
        T_part_hole = T_rest_part @ hole_cad.frame()  # the CAD's hole frame, as the part lies
        b = part.add_body()
        b.name = f"hole_{hole.name}"
        b.pos, b.quat = T_part_hole[:3, 3], quat_wxyz(T_part_hole[:3, :3])
        add_hole_module(b, module_geometry(hole, scene), scene.material, b.name)
    for k, (name, mesh, T) in enumerate(scene.obstacles):  # distractors: static convex hulls on the table
        m = spec.add_mesh()
        m.name = f"obstacle{k}_mesh"
        m.uservert = np.asarray(mesh.vertices, np.float64).ravel()
        m.userface = np.asarray(mesh.faces, np.int32).ravel()
        b = world.add_body()
        b.name = f"obstacle{k}_{name}"
        b.pos, b.quat = np.asarray(T)[:3, 3], quat_wxyz(np.asarray(T)[:3, :3])
        g = b.add_geom()
        g.name, g.type, g.meshname = f"obstacle{k}", mujoco.mjtGeom.mjGEOM_MESH, m.name
        g.contype, g.conaffinity = WORK_BIT, ROBOT_BIT
        g.rgba = (0.6, 0.5, 0.3, 1.0)
        scene.material.apply(g)
    return spec
