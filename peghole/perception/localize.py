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
from peghole.cad.workpiece import Hole, Workpiece
from peghole.config import LocalizeConfig
from peghole.errors import RegistrationError
from peghole.perception.registration import (estimate_normals, fpfh_features, icp_point_to_plane_o3d,
                                             ransac_on_features, surface_noise, verify_along_rays, voxel_fpfh)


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


def model_cloud(workpiece: Workpiece, spacing: float, max_angle_deg: float = 45.0):
    """The CAD's visible side as a point cloud with normals (part frame): orthographic rays from
    directions within ``max_angle_deg`` of the approach side, on a grid of the given spacing.
    Sampling only what a camera can see keeps FPFH of model and scene alike."""
    import open3d as o3d

    mesh = workpiece.mesh
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    a = workpiece.approach / np.linalg.norm(workpiece.approach)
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


def cached_model_cloud(workpiece: Workpiece, spacing: float):
    """``model_cloud`` memoised on the mesh's content, so repeated scans of a part pay once."""
    mesh = workpiece.mesh
    key = (hashlib.sha1(np.ascontiguousarray(mesh.vertices).tobytes() + np.ascontiguousarray(mesh.faces).tobytes()).hexdigest(),
           tuple(np.round(workpiece.approach, 9)), spacing)
    if key not in _MODEL_CACHE:
        if len(_MODEL_CACHE) > 8:
            _MODEL_CACHE.clear()
        _MODEL_CACHE[key] = model_cloud(workpiece, spacing)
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

    def refine(name: str, T: np.ndarray, fit: float) -> None:
        r = icp_point_to_plane_o3d(scene_mid, model_part, T, cfg.icp_max_corr_m, cfg.icp_iterations)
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
    if scene_mid is not scene_base:  # the winner, refined on the full-resolution scene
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


def upright(T_base_part: np.ndarray, R_base_rest: np.ndarray, max_tilt_deg: float) -> tuple[bool, str]:
    """Does the part rest on its nominal face? The table normal seen from the part at rest
    (``R_base_rest``), mapped by the pose, within ``max_tilt_deg`` of the table normal (+z)."""
    up = R_base_rest.T @ np.array([0.0, 0.0, 1.0])
    tilt = np.degrees(spatial.angle_between(T_base_part[:3, :3] @ up, [0.0, 0.0, 1.0]))
    return tilt <= max_tilt_deg, f"tilted {tilt:.1f} deg off its resting face"


def _landmarks(workpiece: Workpiece) -> np.ndarray:
    """Points whose displacement tells two poses apart for the task: the hole centres, or the
    bounding-box corners of a part without holes (part frame)."""
    if workpiece.holes:
        return np.array([h.center for h in workpiece.holes])
    lo, hi = workpiece.mesh.bounds
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _raycast(workpiece: Workpiece):
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(np.asarray(workpiece.mesh.vertices, np.float32)),
                     o3d.core.Tensor(np.asarray(workpiece.mesh.faces, np.uint32)))
    return rs


def _part_sized_clusters(src, dst, v: float) -> list[np.ndarray]:
    """Index arrays of the scene's Euclidean clusters (2.5 voxels) whose horizontal extent could
    hold the model's visible side (0.3 to 1.5 times its diagonal); the whole scene when none does
    (the part may touch another object)."""
    from peghole.perception.scene_match import euclidean_clusters

    P, M = np.asarray(src.points), np.asarray(dst.points)
    size = float(np.linalg.norm(np.ptp(M, axis=0)[:2]))
    out = [idx for idx in euclidean_clusters(P, 2.5 * v, 10)
           if 0.3 * size <= float(np.linalg.norm(np.ptp(P[idx], axis=0)[:2])) <= 1.5 * size]
    return out or [np.arange(len(P))]


