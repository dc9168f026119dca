"""Register the reconstruction to the CAD and transfer the holes (seed 000 Algorithm 1).

FPFH features on both clouds, RANSAC on feature matches at a coarse voxel (lines 1-11), the
result verified (inlier share, distance from the nominal pose) and retried with another seed
when it fails, ICP refinement (line 12), and the holes mapped into the base frame (lines 13-16).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from peghole import spatial
from peghole.cad.resting import rest_normal
from peghole.cad.workpiece import Hole, Workpiece
from peghole.config import LocalizeConfig
from peghole.errors import RegistrationError
from peghole.perception.registration import (estimate_normals, fpfh_features, icp_point_to_plane_o3d,
                                             ransac_on_features, surface_noise)


@dataclass
class Registration:
    T_base_part: np.ndarray
    fitness: float  # share of scene points within the finest ICP distance of the model
    rmse: float  # inlier RMS (m)
    attempts: int  # candidates tried
    global_fitness: float
    method: str = ""  # which candidate won
    scene_noise: float = 0.0  # local surface noise of the scan (m)
    # prior-free search (placement_prior 'none'); with the nominal prior these keep their defaults
    pose_found: bool = True
    ambiguous: bool = False  # a distinct pose scores within min_margin of the winner
    margin: float = float("inf")  # score of the winner minus that of the best distinct pose
    coverage: float = float("nan")  # share of the model's visible side with scan points on it
    free_space: float = float("nan")  # share of the scan the model would hide
    competitors: list[dict] = field(default_factory=list)  # distinct poses within min_margin, best first
    face: str = "nominal"  # the resting face of the winner (prior-free search over several faces)


def model_cloud(workpiece: Workpiece, spacing: float, max_angle_deg: float = 45.0, up: np.ndarray | None = None):
    """The CAD's visible side as a point cloud with normals (part frame): orthographic rays from
    directions within ``max_angle_deg`` of the side that faces up as the part lies (``up``, part
    frame; default: opposite its own resting face, peghole.cad.resting — the approach side for a
    part on the face opposite it), on a grid of the given spacing. Sampling only what a camera
    can see keeps FPFH of model and scene alike."""
    import open3d as o3d

    mesh = workpiece.mesh
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    a = -rest_normal(workpiece) if up is None else np.asarray(up, float) / np.linalg.norm(up)
    dirs = [a]
    t = np.radians(max_angle_deg)
    for phi in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        T = spatial.frame_from_axis(a)
        dirs.append(spatial.rotate(T, np.array([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)])))
    center = mesh.bounds.mean(0)
    radius = 0.5 * np.linalg.norm(mesh.extents) + 0.01
    g = np.arange(-radius, radius, spacing)
    U, V = np.meshgrid(g, g)
    pts, nrm = [], []
    for d in dirs:
        F = spatial.frame_from_axis(d, center)
        origins = spatial.apply(F, np.column_stack([U.ravel(), V.ravel(), np.full(U.size, radius)]))
        rays = np.hstack([origins, np.tile(-d, (len(origins), 1))]).astype(np.float32)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy()
        hit = np.isfinite(t_hit)
        pts.append(origins[hit] - np.outer(t_hit[hit], d))
        n = ans["primitive_normals"].numpy()[hit].astype(np.float64)
        n *= np.sign(n @ d)[:, None] + (n @ d == 0)[:, None]  # towards the viewer
        nrm.append(n)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack(pts)))
    pcd.normals = o3d.utility.Vector3dVector(np.vstack(nrm))
    pcd = pcd.voxel_down_sample(spacing)
    pcd.normalize_normals()
    return pcd


_MODEL_CACHE: dict[tuple, object] = {}


def cached_model_cloud(workpiece: Workpiece, spacing: float, up: np.ndarray | None = None):
    """``model_cloud`` memoised on the mesh's content and the side up, so repeated scans of a
    part pay once."""
    mesh = workpiece.mesh
    up = -rest_normal(workpiece) if up is None else np.asarray(up, float) / np.linalg.norm(up)
    up = np.round(up, 9)  # the key and the cloud from the same vector, whatever the caller's last bits
    key = (hashlib.sha1(np.ascontiguousarray(mesh.vertices).tobytes() + np.ascontiguousarray(mesh.faces).tobytes()).hexdigest(),
           tuple(up), spacing)
    if key not in _MODEL_CACHE:
        if len(_MODEL_CACHE) > 16:
            _MODEL_CACHE.clear()
        _MODEL_CACHE[key] = model_cloud(workpiece, spacing, up=up)
    return _MODEL_CACHE[key]


def _voxel_normals(pcd, voxel_m: float, viewpoint: np.ndarray | None = None):
    """``registration.voxel_fpfh`` without the features: the cloud on the voxel grid, normals
    estimated (radius 2.5 voxels, 30 neighbours) towards ``viewpoint`` or, without one, the
    cloud's own averaged and renormalised. FPFH is computed only where RANSAC runs."""
    down = pcd.voxel_down_sample(voxel_m)
    if viewpoint is not None:
        estimate_normals(down, 2.5 * voxel_m, 30, viewpoint)
    else:
        down.normalize_normals()
    return down


