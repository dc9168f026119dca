"""Localization without a pose prior (issue #16): the part anywhere in the work area, at any
yaw, on its nominal face or on any of its stable faces (issue #17; peghole.cad.resting), beside
other objects. Candidates per face, verification on the full scan, the margin to the best
distinct pose (ambiguity)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from peghole import spatial
from peghole.cad.resting import own_rest
from peghole.cad.workpiece import Workpiece
from peghole.config import LocalizeConfig
from peghole.errors import RegistrationError
from peghole.perception.localize import Registration, _yaw_hypotheses, cached_model_cloud
from peghole.perception.registration import (
    icp_point_to_plane_o3d,
    ransac_on_features,
    surface_noise,
    verify_along_rays,
    visible_coverage,
    voxel_fpfh,
)


@dataclass
class Rest:
    """One face the part may rest on, for the prior-free search: its name, the part's
    orientation on the table at yaw 0 (R_base_rest) and the model cloud of the side it shows."""

    name: str
    R_base_rest: np.ndarray
    model: object  # open3d PointCloud, part frame


def candidate_rests(workpiece: Workpiece, R_base_nominal: np.ndarray, spacing: float, faces: str,
                    apart_deg: float = 10.0) -> list[Rest]:
    """The rests ``register_anywhere`` tries: the nominal one (``R_base_nominal``), and with
    ``faces='any_stable'`` every other stable pose of the mesh (peghole.cad.resting) more than
    ``apart_deg`` (the search's tilt tolerance) from those already taken, each turned by the
    nominal yaw, with the model cloud of the side that faces up."""
    up0 = R_base_nominal.T @ np.array([0.0, 0.0, 1.0])
    rests = [Rest("nominal", R_base_nominal, cached_model_cloud(workpiece, spacing, up0))]
    if faces != "any_stable":
        return rests
    from peghole.cad.resting import stable_poses

    R_yaw = R_base_nominal @ own_rest(workpiece)[:3, :3].T  # the nominal yaw about the table normal
    ups = [up0]
    for p in stable_poses(workpiece.mesh):
        if min(spatial.angle_between(p.up, u) for u in ups) <= np.radians(apart_deg):
            continue  # the nominal face itself, or one the tilt tolerance already covers
        ups.append(p.up)
        R = R_yaw @ p.T_rest_part[:3, :3]
        rests.append(Rest(p.name, R, cached_model_cloud(workpiece, spacing, p.up)))
    return rests




def upright(T_base_part: np.ndarray, R_base_rest: np.ndarray, max_tilt_deg: float) -> tuple[bool, str]:
    """Does the part rest on the face of ``R_base_rest``? The table normal seen from the part at rest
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


_SYMMETRY_CACHE: dict[tuple, list[np.ndarray]] = {}


def near_symmetries(workpiece: Workpiece, spacing: float, min_overlap: float = 0.8) -> list[np.ndarray]:
    """Rigid maps S_part_part that carry the part's surface nearly onto itself but move its
    landmarks (holes) by more than 5 spacings: an L bracket's half turn that swaps its base and its
    wall, a plate's flip. Candidates are the turns of 90, 180 and 270 deg about each principal axis
    through the centroid, each refined by point-to-plane ICP of the surface onto itself; kept when
    ``min_overlap`` of the surface lies within 2 spacings of itself. Memoised per mesh."""
    import hashlib

    import open3d as o3d
    import trimesh

    mesh = workpiece.mesh
    L = _landmarks(workpiece)
    key = (hashlib.sha1(np.ascontiguousarray(mesh.vertices).tobytes() + np.ascontiguousarray(mesh.faces).tobytes()
                        + np.ascontiguousarray(L).tobytes()).hexdigest(), spacing, min_overlap)
    if key in _SYMMETRY_CACHE:
        return _SYMMETRY_CACHE[key]
    n = int(np.clip(mesh.area / spacing**2, 2000, 20000))  # about one sample per spacing², seeded: repeatable
    P, idx = trimesh.sample.sample_surface(mesh, n, seed=0)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(P, float)))
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(mesh.face_normals[idx], float))
    c = P.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov((P - c).T))  # principal axes (columns)
    fits: list[np.ndarray] = []
    reg = o3d.pipelines.registration
    for a in axes.T:
        for ang in (90.0, 180.0, 270.0):
            turn = (spatial.transform_from(p=c) @ spatial.transform_from(R=spatial.rotvec_to_matrix(np.radians(ang) * a))
                    @ spatial.transform_from(p=-c))
            r = reg.registration_icp(pcd, pcd, 4 * spacing, turn, reg.TransformationEstimationPointToPlane(),
                                     reg.ICPConvergenceCriteria(max_iteration=30))
            S = np.asarray(r.transformation)
            if reg.evaluate_registration(pcd, pcd, 2 * spacing, S).fitness >= min_overlap:
                fits.append(S)
    # kept: those that move a landmark more than 5 spacings from the identity and from each one kept before
    from peghole.perception.next_best_view import distinct_poses

    poses = [np.eye(4), *fits]
    out = [poses[i] for i in distinct_poses(poses, workpiece, len(poses), 5 * spacing)[1:]]
    if len(_SYMMETRY_CACHE) > 16:
        _SYMMETRY_CACHE.clear()
    _SYMMETRY_CACHE[key] = out
    return out