def register_anywhere(scene_base, model_part, workpiece: Workpiece, R_base_rest: np.ndarray, cfg: LocalizeConfig,
                      seed: int, viewpoint_base: np.ndarray) -> Registration:
    """T_base_part without a pose prior (issue #16): the part anywhere in the scene, at any yaw,
    resting on its nominal face (``R_base_rest``: the orientation of that face on the table).

    Candidates: the resting pose at every ``anywhere_yaw_step_deg`` about the table normal on the
    centroid of every part-sized cluster of the scene, FPFH + RANSAC (``retries`` seeds, the seed's method) and Open3D's FGR on
    the same features; each gets the coarse ICP and must stay upright. The best
    ``anywhere_finalists`` distinct results and four slides around the best get the fine ICP;
    each is then verified on the full scan: *support* (``fitness``: the share of the scan points
    in the model's region - their ray meets it or they lie on it - within the verify distance), *coverage* (model's
    visible side on the scan; a smaller part's scan lies wholly on a larger model), *free space* (scan points seen through where the model has
    material); score = share of the whole scan explained + coverage - free space (the same scan
    for every candidate, so other objects shift every score alike). The winner must pass every bound, else
    RegistrationError (not found). The *margin* is its score minus that of the best pose that
    moves a hole by more than ``distinct_hole_m``; below ``min_margin`` the result is ambiguous and
    the competing poses are returned.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(scene_base.points) < 100:
        raise RegistrationError(f"not found: the scan has only {len(scene_base.points)} points off the table "
                                "in the work area - is the part there?")
    v = cfg.global_voxel_m
    src, src_f = voxel_fpfh(scene_base, v, cfg.fpfh_radius_factor * v, viewpoint_base)
    dst, dst_f = voxel_fpfh(model_part, v, cfg.fpfh_radius_factor * v)
    coarse: list[tuple[float, str, np.ndarray, float]] = []  # (score, name, T_part_base, fitness)
    tried = 0

    def consider(name: str, T: np.ndarray) -> None:
        nonlocal tried
        tried += 1
        r = icp_point_to_plane_o3d(src, dst, T, (3 * v, 1.5 * v), 30)
        if upright(spatial.invert(r.transformation), R_base_rest, cfg.max_rest_tilt_deg)[0]:
            coarse.append((r.fitness - r.inlier_rmse / v, name, np.asarray(r.transformation), float(r.fitness)))

    yaws = np.radians(np.arange(0.0, 360.0 - 1e-9, cfg.anywhere_yaw_step_deg))
    for c, idx in enumerate(_part_sized_clusters(src, dst, v)):  # other objects may stand beside the part
        for k, T in enumerate(_yaw_hypotheses(src.select_by_index(idx), dst, R_base_rest, yaws)):
            consider(f"c{c}yaw{np.degrees(yaws[k]):.0f}", T)
    for k in range(cfg.retries):
        g = ransac_on_features(src, dst, src_f, dst_f, 1.5 * v, cfg.ransac_iterations, cfg.ransac_confidence,
                               mutual_filter=True, seed=seed * 7919 + k)
        consider(f"ransac{k}", np.asarray(g.transformation))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        g = reg.registration_fgr_based_on_feature_matching(
            src, dst, src_f, dst_f, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=1.5 * v))
    consider("fgr", np.asarray(g.transformation))
    if not coarse:
        raise RegistrationError("not found: no candidate rests upright on the table after the coarse ICP - "
                                "check the workpiece (its nominal face) and that the scan covers the part")
    L = _landmarks(workpiece)

    def moved(T_a: np.ndarray, T_b: np.ndarray) -> float:  # T_part_base each: largest landmark shift (m)
        return float(np.max(np.linalg.norm(spatial.apply(spatial.invert(T_a), L) - spatial.apply(spatial.invert(T_b), L), axis=1)))

    starts: list[tuple[str, np.ndarray]] = []
    for _, name, T, _ in sorted(coarse, key=lambda c: -c[0]):
        if len(starts) == cfg.anywhere_finalists:
            break
        if all(moved(T, s[1]) > 0.5 * cfg.distinct_hole_m for s in starts):
            starts.append((name, T))
    scene_mid = scene_base.voxel_down_sample(cfg.finalist_voxel_m) if cfg.finalist_voxel_m > 0 else scene_base
    d = cfg.icp_max_corr_m[-1]
    finalists = []
    for name, T in starts:
        r = icp_point_to_plane_o3d(scene_mid, model_part, T, cfg.icp_max_corr_m, cfg.icp_iterations)
        finalists.append((r.fitness - r.inlier_rmse / d, name, np.asarray(r.transformation)))
    _, name0, T0 = max(finalists, key=lambda f: f[0])
    for k, (dx, dy) in enumerate(((1, 0), (-1, 0), (0, 1), (0, -1))):
        slide = spatial.transform_from(p=[dx * cfg.slide_m, dy * cfg.slide_m, 0.0])
        r = icp_point_to_plane_o3d(scene_mid, model_part, slide @ T0, cfg.icp_max_corr_m, cfg.icp_iterations)
        finalists.append((r.fitness - r.inlier_rmse / d, f"{name0}+hop{k}", np.asarray(r.transformation)))
    # Verify every finalist on the full scan.
    sigma = surface_noise(scene_base)
    d_verify = max(cfg.verify_distance_m, cfg.verify_noise_factor * sigma)
    max_rmse = max(cfg.max_rmse_m, cfg.rmse_noise_factor * sigma)
    rays = _raycast(workpiece)
    P = np.asarray(scene_base.points)

    def verify(T: np.ndarray) -> dict:
        out = verify_along_rays(rays, spatial.apply(T, P), spatial.apply(T, viewpoint_base[None])[0], d_verify)
        cov = reg.evaluate_registration(model_part, scene_base, d_verify, spatial.invert(T)).fitness
        explained = reg.evaluate_registration(scene_base, model_part, d_verify, T).fitness
        ok_up, why = upright(spatial.invert(T), R_base_rest, cfg.max_rest_tilt_deg)
        # The bounds use the support (other objects do not count against it); the ranking uses
        # the share of the whole scan explained, which is fair between poses on the same scan
        # and separates a pose from its slid or turned neighbours more than the support does.
        return out | {"fitness": out["support"], "coverage": float(cov), "upright": ok_up, "tilt": why,
                      "score": float(explained + cov - out["free_space"]) if ok_up else -1.0}

    checked = sorted(((verify(T), name, T) for _, name, T in finalists), key=lambda c: -c[0]["score"])
    best, name, T = checked[0]
    r = icp_point_to_plane_o3d(scene_base, model_part, T, cfg.icp_max_corr_m[-2:], cfg.icp_iterations)
    T_fine = np.asarray(r.transformation)
    fine = verify(T_fine)
    if fine["score"] >= best["score"]:
        best, T = fine, T_fine
    rivals = [(c, n, Tc) for c, n, Tc in checked[1:] if moved(Tc, T) > cfg.distinct_hole_m]
    margin = best["score"] - rivals[0][0]["score"] if rivals else float("inf")
    competitors = [{"T_base_part": spatial.invert(Tc).tolist(), "score": c["score"], "fitness": c["fitness"],
                    "coverage": c["coverage"], "free_space": c["free_space"], "start": n,
                    "hole_shift_mm": moved(Tc, T) * 1e3}
                   for c, n, Tc in rivals if best["score"] - c["score"] < cfg.min_margin]
    checks = [(best["upright"], best["tilt"]),
              (best["fitness"] >= cfg.min_fitness, f"fitness {best['fitness']:.2f} within {d_verify * 1e3:.1f} mm "
                                                   f"(need {cfg.min_fitness})"),
              (best["coverage"] >= cfg.min_coverage, f"coverage {best['coverage']:.2f} (need {cfg.min_coverage})"),
              (best["rmse"] <= max_rmse, f"rmse {best['rmse'] * 1e3:.2f} mm (max {max_rmse * 1e3:.1f})"),
              (best["free_space"] <= cfg.max_free_space, f"free space {best['free_space']:.2f} "
                                                         f"(max {cfg.max_free_space})")]
    if not all(c[0] for c in checks):
        raise RegistrationError(f"not found: the best candidate ({name}) fails " + ", ".join(c[1] for c in checks if not c[0])
                                + ". Check that the workpiece matches the scanned part and lies in the work area")
    coarse_fit = next((c[3] for c in coarse if c[1] == name.split("+")[0]), float("nan"))
    return Registration(spatial.invert(T), best["fitness"], best["rmse"], tried, coarse_fit, name,
                        float(sigma), True, margin < cfg.min_margin, float(margin), best["coverage"], best["free_space"],
                        competitors)


def transfer_holes(holes: list[Hole], T_base_part: np.ndarray) -> list[Hole]:
    """Algorithm 1 lines 13-16: hole centres and axes in the base frame."""
    return [h.transformed(T_base_part) for h in holes]