_MODEL_DOWN: dict[tuple[int, float], tuple[object, object, dict]] = {}


def _model_down(model_part, voxel_m: float):
    """The model cloud on the coarse voxel grid, once per model cloud (``cached_model_cloud``
    returns the same object per part): (down, {radius: FPFH}) filled as needed. The entry keeps
    the model cloud alive, so its id is not reused while cached."""
    key = (id(model_part), voxel_m)
    hit = _MODEL_DOWN.get(key)
    if hit is None or hit[0] is not model_part:
        if len(_MODEL_DOWN) > 8:
            _MODEL_DOWN.clear()
        hit = _MODEL_DOWN[key] = (model_part, _voxel_normals(model_part, voxel_m), {})
    return hit[1], hit[2]


def _model_thinned(model_part, voxel_m: float):
    """The model cloud on a ``voxel_m`` grid with its own (CAD) normals averaged per cell and
    renormalized, once per model cloud (``_model_down``'s grid); ``voxel_m`` 0: the model itself."""
    return model_part if voxel_m <= 0 else _model_down(model_part, voxel_m)[0]


def plausible(T_base_part: np.ndarray, T_base_nominal: np.ndarray, cfg: LocalizeConfig) -> tuple[bool, str]:
    """Is the pose one a person could have dropped the part in? (offset and tilt bounds)."""
    dxy = np.abs(T_base_part[:2, 3] - T_base_nominal[:2, 3]).max()
    ang = np.degrees(spatial.rotation_angle(T_base_nominal[:3, :3].T @ T_base_part[:3, :3]))
    ok = dxy <= cfg.max_offset_m + cfg.pose_margin_m and ang <= cfg.max_tilt_deg + cfg.pose_margin_deg
    return ok, f"offset {dxy * 1e3:.0f} mm, rotation {ang:.1f} deg from nominal"


def _yaw_hypotheses(src, dst, R_base_rest: np.ndarray, yaws_rad: np.ndarray) -> list[np.ndarray]:
    """T_part_base guesses: the part at rest orientation ``R_base_rest`` turned about the table
    normal by each yaw, its model centroid on the scene's."""
    c_src = np.asarray(src.points).mean(0)
    c_dst = np.asarray(dst.points).mean(0)
    out = []
    for yaw in yaws_rad:
        R = spatial.rotvec_to_matrix([0.0, 0.0, yaw]) @ R_base_rest
        out.append(spatial.invert(spatial.transform_from(R, c_src - R @ c_dst)))
    return out


