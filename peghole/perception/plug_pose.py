"""6D pose of workpiece B from its segmented points (seed 002 section 3.2).

Pipeline on the camera-frame points of the mask: points near the known table plane removed,
statistical outlier removal (eq. 5), voxel-grid down-sampling to voxel centroids (eq. 6,
Open3D's ``voxel_down_sample``), FPFH features (Open3D), coarse registration by SAC-IA
(Rusu et al. 2009, implemented here on Open3D's features: samples at least ``min_sample_dist``
apart, each matched to a random one of its ``k_similar`` nearest FPFH neighbours in the model,
Kabsch, Huber-penalised nearest-neighbour error, best of ``iterations``) or by Open3D's
feature-matching RANSAC (mutual-filter off, edge-length and distance checkers: a different
algorithm; the default, see docs/architecture.md), then ICP (Open3D, k-d tree): a coarse
point-to-plane ICP of each hypothesis and of its turns about B's axis (symmetry hops) on the
coarse clouds, and a fine point-to-plane ICP of the fine scene cloud on the dense model (eq. 8
is point-to-point, which stalls on B; ``fine_icp``). For speed the fine voxel grid runs before
the SOR (the SOR sees voxel centroids, a third of the points) and each ICP stops at a relative
change of ``icp_relative``. A final fitness below ``retry_below_fitness`` re-runs the coarse
stage with the next seed and the other coarse method (``retry_other_method``).

``pipeline='seed'`` (issue #22) runs seed 002's sec. 3.2 as published instead: the SOR of eq. 5
literally (two-sided, 1 sigma) on the raw segmented points, *then* the voxel grid (eq. 6), FPFH,
SAC-IA (its best sample, no hypotheses, hops or retries) and one point-to-point ICP (eq. 8) of
the fine cloud on the dense model (k-d tree). The seed states no k, voxel sizes, SAC-IA counts
or ICP distance: those are ours (k 20, 1.5 / 0.5 mm, 1000 samples), the ICP's reach 5 mm (the
SAC-IA result's error where it succeeds) and 100 iterations (``seed_as_published``).

Registration maps scene -> model (every scene point has its correspondence on the full model
surface); the result is inverted to T_cam_part.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from peghole import spatial
from peghole.errors import PerceptionError
from peghole.perception.registration import estimate_normals, fpfh_features, icp_o3d, kabsch_batch, ransac_on_features


class PoseConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    pipeline: Literal["ours", "seed"] = Field("ours", description="seed: seed 002 sec. 3.2 as published "
                                              "(module docstring; the other fields are then replaced by "
                                              "seed_as_published's)")
    sor_before_voxel: bool = Field(False, description="eq. 5 on the raw points before the voxel grid (the seed's "
                                   "order); False: on the fine voxel centroids (a third of the k-NN work)")
    table_margin_m: float = Field(0.0015, ge=0.0, description="drop points this close to the table plane")
    sor_neighbors: int = Field(20, ge=2)
    sor_std_ratio: float = Field(2.0, gt=0)
    sor_two_sided: bool = Field(False, description="eq. 5 literally (also drops the densest points); off: "
                                "only the upper bound, as PCL/Open3D")
    voxel_m: float = Field(0.0015, gt=0, description="coarse stage voxel (FPFH, SAC-IA / RANSAC, coarse ICP)")
    fine_voxel_m: float = Field(0.0005, gt=0, description="fine stage voxel of the scene (taken before the SOR)")
    fpfh_radius_m: float = Field(0.0075, gt=0)
    normal_radius_m: float = Field(0.003, gt=0)
    method: Literal["sac_ia", "ransac"] = Field("ransac", description="coarse registration; RANSAC (Open3D) is the "
                                                 "default: no half-turn flips where SAC-IA had some (docs)")
    iterations: int = Field(1000, ge=10, description="SAC-IA samples")
    hypotheses: int = Field(5, ge=1, description="best SAC-IA results refined by a coarse ICP each")
    samples: int = Field(3, ge=3)
    k_similar: int = Field(5, ge=1)
    min_sample_dist_m: float = Field(0.008, ge=0)
    huber_m: float = Field(0.002, gt=0, description="Huber threshold t_e of the SAC-IA error metric")
    score_points: int = Field(150, ge=20)
    ransac_iterations: int = Field(20000, ge=100, description="Open3D RANSAC max iterations")
    ransac_confidence: float = Field(0.999, gt=0, lt=1)
    icp_distances_m: tuple[float, ...] = Field((0.003, 0.001), description="max correspondence distance of the "
                                               "coarse ICP (coarse clouds), then of each fine ICP (fine scene, "
                                               "dense model)")
    icp_iterations: int = Field(30, ge=1, description="per ICP stage; each stops earlier at icp_relative")
    icp_relative: float = Field(1e-6, gt=0, description="relative fitness / RMSE change that ends an ICP")
    hop_deg: tuple[float, ...] = Field((90.0, 180.0, 270.0), description="turns of the best coarse result about "
                                       "the part's approach axis, each re-fitted (symmetry hops)")
    hop_iterations: int = Field(15, ge=1, description="coarse ICP iterations of each hop")
    coarse_icp: Literal["point_to_point", "point_to_plane", "none"] = Field("point_to_plane", description="ICP "
                                                                            "of the coarse hypotheses and hops; none: "
                                                                            "the coarse result goes to the fine ICP")
    fine_icp: Literal["point_to_point", "point_to_plane"] = Field("point_to_plane", description="eq. 8 is "
                                                                  "point-to-point; it stalls at 0.3-11 deg on B")
    retry_below_fitness: float = Field(0.95, ge=0, le=1, description="a final fitness below this (a flipped or "
                                       "slid fit) re-runs the coarse stage with the next seed")
    retries: int = Field(1, ge=0)
    retry_other_method: bool = Field(True, description="a retry runs the other coarse method (RANSAC <-> SAC-IA): "
                                     "with a D435's noise at its density RANSAC failed twice on the same scene "
                                     "(fitness 0.38-0.43, seeds 1017 and 1043) where SAC-IA landed (0.97-0.98)")
    model_points: int = Field(40000, ge=1000)
    seed: int = 0

    def effective(self) -> "PoseConfig":
        """The configuration that runs: itself, or seed_as_published() for pipeline 'seed'."""
        return self if self.pipeline == "ours" else seed_as_published(self.seed, self.table_margin_m)


def seed_as_published(seed: int = 0, table_margin_m: float = 0.0015) -> PoseConfig:
    """Seed 002 sec. 3.2 as published (module docstring): SOR eq. 5 two-sided at 1 sigma on the raw
    points, voxel grid, FPFH, SAC-IA's best sample, one point-to-point ICP (eq. 8)."""
    return PoseConfig(pipeline="ours", sor_before_voxel=True, sor_two_sided=True, sor_std_ratio=1.0,
                      method="sac_ia", hypotheses=1, hop_deg=(), retries=0, coarse_icp="none",
                      fine_icp="point_to_point", icp_distances_m=(0.005,), icp_iterations=100, seed=seed,
                      table_margin_m=table_margin_m)


