"""The registration toolkit shared by the three pipelines (localize, plug_pose, scene_match)
and the multiway reconstruction: features, global matching, ICP variants, plane and rigid fits,
cloud statistics.

Small pure functions over numpy arrays and Open3D clouds; lengths in metres, transforms
(4, 4) float64 named ``T_<target>_<source>`` (a registration of *source* onto *target* returns
T_target_source). The ICP variants differ in what they promise, and their names say so:

* ``icp_point_to_plane_o3d`` - Open3D, coarse-to-fine stages, Tukey kernel. Fast; sums in
  parallel, so its last bits change from run to run.
* ``icp_o3d`` - Open3D, one stage, plain least squares, point-to-plane or point-to-point.
* ``icp_point_to_plane_repeatable`` - Gauss-Newton in numpy on a scipy KD-tree, Tukey or Cauchy
  kernel: bit-for-bit repeatable (what an ambiguous real scan needs).

Plane fits: ``fit_plane_ransac`` (numpy RANSAC driven by a Generator, repeatable),
``fit_plane_o3d`` (Open3D's ``segment_plane``, seeded, multithreaded), ``fit_plane_lsq`` (total
least squares) and ``fit_height_plane_tukey`` (z = a x + b y + c, robust, started from a guess).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from peghole import spatial
from peghole.errors import SensorError

# ----------------------------------------------------------------------------- features


def fpfh_features(pcd, radius_m: float, max_nn: int = 100):
    """FPFH (Rusu et al. 2009) of every point of ``pcd`` (which must have normals), over
    neighbours within ``radius_m``: an open3d Feature of shape (33, N)."""
    import open3d as o3d

    return o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))


def estimate_normals(pcd, radius_m: float, max_nn: int, viewpoint: np.ndarray) -> None:
    """Normals in place (PCA over neighbours within ``radius_m``, at most ``max_nn``), oriented
    towards ``viewpoint`` (3,) - the sensor that saw the points."""
    import open3d as o3d

    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))
    pcd.orient_normals_towards_camera_location(np.asarray(viewpoint, dtype=np.float64))


def voxel_fpfh(pcd, voxel_m: float, radius_m: float, viewpoint: np.ndarray | None = None):
    """(cloud downsampled to ``voxel_m``, its FPFH over ``radius_m``). Normals are estimated at
    that resolution (radius 2.5 voxels, 30 neighbours) and oriented to ``viewpoint`` (3,) when
    given; otherwise the cloud's own normals are kept (averaged by the voxel grid, renormalised)."""
    down = pcd.voxel_down_sample(voxel_m)
    if viewpoint is not None:
        estimate_normals(down, 2.5 * voxel_m, 30, viewpoint)
    else:
        down.normalize_normals()
    return down, fpfh_features(down, radius_m)


# ----------------------------------------------------------------------------- global matching


def ransac_on_features(source, target, source_feat, target_feat, max_corr_m: float, iterations: int,
                       confidence: float, mutual_filter: bool, seed: int | None = None):
    """Open3D's RANSAC on FPFH correspondences: 3-point samples, point-to-point Kabsch, pruned by
    the edge-length (0.9) and distance (``max_corr_m``) checkers, at most ``iterations``. Returns
    the open3d RegistrationResult; its ``transformation`` is T_target_source. ``seed`` sets
    Open3D's global random seed first (RANSAC is repeatable only with it set, and then only up to
    its multithreading)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    if seed is not None:
        o3d.utility.random.seed(int(seed))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return reg.registration_ransac_based_on_feature_matching(
            source, target, source_feat, target_feat, mutual_filter, max_corr_m,
            reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(max_corr_m)],
            reg.RANSACConvergenceCriteria(iterations, confidence))


# ----------------------------------------------------------------------------- ICP


def icp_point_to_plane_o3d(source, target, T_init: np.ndarray, max_corr_m: tuple[float, ...], iterations: int,
                           method: str = "point_to_plane"):
    """Coarse-to-fine point-to-plane ICP (Open3D; target needs normals): one stage per
    correspondence distance in ``max_corr_m``, each with a Tukey kernel of that width, stopping
    at a relative fitness / RMSE change of 1e-6 or ``iterations``. ``source``/``target``: one
    cloud, or one per stage (a pyramid, coarse first). ``method="generalized"``: Open3D's
    generalized ICP (plane-to-plane) in every stage instead; ``"point_to_point"``: plain
    least-squares point-to-point (no kernel, no normals: where point-to-plane loses rank on a
    surface seen face-on, localize_anywhere). Returns the open3d
    RegistrationResult of the last stage (``transformation`` = T_target_source)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    T = np.asarray(T_init, dtype=np.float64)
    result = None
    for k, d in enumerate(max_corr_m):
        src = source[k] if isinstance(source, (list, tuple)) else source
        tgt = target[k] if isinstance(target, (list, tuple)) else target
        crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations)
        if method == "generalized":
            est = reg.TransformationEstimationForGeneralizedICP(kernel=reg.TukeyLoss(k=d))
            result = reg.registration_generalized_icp(src, tgt, d, T, est, crit)
        elif method == "point_to_point":
            result = reg.registration_icp(src, tgt, d, T, reg.TransformationEstimationPointToPoint(), crit)
        else:
            est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=d))
            result = reg.registration_icp(src, tgt, d, T, est, crit)
        T = result.transformation
    return result