def _ran_off(T_start: np.ndarray, T_end: np.ndarray, model, max_move_m: float) -> bool:
    """Did an ICP move the model's centroid (T_part_base each) by more than ``max_move_m``? A start
    on an object's centroid is within the part's size of the truth, so a longer step is divergence."""
    c = np.asarray(model.points).mean(0)[None]
    moved = spatial.apply(spatial.invert(T_end), c) - spatial.apply(spatial.invert(T_start), c)
    return float(np.linalg.norm(moved)) > max_move_m


def _part_sized_clusters(src, dst, v: float, R_base_rest: np.ndarray | None = None) -> list[np.ndarray]:
    """Index arrays of the scene's Euclidean clusters (2.5 voxels) whose horizontal extent could
    hold the model's visible side (0.3 to 1.5 times its diagonal on the table, the part resting
    as ``R_base_rest`` puts it); the whole scene when none does (the part may touch another object)."""
    from peghole.cad.resting import rest_rotation
    from peghole.perception.scene_match import euclidean_clusters

    P, M = np.asarray(src.points), np.asarray(dst.points)
    if R_base_rest is not None:  # the model as it lies (its rest frame, z up); upright: the part frame itself
        R = rest_rotation(R_base_rest.T @ np.array([0.0, 0.0, -1.0]))
        M = M if np.array_equal(R, np.eye(3)) else M @ R.T
    size = float(np.linalg.norm(np.ptp(M, axis=0)[:2]))
    out = [idx for idx in euclidean_clusters(P, 2.5 * v, 10)
           if 0.3 * size <= float(np.linalg.norm(np.ptp(P[idx], axis=0)[:2])) <= 1.5 * size]
    return out or [np.arange(len(P))]