@dataclass
class PoseResult:
    T_cam_part: np.ndarray
    T_cam_part_coarse: np.ndarray
    fitness: float  # share of scene points within the last ICP distance of the model
    rmse_m: float
    n_points: dict
    timings_s: dict = field(default_factory=dict)


def statistical_outlier_removal(points: np.ndarray, k: int, std_ratio: float, two_sided: bool = False) -> np.ndarray:
    """Boolean keep mask of eq. 5: the mean distance d of each point to its k nearest neighbours
    within mu_k + std_ratio sigma_k (and above mu_k - std_ratio sigma_k when ``two_sided``)."""
    if len(points) <= k:
        return np.ones(len(points), bool)
    dist, _ = cKDTree(points).query(points, k=k + 1)
    d = dist[:, 1:].mean(axis=1)
    mu, sigma = d.mean(), d.std()
    keep = d <= mu + std_ratio * sigma
    if two_sided:
        keep &= d >= mu - std_ratio * sigma
    return keep


def _pcd(points: np.ndarray, normals: np.ndarray | None = None):
    import open3d as o3d

    p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if normals is not None:
        p.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return p


def _normals_and_fpfh(pcd, cfg: PoseConfig):
    """FPFH of ``pcd`` as an (N, 33) array and an open3d Feature; normals (towards the camera at
    the origin) are estimated first where the cloud has none."""
    if not pcd.has_normals():
        estimate_normals(pcd, cfg.normal_radius_m, 30, np.zeros(3))
    f = fpfh_features(pcd, cfg.fpfh_radius_m)
    return np.asarray(f.data).T.copy(), f


@lru_cache(maxsize=4)
def _model(workpiece_name: str, n: int, voxel: float, fpfh_radius: float, normal_radius: float):
    """Model clouds of a built-in part: dense (ICP target) and coarse (FPFH), part frame; faces
    that look away from the part's approach side by more than 60 deg are left out (never seen)."""
    from peghole.cad import load_workpiece

    wp = load_workpiece(workpiece_name)
    pts, fi = wp.mesh.sample(n * 2, return_index=True, seed=0) if _sample_has_seed() else _sample(wp.mesh, n * 2)
    nrm = wp.mesh.face_normals[fi]
    keep = nrm @ wp.approach > -0.5
    pts, nrm = pts[keep][:n], nrm[keep][:n]
    dense = _pcd(pts, nrm)
    coarse = dense.voxel_down_sample(voxel)
    cfg = PoseConfig(fpfh_radius_m=fpfh_radius, normal_radius_m=normal_radius)
    feat, _ = _normals_and_fpfh(coarse, cfg)
    return dense, coarse, feat, np.asarray(wp.approach, float)