def _prior_hypotheses(src, dst, T_base_nominal: np.ndarray, cfg: LocalizeConfig) -> list[np.ndarray]:
    """T_part_base guesses from what the cell knows: the part lies near its nominal pose, turned
    about the table normal by at most max_tilt. Centroids aligned, yaw on a grid."""
    lim = cfg.max_tilt_deg + cfg.pose_margin_deg
    return _yaw_hypotheses(src, dst, T_base_nominal[:3, :3], np.radians(np.arange(-lim, lim + 1e-9, cfg.yaw_step_deg)))


def _close(T_a: np.ndarray, T_b: np.ndarray, dist: float = 0.004, angle_deg: float = 1.0) -> bool:
    dt, dr = spatial.pose_error(T_a, T_b)
    return dt < dist and np.degrees(dr) < angle_deg


def register_to_cad(scene_base, model_part, T_base_nominal: np.ndarray, cfg: LocalizeConfig, seed: int,
                    viewpoint_base: np.ndarray | None = None) -> Registration:
    """T_base_part from the merged scene cloud (base frame) and the model cloud (part frame).

    Candidates: the nominal-pose hypotheses (unless ``global_method`` is ``ransac``) and RANSAC
    on FPFH matches (the seed's method; ``retries`` seeds) - in ``auto`` mode only when no
    hypothesis reaches ``skip_ransac_fitness`` after its coarse ICP. A smooth, nearly symmetric
    part defeats FPFH: on the panel RANSAC alone found the right basin in 1 of 10 scans, the
    hypotheses in 10 of 10 (docs/architecture.md). Each candidate is refined by a coarse ICP and
    checked for plausibility; the best one gets the fine ICP (line 12) and is accepted only if
    enough of the scene lies on the model.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(scene_base.points) < 100:
        raise RegistrationError(f"the reconstruction has only {len(scene_base.points)} points; "
                                "the part was not seen - check the scan plan and the nominal pose")
    v = cfg.global_voxel_m
    if viewpoint_base is None:
        viewpoint_base = np.asarray(scene_base.points).mean(0) + [0.0, 0.0, 1.0]
    # Algorithm 1 lines 1-3: the coarse voxel, the scene's normals towards the sensor (FPFH
    # below, only if RANSAC runs; the model's grid and features once per part)
    src = _voxel_normals(scene_base, v, viewpoint_base)
    dst, dst_features = _model_down(model_part, v)
    coarse: list[tuple[float, str, np.ndarray, float]] = []  # (score, name, T_part_base, fitness)
    reasons, tried = [], 0

    def consider(name: str, T: np.ndarray) -> None:
        nonlocal tried
        tried += 1
        ok, why = plausible(spatial.invert(T), T_base_nominal, cfg)
        if not ok:
            reasons.append(f"{name}: implausible ({why})")
            return
        r = icp_point_to_plane_o3d(src, dst, T, (3 * v, 1.5 * v), 30)
        ok, why = plausible(spatial.invert(r.transformation), T_base_nominal, cfg)
        if ok:
            coarse.append((r.fitness - r.inlier_rmse / v, name, np.asarray(r.transformation), float(r.fitness)))

    if cfg.global_method in ("auto", "prior"):
        for k, T in enumerate(_prior_hypotheses(src, dst, T_base_nominal, cfg)):
            consider(f"prior{k}", T)
    need_ransac = cfg.global_method == "ransac" or (
        cfg.global_method == "auto" and (not coarse or max(c[3] for c in coarse) < cfg.skip_ransac_fitness))
    if need_ransac:
        r_f = cfg.fpfh_radius_factor * v
        src_f = fpfh_features(src, r_f)
        if r_f not in dst_features:
            dst_features[r_f] = fpfh_features(dst, r_f)
        dst_f = dst_features[r_f]
        for k in range(cfg.retries):
            # Algorithm 1 lines 4-11: RANSAC on FPFH matches (T_part_base)
            g = ransac_on_features(src, dst, src_f, dst_f, 1.5 * v, cfg.ransac_iterations, cfg.ransac_confidence,
                                   mutual_filter=True, seed=seed * 7919 + k)
            consider(f"ransac{k}", np.asarray(g.transformation))
    if not coarse:
        raise RegistrationError("no plausible registration to the CAD: " + "; ".join(reasons[:6])
                                + ". Check the nominal pose, the workpiece and that the scan covers the part")
    # Line 12: fine ICP from the best distinct coarse results. On a smooth part a coarse ICP can
    # slide into a shifted basin whose coarse score is as good; at full resolution the edges,
    # holes and flange decide (fitness and RMS at the finest correspondence distance).
    finalists: list[tuple[float, str, object, float]] = []
    d = cfg.icp_max_corr_m[-1]

    scene_mid = scene_base.voxel_down_sample(cfg.finalist_voxel_m) if cfg.finalist_voxel_m > 0 else scene_base

    model_mid = _model_thinned(model_part, cfg.finalist_model_voxel_m)

    def refine(name: str, T: np.ndarray, fit: float) -> None:
        r = icp_point_to_plane_o3d(scene_mid, model_mid, T, cfg.icp_max_corr_m, cfg.icp_iterations)
        finalists.append((r.fitness - r.inlier_rmse / d, name, r, fit))

    starts: list[tuple[str, np.ndarray, float]] = []
    for score, name, T, fit in sorted(coarse, key=lambda c: -c[0]):
        if len(starts) == cfg.finalists:
            break
        if not any(_close(T, s[1]) for s in starts):
            starts.append((name, T, fit))
    for name, T, fit in starts:
        refine(name, T, fit)
    # Basin hopping around the winner: slid by +-slide_m along the part's x and y (a smooth
    # shell lets ICP settle a couple of centimetres off), re-refined (finalists and hops at ``finalist_voxel_m``, the winner at full resolution).
    _, name0, r0, fit0 = max(finalists, key=lambda f: f[0])
    for k, (dx, dy) in enumerate(((1, 0), (-1, 0), (0, 1), (0, -1))):
        slide = spatial.transform_from(p=[dx * cfg.slide_m, dy * cfg.slide_m, 0.0])
        refine(f"{name0}+hop{k}", slide @ np.asarray(r0.transformation), fit0)
    _, name, res, coarse_fit = max(finalists, key=lambda f: f[0])
    if scene_mid is not scene_base or model_mid is not model_part:  # the winner, refined at full resolution
        res = icp_point_to_plane_o3d(scene_base, model_part, res.transformation, cfg.icp_max_corr_m[-2:], cfg.icp_iterations)
    T_base_part = spatial.invert(res.transformation)
    ok, why = plausible(T_base_part, T_base_nominal, cfg)
    # Verify: the share of the scene within verify_distance of the model, and its RMS; both
    # bounds widen with the scan's own surface noise (measured on the scan, not against the CAD).
    sigma = surface_noise(scene_base)
    d_verify = max(cfg.verify_distance_m, cfg.verify_noise_factor * sigma)
    max_rmse = max(cfg.max_rmse_m, cfg.rmse_noise_factor * sigma)
    res = reg.evaluate_registration(scene_base, model_part, d_verify, res.transformation)
    if res.fitness < cfg.min_fitness or res.inlier_rmse > max_rmse or not ok:
        raise RegistrationError(f"registration to the CAD did not converge: best candidate {name} ends with "
                                f"fitness {res.fitness:.2f} within {d_verify * 1e3:.1f} mm (need {cfg.min_fitness}), "
                                f"rmse {res.inlier_rmse * 1e3:.2f} mm (max {max_rmse * 1e3:.1f}; scan noise "
                                f"{sigma * 1e3:.2f} mm), {why}. Check that the workpiece matches the scanned part")
    return Registration(T_base_part, float(res.fitness), float(res.inlier_rmse), tried, coarse_fit, name, float(sigma))


def transfer_holes(holes: list[Hole], T_base_part: np.ndarray) -> list[Hole]:
    """Algorithm 1 lines 13-16: hole centres and axes in the base frame."""
    return [h.transformed(T_base_part) for h in holes]

