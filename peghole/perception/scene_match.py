"""Find a CAD model in a recorded scan of a cluttered scene (a user's own data).

The scan is cropped to an optional region of interest, the support plane is removed (RANSAC,
deterministic with the given generator), the rest split into Euclidean clusters, and the model
registered to every cluster of a plausible size: rotation hypotheses (uniform on SO(3)) with
centroids aligned, coarse-to-fine point-to-plane ICP, plus FPFH + RANSAC candidates. A match is
judged by its *support* (share of the cluster's points within ``verify`` of the model), its
inlier RMS and its *overlap* (share of the model's side that faces the sensor that the scan
covers); all three must pass, so a wrong or wrongly scaled model is reported as not found
instead of being forced into the scene.

Status (issue #9, in progress): not wired into the CLI yet. On the SICK table scan
(../shared/data/real/sick_pointcloud_matching, ROI of the vendor's sample) no cluster passes yet:
the best has support 0.40 with overlap 0.53 (the housing merges with neighbouring points at the
scan's 7.8 mm spacing), small clusters reach support 0.95 with overlap < 0.2.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.errors import PerceptionError, SensorError


class SceneMatchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    roi_center_m: tuple[float, float, float] | None = None
    roi_size_m: tuple[float, float, float] | None = None
    plane_threshold_m: float = Field(0.015, gt=0, description="support-plane RANSAC inlier distance")
    plane_iterations: int = Field(500, ge=10)
    remove_plane: bool = True
    cluster_distance_m: float | None = Field(None, description="Euclidean clustering distance; default 2.5 x point spacing")
    min_cluster_points: int = Field(30, ge=3)
    size_ratio: tuple[float, float] = Field((0.35, 1.6), description="cluster extent / model extent that is plausible")
    rotations: int = Field(96, ge=1, description="rotation hypotheses per cluster")
    model_points: int = Field(6000, ge=100)
    verify_m: float | None = Field(None, description="support distance; default max(1.5 x scan noise, 0.75 x spacing)")
    min_support: float = Field(0.75, ge=0, le=1)
    min_overlap: float = Field(0.45, ge=0, le=1)
    max_rmse_m: float = Field(0.006, gt=0)
    sensor_origin_m: tuple[float, float, float] | None = Field(
        None, description="where the sensor was; default: 3 m above the support plane, on the objects' side")


@dataclass
class MatchResult:
    found: bool
    T_scene_model: np.ndarray  # model (CAD) frame -> scan frame
    support: float
    rmse: float
    overlap: float
    cluster_points: int
    verdict: str
    candidates: list[dict] = field(default_factory=list)


def point_spacing(points: np.ndarray, samples: int = 2000, seed: int = 0) -> float:
    """Median nearest-neighbour distance of a cloud (m)."""
    from scipy.spatial import cKDTree

    idx = np.random.default_rng(seed).choice(len(points), min(samples, len(points)), replace=False)
    d, _ = cKDTree(points).query(points[idx], 2)
    return float(np.median(d[:, 1]))


def fit_plane_ransac(points: np.ndarray, threshold: float, iterations: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Dominant plane (n, d) with n.p + d = 0 and its inlier mask; a numpy RANSAC driven by
    ``rng`` (Open3D's multithreaded segment_plane is not repeatable), refined by least squares."""
    best = None
    n_pts = len(points)
    for _ in range(iterations):
        a, b, c = points[rng.choice(n_pts, 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        inl = np.abs(points @ n - n @ a) < threshold
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None:
        raise SensorError("no plane found in the scan: the points are degenerate")
    P = points[best]
    centroid = P.mean(0)
    n = np.linalg.svd(P - centroid, full_matrices=False)[2][2]
    inl = np.abs((points - centroid) @ n) < threshold
    return np.append(n, -n @ centroid), inl


def euclidean_clusters(points: np.ndarray, distance: float, min_points: int) -> list[np.ndarray]:
    """Index arrays of the connected components of the ``distance`` graph, largest first."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(distance, output_type="ndarray")
    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points),) * 2)
    _, labels = connected_components(g, directed=False)
    clusters = [np.flatnonzero(labels == k) for k in np.unique(labels)]
    clusters = [c for c in clusters if len(c) >= min_points]
    return sorted(clusters, key=lambda c: -len(c))


def _visible_model_points(mesh_vertices, mesh_faces, T_scene_model, origin, samples: np.ndarray) -> np.ndarray:
    """The model sample points (scan frame) a sensor at ``origin`` sees (not self-occluded)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(spatial.apply(T_scene_model, mesh_vertices).astype(np.float32)),
                        o3d.core.Tensor(np.asarray(mesh_faces, dtype=np.uint32)))
    d = samples - origin
    dist = np.linalg.norm(d, axis=1)
    rays = np.hstack([np.tile(origin, (len(samples), 1)), d / dist[:, None]]).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return samples[np.abs(t_hit - dist) < 1e-3]


def match_model(scan_points: np.ndarray, mesh_vertices: np.ndarray, mesh_faces: np.ndarray,
                cfg: SceneMatchConfig, rng: np.random.Generator) -> MatchResult:
    """Find the model (vertices in metres, model frame) in the scan (N, 3) metres, scan frame."""
    import open3d as o3d
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    reg = o3d.pipelines.registration
    P = np.asarray(scan_points, dtype=np.float64)
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) < cfg.min_cluster_points:
        raise SensorError(f"the scan has {len(P)} finite points; it is empty or all NaN")
    # 1. Region of interest.
    if cfg.roi_center_m is not None and cfg.roi_size_m is not None:
        P = P[np.all(np.abs(P - np.array(cfg.roi_center_m)) <= 0.5 * np.array(cfg.roi_size_m), axis=1)]
        if len(P) < cfg.min_cluster_points:
            raise SensorError(f"only {len(P)} scan points inside the region of interest; check --roi and --units")
    spacing = point_spacing(P)
    # 2. Support plane removal.
    origin = None if cfg.sensor_origin_m is None else np.array(cfg.sensor_origin_m)
    if cfg.remove_plane:
        plane, on_plane = fit_plane_ransac(P, cfg.plane_threshold_m, cfg.plane_iterations, rng)
        P = P[~on_plane]
        n_up = plane[:3] * np.sign(np.median(P @ plane[:3] + plane[3]) or 1.0)  # towards the objects
        if origin is None:
            origin = P.mean(0) + 3.0 * n_up
    if origin is None:
        origin = P.mean(0) + np.array([0.0, 0.0, 3.0])
    # 3. Euclidean clusters of a plausible size.
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh_vertices), o3d.utility.Vector3iVector(mesh_faces))
    mesh.compute_triangle_normals()
    o3d.utility.random.seed(int(rng.integers(2**31)))
    model = mesh.sample_points_uniformly(cfg.model_points, use_triangle_normal=True)
    M = np.asarray(model.points)
    model_extent = float(np.linalg.norm(M.max(0) - M.min(0)))
    clusters = euclidean_clusters(P, cfg.cluster_distance_m or 2.5 * spacing, cfg.min_cluster_points)
    verify = cfg.verify_m or max(0.75 * spacing, 0.004)
    tree_model = cKDTree(M)
    candidates = []
    best = None
    R_hyp = Rotation.random(cfg.rotations, random_state=int(rng.integers(2**31))).as_matrix()
    for ci, idx in enumerate(clusters):
        C = P[idx]
        extent = float(np.linalg.norm(C.max(0) - C.min(0)))
        if not (cfg.size_ratio[0] * model_extent <= extent <= cfg.size_ratio[1] * model_extent):
            candidates.append({"cluster": ci, "points": len(idx), "extent_m": extent, "rejected": "size"})
            continue
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(C))
        top = None
        # 4. Rotation hypotheses, centroids aligned, coarse-to-fine ICP (scan -> model).
        for R in R_hyp:
            T_model_scene = spatial.invert(spatial.transform_from(R, C.mean(0) - R @ M.mean(0)))
            r = reg.registration_icp(src, model, 3 * verify, T_model_scene, reg.TransformationEstimationPointToPlane(),
                                     reg.ICPConvergenceCriteria(max_iteration=20))
            r = reg.registration_icp(src, model, verify, r.transformation, reg.TransformationEstimationPointToPlane(),
                                     reg.ICPConvergenceCriteria(max_iteration=30))
            score = r.fitness - r.inlier_rmse / verify
            if top is None or score > top[0]:
                top = (score, np.asarray(r.transformation))
        T_scene_model = spatial.invert(top[1])
        # 5. Verify: support, RMS, overlap of the sensor-facing side.
        d, _ = tree_model.query(spatial.apply(top[1], C))
        support = float(np.mean(d < verify))
        rmse = float(np.sqrt(np.mean(d[d < verify] ** 2))) if support > 0 else float("inf")
        vis = _visible_model_points(np.asarray(mesh_vertices), np.asarray(mesh_faces), T_scene_model,
                                    origin, spatial.apply(T_scene_model, M))
        dv, _ = cKDTree(C).query(vis) if len(vis) else (np.array([np.inf]), None)
        overlap = float(np.mean(dv < max(verify, spacing)))
        cand = {"cluster": ci, "points": len(idx), "extent_m": extent, "support": support, "rmse_m": rmse,
                "overlap": overlap}
        candidates.append(cand)
        ok = support >= cfg.min_support and overlap >= cfg.min_overlap and rmse <= cfg.max_rmse_m
        key = (ok, support + overlap)
        if best is None or key > best[0]:
            best = (key, T_scene_model, support, rmse, overlap, len(idx), ok)
    if best is None:
        raise PerceptionError(f"no cluster of the scan has the model's size ({model_extent * 1e3:.0f} mm across); "
                              f"{len(clusters)} clusters found - check --units and --roi")
    _, T, support, rmse, overlap, n, ok = best
    verdict = ("found" if ok else
               f"not found: best candidate has support {support:.2f} (need {cfg.min_support}), overlap "
               f"{overlap:.2f} (need {cfg.min_overlap}), rmse {rmse * 1e3:.1f} mm (max {cfg.max_rmse_m * 1e3:.1f})")
    return MatchResult(ok, T, support, rmse, overlap, n, verdict, candidates)