def icp_o3d(source, target, T_init: np.ndarray, max_corr_m: float, iterations: int, relative: float,
            point_to_plane: bool = True):
    """One stage of plain least-squares ICP (Open3D), point-to-plane (target needs normals) or
    point-to-point, stopping at a relative fitness / RMSE change of ``relative`` or
    ``iterations``. Returns the open3d RegistrationResult (``transformation`` = T_target_source)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    est = reg.TransformationEstimationPointToPlane() if point_to_plane else reg.TransformationEstimationPointToPoint()
    return reg.registration_icp(source, target, max_corr_m, T_init, est,
                                reg.ICPConvergenceCriteria(relative, relative, iterations))


def icp_point_to_plane_repeatable(points: np.ndarray, samples: np.ndarray, normals: np.ndarray, tree,
                                  T_init: np.ndarray, max_corr_m: float, kernel: str, kernel_width_m: float,
                                  iterations: int) -> np.ndarray:
    """Robust point-to-plane ICP of ``points`` (N, 3) onto a sampled surface ``samples`` (K, 3)
    with unit ``normals`` (K, 3) and their scipy cKDTree ``tree``; Gauss-Newton in numpy, so the
    result is bit-for-bit repeatable (Open3D's ICP sums in parallel and changes in the last bits
    from run to run; on the flat basins of a coarse real scan a later stage amplified that into
    answers centimetres apart). Correspondences farther than ``max_corr_m`` are dropped;
    ``kernel``: 'tukey' or 'cauchy' of width ``kernel_width_m``. Stops after ``iterations`` or a
    step below 1e-9. Returns T_target_source: the transform that moves ``points`` onto the surface,
    composed onto ``T_init``."""
    from scipy.spatial.transform import Rotation

    X = np.asarray(T_init, float)
    for _ in range(iterations):
        Y = points @ X[:3, :3].T + X[:3, 3]
        d, idx = tree.query(Y, distance_upper_bound=max_corr_m)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        Y, n = Y[ok], normals[idx[ok]]
        r = np.sum((Y - samples[idx[ok]]) * n, axis=1)
        u = r / kernel_width_m
        w = np.where(np.abs(u) < 1, (1 - u**2) ** 2, 0.0) if kernel == "tukey" else 1.0 / (1.0 + u**2)
        J = np.hstack([np.cross(Y, n), n])  # d r / d (rotation vector, translation), left-multiplied
        H = (J * w[:, None]).T @ J + 1e-12 * np.eye(6)
        delta = -np.linalg.solve(H, (J * w[:, None]).T @ r)
        X = spatial.transform_from(Rotation.from_rotvec(delta[:3]).as_matrix(), delta[3:]) @ X
        if np.linalg.norm(delta) < 1e-9:
            break
    return X


# ----------------------------------------------------------------------------- rigid fits


def kabsch_batch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(M, 4, 4) rigid transforms T with T A_m ~ B_m in least squares, for M point sets A, B
    (M, s, 3) of corresponding points (Kabsch / Umeyama without scale, reflections excluded)."""
    ca, cb = A.mean(axis=1, keepdims=True), B.mean(axis=1, keepdims=True)
    H = np.einsum("msi,msj->mij", A - ca, B - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("mij,mjk->mik", U, Vt)))
    D = np.tile(np.eye(3), (len(A), 1, 1))
    D[:, 2, 2] = d
    R = np.einsum("mji,mjk,mlk->mil", Vt, D, U)  # V D U^T
    T = np.tile(np.eye(4), (len(A), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = cb[:, 0] - np.einsum("mij,mj->mi", R, ca[:, 0])
    return T


def kabsch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The rigid T (4, 4) with T A ~ B in least squares, for corresponding points A, B (N, 3)."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return spatial.transform_from(R, cb - R @ ca)


# ----------------------------------------------------------------------------- planes


def fit_plane_lsq(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total-least-squares plane of (N >= 3, 3) points: (unit normal (3,), centroid (3,)); the
    normal is the right singular vector of the smallest singular value (its sign is arbitrary)."""
    centroid = points.mean(0)
    return np.linalg.svd(points - centroid, full_matrices=False)[2][2], centroid


def fit_plane_ransac(points: np.ndarray, threshold: float, iterations: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Dominant plane of (N, 3) points: (plane (4,) = (n, d) with n.p + d = 0, |n| = 1, inlier
    mask (N,) within ``threshold`` m). A vectorised numpy RANSAC of ``iterations`` 3-point samples
    driven by ``rng`` (Open3D's multithreaded segment_plane is not repeatable), refined twice by
    ``fit_plane_lsq`` on the inliers. SensorError when no plane can be fitted."""
    n_pts = len(points)
    if n_pts < 3:
        raise SensorError("no plane found in the scan: fewer than 3 points")
    tri = points[rng.integers(0, n_pts, (iterations, 3))]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-12
    if not ok.any():
        raise SensorError("no plane found in the scan: the points are degenerate")
    nrm, tri = nrm[ok] / ln[ok, None], tri[ok]
    best, best_count = None, -1
    for i in range(0, len(nrm), 64):  # chunks keep memory small
        dist = np.abs(points @ nrm[i:i + 64].T - np.sum(nrm[i:i + 64] * tri[i:i + 64, 0], axis=1))
        counts = (dist < threshold).sum(0)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count, best = int(counts[k]), dist[:, k] < threshold
    for _ in range(2):  # least squares on the inliers, then the inliers of that plane
        n, centroid = fit_plane_lsq(points[best])
        best = np.abs((points - centroid) @ n) < threshold
    return np.append(n, -n @ centroid), best


def fit_plane_o3d(points: np.ndarray, threshold: float, iterations: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Dominant plane by Open3D's ``segment_plane`` (RANSAC, 3-point samples, multithreaded):
    (plane (4,) = (n, d) with n.p + d = 0, inlier indices). ``seed`` sets Open3D's global seed."""
    import open3d as o3d

    o3d.utility.random.seed(seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    plane, inl = pcd.segment_plane(threshold, 3, iterations)
    return np.asarray(plane, dtype=np.float64), np.asarray(inl)


def fit_height_plane_tukey(points: np.ndarray, coef0: np.ndarray, tukey_m: float,
                           iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Robust height plane z = a x + b y + c of (N, 3) points: Tukey-weighted least squares of
    width ``tukey_m`` on the z residuals, started from ``coef0`` = (a, b, c) (deterministic; points
    far from the start get no weight). Returns (a, b, c) and the final weights (N,)."""
    A = np.column_stack([points[:, 0], points[:, 1], np.ones(len(points))])
    z = points[:, 2]
    coef = np.asarray(coef0, dtype=np.float64)
    w = np.ones(len(points))
    for _ in range(iterations):
        u = (z - A @ coef) / tukey_m
        w = np.where(np.abs(u) < 1.0, (1.0 - u**2) ** 2, 0.0)
        # the weighted least squares by its 3 x 3 normal equations (half the time of lstsq on the
        # 20k x 3 system; the coefficients agree to 1e-17), solved by lstsq so that no weight
        # left (or one line of points) gives the minimum-norm answer as before, not an error
        Aw = A * w[:, None]
        coef = np.linalg.lstsq(Aw.T @ Aw, Aw.T @ (z * w), rcond=None)[0]
    return coef, w


# ----------------------------------------------------------------------------- cloud statistics


def point_spacing(points: np.ndarray, samples: int = 2000, seed: int = 0) -> float:
    """Median nearest-neighbour distance (m) of (N, 3) points, over ``samples`` random ones."""
    idx = np.random.default_rng(seed).choice(len(points), min(samples, len(points)), replace=False)
    d, _ = cKDTree(points).query(points[idx], 2)
    return float(np.median(d[:, 1]))


def surface_noise(pcd, samples: int = 2000, k: int = 16, seed: int = 0) -> float:
    """Median local surface noise of a cloud (m): the RMS distance of each sampled point's k
    nearest neighbours from their best-fit plane (smallest PCA eigenvalue)."""
    P = np.asarray(pcd.points)
    if len(P) <= k:
        return 0.0
    idx = np.random.default_rng(seed).choice(len(P), min(samples, len(P)), replace=False)
    _, nn = cKDTree(P).query(P[idx], k)
    Q = P[nn] - P[nn].mean(axis=1, keepdims=True)
    lam = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", Q, Q) / k)[:, 0]
    return float(np.sqrt(np.median(np.maximum(lam, 0.0))))


# ----------------------------------------------------------------------------- verification


def verify_along_rays(raycast, points: np.ndarray, origin: np.ndarray, inlier_m: float) -> dict:
    """Check a posed model against the scan along the sensor's rays. The model's *region*: the
    (N, 3) ``points`` whose ray from ``origin`` (3,) meets the model, or that lie within
    ``inlier_m`` of its surface (other objects in the scan fall outside it). Returns ``support``
    (share of the region within ``inlier_m`` of the surface), ``rmse`` (m, of those inliers),
    ``free_space`` (share of the region more than ``inlier_m`` *behind* the surface along its ray:
    the sensor saw through where the model says material is) and ``region`` (its size).
    ``raycast``: an open3d.t RaycastingScene of the mesh; points and origin in the mesh's frame."""
    import open3d as o3d

    if len(points) == 0:
        return {"support": 0.0, "rmse": float("inf"), "free_space": 0.0, "region": 0}
    d = points - origin
    rng_ = np.linalg.norm(d, axis=1)
    rays = np.hstack([np.broadcast_to(origin, points.shape), d / rng_[:, None]]).astype(np.float32)
    t_hit = raycast.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    dist = raycast.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
    hit, inl = np.isfinite(t_hit), dist < inlier_m
    region = int((hit | inl).sum())
    if region == 0:
        return {"support": 0.0, "rmse": float("inf"), "free_space": 0.0, "region": 0}
    behind = hit & ~inl & (rng_ > t_hit + inlier_m)
    return {"support": float(inl.sum() / region), "rmse": float(np.sqrt(np.mean(dist[inl] ** 2))) if inl.any() else float("inf"),
            "free_space": float(behind.sum() / region), "region": region}


def visible_coverage(raycast, model_points: np.ndarray, model_normals: np.ndarray, cameras: np.ndarray,
                     scan_tree: cKDTree, T_scan_model: np.ndarray, inlier_m: float,
                     max_incidence_deg: float = 75.0) -> tuple[float, int]:
    """(coverage, n_visible): the share of the posed model's points that some camera could have
    seen and that the scan has a point within ``inlier_m`` of. A model point is *visible* from a
    camera when its normal faces it within ``max_incidence_deg`` and the ray from that camera
    meets the mesh no earlier than the point (self-occlusion: a bracket's wall hides the base
    behind it, the far side of the wall faces away). ``model_points``/``model_normals`` (N, 3) and
    ``cameras`` (C, 3) in the model's frame; ``raycast`` its mesh (open3d.t RaycastingScene);
    ``scan_tree`` a KD-tree of the scan in the scan's frame; ``T_scan_model`` the pose."""
    import open3d as o3d

    if len(model_points) == 0 or len(cameras) == 0:
        return 0.0, 0
    visible = np.zeros(len(model_points), bool)
    cos_max = np.cos(np.radians(max_incidence_deg))
    for c in cameras:  # one ray per model point from this camera
        d = model_points - c
        r = np.linalg.norm(d, axis=1)
        u = d / r[:, None]
        facing = -(model_normals * u).sum(axis=1) >= cos_max  # the normal points back at the camera
        rays = np.hstack([np.broadcast_to(c, u.shape), u]).astype(np.float32)
        t_hit = raycast.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        visible |= facing & (t_hit >= r - inlier_m)  # nothing of the part in front of the point
    n = int(visible.sum())
    if n == 0:
        return 0.0, 0
    dist, _ = scan_tree.query(spatial.apply(T_scan_model, model_points[visible]), distance_upper_bound=inlier_m)
    return float(np.isfinite(dist).mean()), n