def register_anywhere(scene_base, model_part, workpiece: Workpiece, R_base_rest: np.ndarray, cfg: LocalizeConfig,
                      seed: int, viewpoint_base: np.ndarray, rests: list[Rest] | None = None,
                      cameras_base: np.ndarray | None = None) -> Registration:
    """T_base_part without a pose prior (issue #16): the part anywhere in the scene, at any yaw,
    resting on its nominal face (``R_base_rest``: the orientation of that face on the table, with
    ``model_part`` the side it shows) or, given ``rests`` (``candidate_rests``), on any of those.

    Candidates, per rest: the resting pose at every ``anywhere_yaw_step_deg`` about the table
    normal on the centroid of every part-sized cluster of the scene, FPFH + RANSAC (``retries``
    seeds on the nominal face, one on the others; the seed's method) and Open3D's FGR on the same
    features against that rest's model;
    each gets the coarse ICP and must stay on its face (within ``max_rest_tilt_deg``). The best
    ``anywhere_finalists`` distinct results (plus the best of every other face, and of every
    part-sized cluster on every face) and four slides
    around the best get the fine ICP; each is then verified on the full scan against its face's
    model: *support* (``fitness``: the share of the scan points in the model's region - their ray
    meets it or they lie on it - within the verify distance), *coverage* (model's visible side on
    the scan; a smaller part's scan lies wholly on a larger model; given ``cameras_base`` (C, 3), the
    camera positions, only the model points some camera could see count: ``visible_coverage``),
    *free space* (scan points seen
    through where the model has material); score = share of the whole scan explained + coverage -
    free space - *overflow* (the share of the scan objects the model touches that lies off it: a
    small part's model laid on a larger box). The
    best verified pose is turned by ``hop_yaws_deg`` about the table normal, refined and verified
    again (the fine ICP's yaw basin is narrower than the grid step). The
    winner must pass every bound, else RegistrationError (not found). The *margin* is its score
    minus that of the best pose that moves a hole by more than ``distinct_hole_m`` (on any face);
    below ``min_margin`` the result is ambiguous and the competing poses are returned.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(scene_base.points) < 100:
        raise RegistrationError(f"not found: the scan has only {len(scene_base.points)} points off the table "
                                "in the work area - is the part there?")
    rests = rests or [Rest("nominal", R_base_rest, model_part)]
    v = cfg.global_voxel_m
    src, src_f = voxel_fpfh(scene_base, v, cfg.fpfh_radius_factor * v, viewpoint_base)
    coarse: list[tuple[float, str, np.ndarray, float, int, int]] = []  # (score, name, T_part_base, fitness, rest, cluster)
    tried = 0
    models = [voxel_fpfh(r.model, v, cfg.fpfh_radius_factor * v) for r in rests]

    def consider(name: str, T: np.ndarray, k: int, cluster: int = -1) -> None:
        nonlocal tried
        tried += 1
        r = icp_point_to_plane_o3d(src, models[k][0], T, (3 * v, 1.5 * v), 30)
        if _ran_off(T, np.asarray(r.transformation), models[k][0], max_move):
            # point-to-plane ran off along a surface it cannot see across (a plate standing on its
            # edge, its side seen face-on: the normal equations lose rank and the step is metres,
            # the built-in plate, benchmark seed 1063); point-to-point from the same start is not
            # degenerate there
            r = icp_point_to_plane_o3d(src, models[k][0], T, (3 * v, 1.5 * v), 30, method="point_to_point")
        if upright(spatial.invert(r.transformation), rests[k].R_base_rest, cfg.max_rest_tilt_deg)[0]:
            coarse.append((r.fitness - r.inlier_rmse / v, name, np.asarray(r.transformation), float(r.fitness), k,
                           cluster))

    yaws = np.radians(np.arange(0.0, 360.0 - 1e-9, cfg.anywhere_yaw_step_deg))
    max_move = 0.5 * float(np.linalg.norm(np.ptp(np.asarray(model_part.points), axis=0)))  # half the part's diagonal
    for k, rest in enumerate(rests):
        pre = "" if k == 0 else f"{rest.name}:"  # the nominal face's candidates keep their names
        dst, dst_f = models[k]
        for c, idx in enumerate(_part_sized_clusters(src, dst, v, rest.R_base_rest)):  # objects may stand beside it
            for j, T in enumerate(_yaw_hypotheses(src.select_by_index(idx), dst, rest.R_base_rest, yaws)):
                consider(f"{pre}c{c}yaw{np.degrees(yaws[j]):.0f}", T, k, c)
        for j in range(cfg.retries if k == 0 else 1):  # another face: one RANSAC run (the yaw grid wins mostly)
            g = ransac_on_features(src, dst, src_f, dst_f, 1.5 * v, cfg.ransac_iterations, cfg.ransac_confidence,
                                   mutual_filter=True, seed=seed * 7919 + j + 1000 * k)
            consider(f"{pre}ransac{j}", np.asarray(g.transformation), k)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            g = reg.registration_fgr_based_on_feature_matching(
                src, dst, src_f, dst_f, reg.FastGlobalRegistrationOption(maximum_correspondence_distance=1.5 * v))
        consider(f"{pre}fgr", np.asarray(g.transformation), k)
    if not coarse:
        faces = "its nominal face" if len(rests) == 1 else f"any of its faces ({', '.join(r.name for r in rests)})"
        raise RegistrationError(f"not found: no candidate rests on {faces} after the coarse ICP - "
                                "check the workpiece (its resting face) and that the scan covers the part")
    L = _landmarks(workpiece)

    def moved(T_a: np.ndarray, T_b: np.ndarray) -> float:  # T_part_base each: largest landmark shift (m)
        return float(np.max(np.linalg.norm(spatial.apply(spatial.invert(T_a), L) - spatial.apply(spatial.invert(T_b), L), axis=1)))

    starts: list[tuple[str, np.ndarray, int]] = []
    ranked = sorted(coarse, key=lambda c: -c[0])
    for _, name, T, _, k, _ in ranked:
        if len(starts) == cfg.anywhere_finalists:
            break
        if all(moved(T, s[1]) > 0.5 * cfg.distinct_hole_m for s in starts):
            starts.append((name, T, k))
    for k in range(1, len(rests)):  # every other face keeps its best start (a face's coarse scores run low)
        best_k = next((c for c in ranked if c[4] == k), None)
        if best_k is not None and all(s[2] != k for s in starts):
            starts.append((best_k[1], best_k[2], k))
    for key in sorted({(c[4], c[5]) for c in coarse if c[5] >= 0}):  # and every object, on every face: a larger
        best_kc = next(c for c in ranked if (c[4], c[5]) == key)  # distractor's poses took every slot (zoo:insert:0)
        if all(moved(best_kc[2], s[1]) > 0.5 * cfg.distinct_hole_m for s in starts):
            starts.append((best_kc[1], best_kc[2], best_kc[4]))
    scene_mid = scene_base.voxel_down_sample(cfg.finalist_voxel_m) if cfg.finalist_voxel_m > 0 else scene_base
    d = cfg.icp_max_corr_m[-1]
    finalists = []
    for name, T, k in starts:
        r = icp_point_to_plane_o3d(scene_mid, rests[k].model, T, cfg.icp_max_corr_m, cfg.icp_iterations)
        finalists.append((r.fitness - r.inlier_rmse / d, name, np.asarray(r.transformation), k))
    _, name0, T0, k0 = max(finalists, key=lambda f: f[0])
    for j, (dx, dy) in enumerate(((1, 0), (-1, 0), (0, 1), (0, -1))):
        slide = spatial.transform_from(p=[dx * cfg.slide_m, dy * cfg.slide_m, 0.0])
        r = icp_point_to_plane_o3d(scene_mid, rests[k0].model, slide @ T0, cfg.icp_max_corr_m, cfg.icp_iterations)
        finalists.append((r.fitness - r.inlier_rmse / d, f"{name0}+hop{j}", np.asarray(r.transformation), k0))
    # Verify every finalist on the full scan.
    sigma = surface_noise(scene_base)
    d_verify = max(cfg.verify_distance_m, cfg.verify_noise_factor * sigma)
    max_rmse = max(cfg.max_rmse_m, cfg.rmse_noise_factor * sigma)
    rays = _raycast(workpiece)
    P = np.asarray(scene_base.points)
    tree = cKDTree(P) if cameras_base is not None else None
    from peghole.perception.scene_match import euclidean_clusters

    labels = np.full(len(P), -1)  # the scan's objects: a pose must not lie on part of a larger one
    for c, idx in enumerate(euclidean_clusters(P, cfg.overflow_cluster_m, 1)):
        labels[idx] = c

    def overflow(T: np.ndarray) -> float:
        """Share of the points of the objects the posed model touches (clusters with >= 10 points
        on it) that lie more than 3 verify distances off it: ~0 for the part itself; the model laid
        on a larger box (a distractor) leaves the rest of the box over."""
        import open3d as o3d

        dist = rays.compute_distance(o3d.core.Tensor(spatial.apply(T, P).astype(np.float32))).numpy()
        on = (dist < d_verify) & (labels >= 0)
        touched = np.flatnonzero(np.bincount(labels[on], minlength=labels.max() + 1) >= 10) if on.any() else []
        member = np.isin(labels, touched)
        return float((member & (dist > 3 * d_verify)).sum() / max(1, member.sum()))

    def verify(T: np.ndarray, k: int) -> dict:
        model = rests[k].model
        out = verify_along_rays(rays, spatial.apply(T, P), spatial.apply(T, viewpoint_base[None])[0], d_verify)
        if tree is None:  # no camera positions: the whole visible side of the model counts
            cov = reg.evaluate_registration(model, scene_base, d_verify, spatial.invert(T)).fitness
        else:  # what some camera could see of the model at this pose (its own occlusion taken out)
            cov = visible_coverage(rays, np.asarray(model.points), np.asarray(model.normals),
                                   spatial.apply(T, cameras_base), tree, spatial.invert(T), d_verify,
                                   cfg.coverage_max_incidence_deg)[0]
        explained = reg.evaluate_registration(scene_base, model, d_verify, T).fitness
        ok_up, why = upright(spatial.invert(T), rests[k].R_base_rest, cfg.max_rest_tilt_deg)
        # The bounds use the support (other objects do not count against it); the ranking uses
        # the share of the whole scan explained, which is fair between poses on the same scan
        # and separates a pose from its slid or turned neighbours more than the support does.
        over = overflow(T)
        return out | {"fitness": out["support"], "coverage": float(cov), "upright": ok_up, "tilt": why,
                      "overflow": over, "score": float(explained + cov - out["free_space"] - over) if ok_up else -1.0}

    checked = sorted(((verify(T, k), name, T, k) for _, name, T, k in finalists), key=lambda c: -c[0]["score"])
    _, name1, T1, k1 = checked[0]
    c1 = spatial.apply(spatial.invert(T1), workpiece.mesh.bounds.mean(0)[None])[0]  # the verified best's centre (base)
    for yaw in cfg.hop_yaws_deg:  # the fine ICP's yaw basin is narrower than the grid step (zoo:bracket:0 seed 1004)
        turn = spatial.transform_from(p=c1) @ spatial.transform_from(
            R=spatial.rotvec_to_matrix(np.array([0.0, 0.0, np.radians(yaw)]))) @ spatial.transform_from(p=-c1)
        r = icp_point_to_plane_o3d(scene_mid, rests[k1].model, T1 @ spatial.invert(turn), cfg.icp_max_corr_m,
                                   cfg.icp_iterations)
        Tr = np.asarray(r.transformation)
        checked.append((verify(Tr, k1), f"{name1}+turn{yaw:+g}", Tr, k1))
    for j, S in enumerate(near_symmetries(workpiece, cfg.symmetry_spacing_m)):
        # the part's near-symmetric counterparts of the verified best, on whichever face they rest:
        # the true pose may be one (zoo:bracket:0 seed 1003: base and wall swapped by a half turn)
        Ts = S @ T1
        ks = next((k for k, rest in enumerate(rests)
                   if upright(spatial.invert(Ts), rest.R_base_rest, cfg.max_rest_tilt_deg)[0]), None)
        if ks is None:
            continue
        r = icp_point_to_plane_o3d(scene_mid, rests[ks].model, Ts, cfg.icp_max_corr_m, cfg.icp_iterations)
        Tr = np.asarray(r.transformation)
        checked.append((verify(Tr, ks), f"{name1}+sym{j}", Tr, ks))
    checked.sort(key=lambda c: -c[0]["score"])
    best, name, T, kb = checked[0]
    r = icp_point_to_plane_o3d(scene_base, rests[kb].model, T, cfg.icp_max_corr_m[-2:], cfg.icp_iterations)
    T_fine = np.asarray(r.transformation)
    fine = verify(T_fine, kb)
    if fine["score"] >= best["score"]:
        best, T = fine, T_fine
    rivals = [(c, n, Tc, k) for c, n, Tc, k in checked[1:] if moved(Tc, T) > cfg.distinct_hole_m]
    margin = best["score"] - rivals[0][0]["score"] if rivals else float("inf")
    competitors = [{"T_base_part": spatial.invert(Tc).tolist(), "score": c["score"], "fitness": c["fitness"],
                    "coverage": c["coverage"], "free_space": c["free_space"], "start": n, "face": rests[k].name,
                    "hole_shift_mm": moved(Tc, T) * 1e3}
                   for c, n, Tc, k in rivals if best["score"] - c["score"] < cfg.min_margin]
    checks = [(best["upright"], best["tilt"]),
              (best["fitness"] >= cfg.min_fitness, f"fitness {best['fitness']:.2f} within {d_verify * 1e3:.1f} mm "
                                                   f"(need {cfg.min_fitness})"),
              (best["coverage"] >= cfg.min_coverage, f"coverage {best['coverage']:.2f} (need {cfg.min_coverage})"),
              (best["rmse"] <= max_rmse, f"rmse {best['rmse'] * 1e3:.2f} mm (max {max_rmse * 1e3:.1f})"),
              (best["free_space"] <= cfg.max_free_space, f"free space {best['free_space']:.2f} "
                                                         f"(max {cfg.max_free_space})"),
              (best["overflow"] <= cfg.max_overflow, f"overflow {best['overflow']:.2f}: the pose lies on part of a "
                                                     f"larger object (max {cfg.max_overflow})")]
    if not all(c[0] for c in checks):
        raise RegistrationError(f"not found: the best candidate ({name}) fails " + ", ".join(c[1] for c in checks if not c[0])
                                + ". Check that the workpiece matches the scanned part and lies in the work area")
    coarse_fit = next((c[3] for c in coarse if c[1] == name.split("+")[0]), float("nan"))
    return Registration(spatial.invert(T), best["fitness"], best["rmse"], tried, coarse_fit, name,
                        float(sigma), True, margin < cfg.min_margin, float(margin), best["coverage"], best["free_space"],
                        competitors, rests[kb].name)