def _sample_has_seed() -> bool:
    import inspect

    import trimesh

    return "seed" in inspect.signature(trimesh.sample.sample_surface).parameters


def _sample(mesh, n):
    import trimesh

    return trimesh.sample.sample_surface(mesh, n)


def sac_ia(src: np.ndarray, src_feat: np.ndarray, tgt: np.ndarray, tgt_feat: np.ndarray, cfg: PoseConfig,
           rng: np.random.Generator, top: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """SAC-IA (Rusu et al. 2009, sec. IV): the ``top`` best T_tgt_src (top, 4, 4), best first,
    and their mean Huber errors."""
    if len(src) < cfg.samples or len(tgt) < cfg.samples:
        raise PerceptionError(f"SAC-IA needs at least {cfg.samples} points on each side, got {len(src)} and {len(tgt)}")
    _, similar = cKDTree(tgt_feat).query(src_feat, k=cfg.k_similar)
    similar = similar.reshape(len(src), -1)
    tree = cKDTree(tgt)
    score_idx = rng.choice(len(src), size=min(cfg.score_points, len(src)), replace=False)
    S = src[score_idx]
    M, s = cfg.iterations, cfg.samples
    # samples: s distinct source points pairwise >= min_sample_dist apart (rejection, vectorised)
    picks = np.stack([rng.choice(len(src), size=s, replace=False) for _ in range(M)])
    P = src[picks]
    dmin = np.min([np.linalg.norm(P[:, i] - P[:, j], axis=1) for i in range(s) for j in range(i + 1, s)], axis=0)
    ok = dmin >= cfg.min_sample_dist_m
    picks = picks[ok]
    if not len(picks):
        raise PerceptionError("SAC-IA found no sample points far enough apart; lower min_sample_dist_m")
    choice = rng.integers(0, similar.shape[1], size=picks.shape)
    Q = tgt[similar[picks, choice]]
    T = kabsch_batch(src[picks], Q)
    L = np.empty(len(T))
    t = cfg.huber_m
    for c in range(0, len(T), 256):
        Tc = T[c:c + 256]
        moved = np.einsum("mij,nj->mni", Tc[:, :3, :3], S) + Tc[:, None, :3, 3]
        e, _ = tree.query(moved.reshape(-1, 3))
        e = e.reshape(len(Tc), -1)
        L[c:c + 256] = np.where(e <= t, 0.5 * e**2, 0.5 * t * (2 * e - t)).mean(axis=1)
    order = np.argsort(L)[:top]
    return T[order], L[order]


def estimate_pose(points_cam: np.ndarray, cfg: PoseConfig | None = None, workpiece: str = "plug_b",
                  table_plane_cam: np.ndarray | None = None) -> PoseResult:
    """T_cam_part of ``workpiece`` from its (N, 3) camera-frame points (metres);
    ``table_plane_cam`` (4,) = (n, d) with n.p + d = height above the table, camera frame."""
    import open3d as o3d

    cfg = (cfg or PoseConfig()).effective()
    t = {}
    t0 = time.perf_counter()
    pts = np.asarray(points_cam, np.float64)
    n0 = len(pts)
    if table_plane_cam is not None:
        pts = pts[pts @ table_plane_cam[:3] + table_plane_cam[3] > cfg.table_margin_m]
    if cfg.sor_before_voxel:  # the seed's order: eq. 5 on the raw points, then the voxel grid (eq. 6)
        keep = statistical_outlier_removal(pts, cfg.sor_neighbors, cfg.sor_std_ratio, cfg.sor_two_sided)
        fine = _pcd(pts[keep]).voxel_down_sample(cfg.fine_voxel_m) if keep.sum() >= 50 else None
    else:
        # voxel grid first (eq. 6 at the fine voxel: ~1/3 of the 1280x1024 returns), then the SOR (eq. 5) on the
        # centroids: the same outliers go for a third of the k-NN work
        fine = _pcd(pts).voxel_down_sample(cfg.fine_voxel_m)
        keep = statistical_outlier_removal(np.asarray(fine.points), cfg.sor_neighbors, cfg.sor_std_ratio,
                                           cfg.sor_two_sided)
    if keep.sum() < 50:
        raise PerceptionError(f"only {keep.sum()} of {n0} segmented points are left after table and outlier removal; "
                              "is workpiece B in view and segmented?")
    if not cfg.sor_before_voxel:
        fine = fine.select_by_index(np.nonzero(keep)[0])
    coarse = fine.voxel_down_sample(cfg.voxel_m)
    t["preprocess"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    dense_m, coarse_m, feat_m, approach = _model(workpiece, cfg.model_points, cfg.voxel_m, cfg.fpfh_radius_m,
                                                 cfg.normal_radius_m)
    feat_s, f_s = _normals_and_fpfh(coarse, cfg)
    t["features"] = time.perf_counter() - t1
    coarse_p2l, fine_p2l = cfg.coarse_icp == "point_to_plane", cfg.fine_icp == "point_to_plane"

    def icp(src, tgt, d, T0, iters, point_to_plane=coarse_p2l):
        r = icp_o3d(src, tgt, T0, d, iters, cfg.icp_relative, point_to_plane)
        return r, (round(r.fitness, 3), -r.inlier_rmse)

    t["coarse"] = t["icp"] = 0.0
    out = None
    # the clouds and features are computed once; a retry re-runs only the coarse stage and the ICPs
    for attempt in range(cfg.retries + 1):
        seed = cfg.seed + attempt
        t1 = time.perf_counter()
        method = cfg.method
        if attempt % 2 and cfg.retry_other_method:  # a retry: the other coarse method (its own failure modes)
            method = "ransac" if cfg.method == "sac_ia" else "sac_ia"
        if method == "sac_ia":
            cands, _ = sac_ia(np.asarray(coarse.points), feat_s, np.asarray(coarse_m.points), feat_m, cfg,
                              np.random.default_rng(seed), top=cfg.hypotheses)
        else:
            f_m = o3d.pipelines.registration.Feature()
            f_m.data = feat_m.T.copy()
            d = 1.5 * cfg.voxel_m
            cands = np.asarray(ransac_on_features(coarse, coarse_m, f_s, f_m, d, cfg.ransac_iterations,
                                                  cfg.ransac_confidence, mutual_filter=False,
                                                  seed=seed).transformation)[None]
        t["coarse"] += time.perf_counter() - t1
        t1 = time.perf_counter()
        # each coarse hypothesis gets a coarse ICP; the best fitness (then RMSE) goes on to the fine stages
        best = None
        for T0 in cands:
            if cfg.coarse_icp == "none":  # the coarse result goes straight to the fine ICP (the seed)
                best = best or ((0.0, 0.0), np.asarray(T0), T0)
                continue
            r, key = icp(coarse, coarse_m, cfg.icp_distances_m[0], T0, cfg.icp_iterations)
            if best is None or key > best[0]:
                best = (key, np.asarray(r.transformation), T0)
        # near-symmetric parts (B's housing under a half turn): hop the winner about the approach axis
        T_win = best[1]
        for ang in cfg.hop_deg:
            Rz = spatial.transform_from(spatial.rotvec_to_matrix(np.radians(ang) * approach))
            r, key = icp(coarse, coarse_m, cfg.icp_distances_m[0], Rz @ T_win, cfg.hop_iterations)
            if key > best[0]:
                best = (key, np.asarray(r.transformation), best[2])
        T_part_cam, T_coarse = best[1], best[2]
        res = None
        for d in cfg.icp_distances_m[1:] or cfg.icp_distances_m[:1]:
            res, _ = icp(fine, dense_m, d, T_part_cam, cfg.icp_iterations, fine_p2l)
            T_part_cam = np.asarray(res.transformation)
        t["icp"] += time.perf_counter() - t1
        if out is None or res.fitness > out.fitness:
            out = PoseResult(spatial.invert(T_part_cam), spatial.invert(T_coarse), float(res.fitness),
                             float(res.inlier_rmse), {"segmented": n0, "above_table": len(pts),
                                                      "after_filters": int(keep.sum()), "coarse": len(coarse.points),
                                                      "fine": len(fine.points)}, t)
        out.n_points["retries"] = attempt
        if out.fitness >= cfg.retry_below_fitness:
            break
    t["total"] = time.perf_counter() - t0
    return out


def table_plane_in_camera(T_base_cam: np.ndarray, table_z_m: float = 0.0) -> np.ndarray:
    """(n, d) of the table plane z = table_z in the camera frame, n towards the camera side."""
    n_cam = T_base_cam[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    p_cam = spatial.apply(spatial.invert(T_base_cam), np.array([[0.0, 0.0, table_z_m]]))[0]
    return np.r_[n_cam, -n_cam @ p_cam]
