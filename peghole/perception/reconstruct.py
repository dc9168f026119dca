"""Multiway reconstruction (seed 000 sec. 3.1, eq. 2-7).

Each view is voxel-downsampled first (``voxel_m``) and its normals estimated once; pairwise
point-to-plane ICP (``registration.icp_point_to_plane_o3d``, eq. 3-5) runs on those downsampled
views, started from the robot's camera poses (odometry edges i -> i+1 and loop closures i -> i+k), the pairs in parallel threads (Open3D's
ICP releases the GIL). A pose graph is optimised with a line process (Open3D's implementation
of Choi et al., the seed's ref. [27]); each edge is weighted by its pair's own ICP information
matrix and measured residual (``edge_weight="measured"``: Σ JᵀJ of the point-to-plane residuals
over the correspondences over their RMS², so a pair that slides along a plane is weak only along
the plane), or by Open3D's point-to-point information over one constant noise for every pair
(``"constant"``, ``icp_noise_m``: isotropic in translation whatever the surface). The optimised
graph is tied to *all* n robot poses (not only view 0), and the views merged (eq. 7) on a voxel grid with a point
cap, so the merged cloud's memory is bounded whatever the views hold.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from peghole import spatial
from peghole.config import ReconstructConfig
from peghole.errors import RegistrationError
from peghole.perception.registration import estimate_normals, icp_point_to_plane_o3d, kabsch


@dataclass
class PairResult:
    """Pairwise ICP of view ``source`` onto view ``target``: T maps source camera -> target camera."""

    source: int
    target: int
    T: np.ndarray
    fitness: float
    rmse: float  # RMS of the point-to-plane residuals at the correspondences (m)
    correspondences: int
    # (6, 6) Σ JᵀJ over the correspondences, unit noise, Open3D's order: of the point-to-plane
    # residuals for edge_weight "measured", Open3D's point-to-point ones for "constant"
    information: np.ndarray


@dataclass
class Reconstruction:
    cloud: object  # open3d.geometry.PointCloud, base frame (no normals)
    T_base_cam: list[np.ndarray]  # refined camera poses
    edges: list[tuple[int, int, float, float]]  # (source, target, fitness, inlier rmse)
    pairs: list[PairResult] = field(default_factory=list)
    merge_voxel_m: float = 0.0  # the voxel the merged cloud was taken at (coarser than the config's when capped)
    timings_s: dict = field(default_factory=dict)
    labels: np.ndarray | None = None  # (N,) the view each merged point came from
    table_z: float | None = None  # the table height (base z, m) the scene was cut at: given or fitted
    depth_quantile: float | None = None  # the share of each view's depth the kept alignment registered (None: all)


def information_from_correspondences(target_points: np.ndarray, correspondences: np.ndarray) -> np.ndarray:
    """(6, 6) Σ JᵀJ of the point-to-point residuals at the corresponding target points, in
    Open3D's order (rotation, translation) - what get_information_matrix_from_point_clouds
    returns, from the correspondences ICP already found (no second KD-tree search)."""
    q = np.asarray(target_points)[np.asarray(correspondences)[:, 1]]
    n = len(q)
    J = np.zeros((n, 3, 6))
    x, y, z = q[:, 0], q[:, 1], q[:, 2]
    J[:, 0, 1], J[:, 0, 2], J[:, 0, 3] = z, -y, 1.0
    J[:, 1, 0], J[:, 1, 2], J[:, 1, 4] = -z, x, 1.0
    J[:, 2, 0], J[:, 2, 1], J[:, 2, 5] = y, -x, 1.0
    return np.einsum("nki,nkj->ij", J, J)


def information_point_to_plane(target_points: np.ndarray, target_normals: np.ndarray,
                               correspondences: np.ndarray) -> np.ndarray:
    """(6, 6) Σ JᵀJ of the point-to-plane residuals r = n·(ω × q + t) at the corresponding target
    points q (normals n), in Open3D's order (rotation ω, translation t): J = [q × n, n] (eq. 3
    linearised about the ICP result). Points on one plane leave the in-plane translations and the
    turn about the normal with no information, as they leave ICP with nothing to hold them."""
    k = np.asarray(correspondences)[:, 1]
    q, n = np.asarray(target_points)[k], np.asarray(target_normals)[k]
    J = np.hstack([np.cross(q, n), n])
    return J.T @ J


def edge_information(pair: PairResult, cfg: ReconstructConfig) -> np.ndarray:
    """The pose-graph information of a pair (module docstring): its point-to-plane Σ JᵀJ over the
    measured residual variance (``measured``, the RMS floored at ``icp_rmse_floor_m`` and inflated
    by ``icp_correlation``: neighbouring correspondences share their error), or Open3D's
    point-to-point Σ JᵀJ over one constant noise (``constant``)."""
    if cfg.edge_weight == "constant":
        return pair.information / cfg.icp_noise_m**2
    sigma = max(pair.rmse, cfg.icp_rmse_floor_m)
    return pair.information / (sigma**2 * cfg.icp_correlation)


def fit_poses_rigidly(T_src: list[np.ndarray], T_dst: list[np.ndarray], depth: float = 0.5) -> np.ndarray:
    """The rigid T (dst <- src frame) that best maps the cameras T_src onto T_dst: a Kabsch fit
    of points on a square at working distance in front of every camera, so the fit weights the
    poses as the scene sees them."""
    probe = np.array([[0, 0, 0], [0, 0, depth], [0.15, 0, depth], [0, 0.15, depth], [-0.15, 0, depth], [0, -0.15, depth]])
    A = np.vstack([spatial.apply(T, probe) for T in T_src])
    B = np.vstack([spatial.apply(T, probe) for T in T_dst])
    return kabsch(A, B)


def prepare_view(pcd, cfg: ReconstructConfig) -> list:
    """One view's ICP pyramid, built once: one cloud per pass of ``icp_max_corr_m``, each on a
    voxel grid with its normals towards the camera. The finest grid is ``voxel_m``, coarsened
    until the view holds at most ``icp_max_points`` (the voxel budget); a wide pass runs on a
    grid of at least its correspondence distance / ``corr_per_voxel`` (it needs no fine points).
    Points beyond ``max_depth_m`` (camera z), or beyond the view's ``max_depth_quantile`` of
    depth, are left out."""
    import open3d as o3d

    from peghole.perception.scan_guard import voxel_downsample

    P = np.asarray(pcd.points)
    if cfg.max_depth_m is not None:
        P = P[P[:, 2] <= cfg.max_depth_m]
    if cfg.max_depth_quantile is not None and len(P):
        P = P[P[:, 2] <= np.quantile(P[:, 2], cfg.max_depth_quantile)]
    v = cfg.voxel_m
    fine = voxel_downsample(P, v)
    while len(fine) > cfg.icp_max_points:
        v *= max(1.1, np.sqrt(len(fine) / cfg.icp_max_points))  # a surface's cells grow as 1 / voxel²
        fine = voxel_downsample(P, v)
    levels: dict[float, object] = {}
    out = []
    for d in cfg.icp_max_corr_m:
        vk = max(v, d / cfg.corr_per_voxel)
        key = round(vk, 9)
        if key not in levels:
            down = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fine if vk == v else voxel_downsample(fine, vk)))
            estimate_normals(down, max(cfg.normal_radius_m, 2.5 * vk), cfg.normal_max_nn, np.zeros(3))
            levels[key] = down
        out.append(levels[key])
    return out


def view_pairs(n: int, gap: int) -> list[tuple[int, int]]:
    """(target i, source j) for j = i + 1 .. i + gap: odometry and loop-closure pairs."""
    return [(i, i + k) for i in range(n) for k in range(1, gap + 1) if i + k < n]


def register_pair(i: int, j: int, views: list, T_base_cam_robot: list[np.ndarray], cfg: ReconstructConfig,
                  T_init: np.ndarray | None = None, first_pass: int = 0) -> PairResult:
    """ICP of view j (source) onto view i (target), from the robot's relative pose (or ``T_init``,
    then from pass ``first_pass`` of ``icp_max_corr_m`` on)."""
    if T_init is None:
        T_init = spatial.invert(T_base_cam_robot[i]) @ T_base_cam_robot[j]
    k = first_pass
    res = icp_point_to_plane_o3d(views[j][k:], views[i][k:], T_init, cfg.icp_max_corr_m[k:], cfg.icp_iterations,
                                 cfg.icp_method)
    corr = np.asarray(res.correspondence_set)
    T = np.asarray(res.transformation).copy()
    if len(corr) < 6:
        return PairResult(j, i, T, float(res.fitness), float("inf"), len(corr), np.zeros((6, 6)))
    tgt = views[i][-1]
    info = (information_point_to_plane(np.asarray(tgt.points), np.asarray(tgt.normals), corr)
            if cfg.edge_weight == "measured" else information_from_correspondences(np.asarray(tgt.points), corr))
    # The measured residual: point-to-plane distances at the correspondences (the point-to-point
    # inlier RMS is dominated by the voxel spacing, not by the fit).
    p_src = spatial.apply(T, np.asarray(views[j][-1].points)[corr[:, 0]])
    r = np.sum((p_src - np.asarray(tgt.points)[corr[:, 1]]) * np.asarray(tgt.normals)[corr[:, 1]], axis=1)
    return PairResult(j, i, T, float(res.fitness), float(np.sqrt(np.mean(r**2))), len(corr), info)


def register_odometry(views: list, T_base_cam_robot: list[np.ndarray], cfg: ReconstructConfig) -> list[PairResult]:
    """The odometry pairs i -> i + 1, from the robot's relative poses, in ``cfg.workers`` threads."""
    return _run_pairs([(i, i + 1, views, T_base_cam_robot, cfg) for i in range(len(views) - 1)], cfg)


def register_loops(views: list, T_base_cam_robot: list[np.ndarray], cfg: ReconstructConfig,
                   odometry: list[PairResult]) -> list[PairResult]:
    """The loop closures i -> i + 2 .. i + gap. With ``loop_closure_init="odometry"`` they start
    from the chained odometry results and skip the coarsest pass (they start close already);
    with ``"robot"`` from the robot's relative poses."""
    pairs = [(i, j) for i, j in view_pairs(len(views), cfg.loop_closure_gap) if j > i + 1]
    if _loops_from_robot(cfg):
        return _run_pairs([(i, j, views, T_base_cam_robot, cfg) for i, j in pairs], cfg)
    step = {p.target: p.T for p in odometry}  # T_i_(i+1)

    def chained(i: int, j: int) -> np.ndarray:
        T = np.eye(4)
        for k in range(i, j):
            T = T @ step[k]
        return T

    return _run_pairs([(i, j, views, T_base_cam_robot, cfg, chained(i, j), 1) for i, j in pairs], cfg)


def _run_pairs(jobs: list[tuple], cfg: ReconstructConfig) -> list[PairResult]:
    """``register_pair`` on every job, in ``cfg.workers`` threads (0 = one per core)."""
    workers = min(cfg.workers or os.cpu_count() or 1, len(jobs))
    if workers <= 1:
        return [register_pair(*a) for a in jobs]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda a: register_pair(*a), jobs))


def _loops_from_robot(cfg: ReconstructConfig) -> bool:
    """Do the loop closures start from the robot's poses (every pass) rather than the chained odometry?"""
    return cfg.loop_closure_init == "robot" or len(cfg.icp_max_corr_m) < 2


def _in_pair_order(results: list[PairResult], cfg: ReconstructConfig) -> list[PairResult]:
    """Loop closures from the robot's poses: the pairs in ``view_pairs`` order (the order the pose
    graph has always had its edges in: the same optimum to the last bit)."""
    if _loops_from_robot(cfg):
        return sorted(results, key=lambda p: (p.target, p.source))
    return results


def pair_inconsistency(pairs: list[PairResult], T_base_cam_robot: list[np.ndarray], cfg: ReconstructConfig) -> float:
    """The largest move of a pair's ICP result from the robot's relative pose, in units of that
    relative pose's stated accuracy (√2 × robot_sigma_m / _deg: two independent pose errors)."""
    T_rel = [spatial.invert(T_base_cam_robot[p.target]) @ T_base_cam_robot[p.source] for p in pairs]
    s = np.sqrt(2.0)
    return _worst_move([p.T for p in pairs], T_rel, s * cfg.robot_sigma_m, s * cfg.robot_sigma_deg)


def pose_inconsistency(T_in: list[np.ndarray], T_out: list[np.ndarray], cfg: ReconstructConfig) -> float:
    """The largest move of a view (refined against input) in units of the stated input accuracy:
    max over views of max(translation / robot_sigma_m, rotation / robot_sigma_deg)."""
    return _worst_move(T_in, T_out, cfg.robot_sigma_m, cfg.robot_sigma_deg)


def _worst_move(T_a: list[np.ndarray], T_b: list[np.ndarray], sigma_m: float, sigma_deg: float) -> float:
    """max over the pose pairs of max(translation / sigma_m, rotation / sigma_deg) between them (0 for none)."""
    worst = 0.0
    for a, b in zip(T_a, T_b):
        dt, dr = spatial.pose_error(a, b)
        worst = max(worst, dt / sigma_m, float(np.degrees(dr)) / sigma_deg)
    return worst


def voxel_for_cap(points: np.ndarray, voxel: float, max_points: int, fill: float = 0.97) -> float:
    """A voxel (≥ ``voxel``) whose grid holds about ``fill`` × ``max_points`` cells, found on an eighth
    of space: the points of one in eight blocks of 64 voxels (a hash of the block index), whose
    cell count at a voxel, scaled by the share of points they hold, predicts the whole cloud's
    (cells add up over space; a random eighth of the *points* would thin the sampling and count
    wrong). A secant on log count against log voxel, a few tries on ~1/8 of the points."""
    from peghole.perception.scan_guard import voxel_downsample

    P = np.asarray(points, dtype=np.float64)
    block = np.floor((P - P.min(0)) / (64.0 * voxel)).astype(np.int64)
    pick = ((block[:, 0] * 73856093) ^ (block[:, 1] * 19349663) ^ (block[:, 2] * 83492791)) % 8 == 0
    if pick.sum() < 1000:
        return voxel
    sub, scale = P[pick], len(P) / float(pick.sum())
    target = fill * max_points

    def count(v: float) -> float:
        return scale * len(voxel_downsample(sub, v))

    v0, n0 = voxel, count(voxel)
    if n0 <= target:
        return voxel
    v1 = v0 * (n0 / target) ** 0.5  # a surface's cells go as 1 / voxel²: the first step
    for _ in range(6):
        n1 = count(v1)
        if abs(n1 - target) < 0.01 * target or n1 == n0:
            break
        v0, n0, v1 = v1, n1, v1 * (n1 / target) ** (1.0 / _count_exponent(v0, n0, v1, n1))
    return float(max(voxel, v1))


def _count_exponent(v0: float, n0: int, v1: float, n1: int) -> float:
    """a in cells ~ voxel^-a, measured from two counts (n0 at v0, n1 at v1), within [0.3, 3]."""
    return float(np.clip(np.log(n0 / n1) / np.log(v1 / v0), 0.3, 3.0))


def merge_views(clouds_cam: list, T_base_cam: list[np.ndarray], voxel_m: float, max_points: int):
    """The views in the base frame on one voxel grid: each view downsampled first (so the union
    never holds every raw point), the grid coarsened until at most ``max_points`` remain (a
    warning; the voxel first chosen on an eighth of space, ``voxel_for_cap``, so a cloud over the
    cap is usually merged in one pass). Returns ((N, 3) points, (N,) the view each point came
    from, the voxel used)."""
    from peghole.perception.scan_guard import voxel_downsample, warn

    v = voxel_m
    per_view = sum(len(c.points) for c in clouds_cam) > 4 * max_points  # else the union, as the seed does
    union = None if per_view else [spatial.apply(T, np.asarray(c.points)) for c, T in zip(clouds_cam, T_base_cam)]
    labels_union = None if per_view else np.concatenate([np.full(len(p), i) for i, p in enumerate(union)])
    if union is not None:
        union = np.vstack(union)
        if len(union) > max_points:
            v = voxel_for_cap(union, voxel_m, max_points)
    tried: list[tuple[float, int]] = []
    while True:
        if union is not None:
            P, labels = voxel_downsample(union, v, labels_union)
        else:
            parts = [spatial.apply(T, voxel_downsample(np.asarray(c.points), v))
                     for c, T in zip(clouds_cam, T_base_cam)]
            labels = np.concatenate([np.full(len(p), i) for i, p in enumerate(parts)])
            P, labels = voxel_downsample(np.vstack(parts), v, labels)
        if len(P) <= max_points:
            break
        tried.append((v, len(P)))
        # points ~ voxel^-a: a = 2 for a surface sampled finer than the voxel; measured from the
        # last two tries once there are two (near the sampling density a falls towards 0.5)
        a = _count_exponent(*tried[-2], *tried[-1]) if len(tried) > 1 else 2.0
        v *= max(1.05, 1.02 * (len(P) / max_points) ** (1.0 / a))
    if v != voxel_m:
        warn(f"the merged cloud would hold more than {max_points} points at {voxel_m * 1e3:.1f} mm: merged at "
             f"{v * 1e3:.1f} mm instead ({len(P)} points; raise reconstruct.max_merged_points)")
    return P, labels, v


class _Pyramids:
    """Every view's ICP pyramid (``prepare_view``), each built when a pair first needs it (so an
    alignment given up after its first pairs has not prepared every view); indexable like the
    list of pyramids, safe to share between the pair threads."""

    def __init__(self, clouds_cam: list, cfg: ReconstructConfig) -> None:
        import threading

        self.clouds, self.cfg = clouds_cam, cfg
        self.views: list = [None] * len(clouds_cam)
        self._locks = [threading.Lock() for _ in clouds_cam]
        self._seconds = [0.0] * len(clouds_cam)

    def __len__(self) -> int:
        return len(self.views)

    def __getitem__(self, i: int) -> list:
        import time

        with self._locks[i]:
            if self.views[i] is None:
                t0 = time.perf_counter()
                self.views[i] = prepare_view(self.clouds[i], self.cfg)
                self._seconds[i] = time.perf_counter() - t0
        return self.views[i]

    @property
    def seconds(self) -> float:
        return float(sum(self._seconds))

    def ensure(self, indices) -> list:
        """These views prepared (in ``cfg.workers`` threads); returns the list of pyramids."""
        missing = [i for i in sorted(set(indices)) if self.views[i] is None]
        workers = min(self.cfg.workers or os.cpu_count() or 1, len(missing))
        if workers <= 1:
            for i in missing:
                self[i]
        else:
            with ThreadPoolExecutor(workers) as pool:
                list(pool.map(self.__getitem__, missing))
        return self.views


def _checked_odometry(pyr: _Pyramids, T_base_cam_robot: list[np.ndarray], cfg: ReconstructConfig,
                      stop_above: float, done: list[PairResult] | None = None) -> tuple[list[PairResult], float, bool]:
    """The odometry pairs after ``done``, in ``cfg.workers`` threads, each view prepared when its
    first pair runs; read in order and stopped at the first whose ``pair_inconsistency`` exceeds
    ``stop_above`` (the pairs not yet started are dropped): (pairs, the worst inconsistency, all
    registered)."""
    n = len(pyr)
    pairs = list(done or [])
    worst = pair_inconsistency(pairs, T_base_cam_robot, cfg)
    workers = max(1, min(cfg.workers or os.cpu_count() or 1, n - 1 - len(pairs)))
    with ThreadPoolExecutor(workers) as pool:
        futures = [pool.submit(register_pair, i, i + 1, pyr, T_base_cam_robot, cfg) for i in range(len(pairs), n - 1)]
        for f in futures:
            p = f.result()
            pairs.append(p)
            worst = max(worst, pair_inconsistency([p], T_base_cam_robot, cfg))
            if worst > stop_above:
                for g in futures:
                    g.cancel()
                return pairs, worst, len(pairs) == n - 1
    return pairs, worst, True


def reconstruct(clouds_cam: list, T_base_cam_robot: list[np.ndarray], cfg: ReconstructConfig,
                merge: bool = True) -> Reconstruction:
    """Align the per-view clouds (camera frames) and merge them in the base frame (``merge=False``:
    the poses only; ``merge_reconstruction`` merges later).

    ``cfg.consistency_sigmas`` > 0 checks the result against the input poses' stated accuracy
    (``robot_sigma_m`` / ``_deg``), twice: while the odometry pairs are registered (a pair that
    moves its views by more than this many times the accuracy of their relative pose:
    ``pair_inconsistency``), and on the optimised poses (``pose_inconsistency``). A result that
    contradicts its input is the far, noisy points making ICP slide (a Kinect room: 76 mm on a
    pair, 82-171 mm in the end from 5 mm input); it is redone on each view's nearer
    ``cfg.near_fraction`` of depth and the more consistent of the two kept, with a warning. The first
    check stops at the first pair that contradicts, so a sliding alignment costs a few pairs."""
    import time

    from peghole.perception.scan_guard import warn

    n = len(clouds_cam)
    if n == 0:
        raise RegistrationError("no views to reconstruct")
    t = {}
    t0 = time.perf_counter()
    consistency_sigmas, near_fraction = cfg.consistency_sigmas, cfg.near_fraction
    check = consistency_sigmas > 0 and cfg.max_depth_quantile is None
    near_cfg = cfg.model_copy(update={"max_depth_quantile": near_fraction})
    pyr = _Pyramids(clouds_cam, cfg)
    if not check:  # every view at once, every pair at once
        odometry = register_odometry(pyr.ensure(range(n)), T_base_cam_robot, cfg)
    else:
        odometry, worst, complete = _checked_odometry(pyr, T_base_cam_robot, cfg, consistency_sigmas)
        if worst > consistency_sigmas:
            check = False  # decided here: the optimised poses are not checked again
            near = _Pyramids(clouds_cam, near_cfg)
            odometry_near, worst_near, _ = _checked_odometry(near, T_base_cam_robot, near_cfg, float("inf"))
            if worst_near >= worst and not complete:  # the pairs not yet registered may be worse still
                odometry, worst, _ = _checked_odometry(pyr, T_base_cam_robot, cfg, float("inf"), odometry)
            keep_near = worst_near < worst
            warn(f"pairwise ICP with every point moved a pair of views by {'at least ' * (not complete)}"
                 f"{worst:.1f} x the stated accuracy of their relative pose ({_accuracy(cfg)}): far, noisy points; "
                 f"with the nearer {near_fraction:.0%} of each view {worst_near:.1f} x"
                 + ("; that alignment is kept" if keep_near else "; the first is kept") + _choose_hint())
            if keep_near:
                t["prepare_every_point_summed"] = pyr.seconds
                pyr, odometry, cfg = near, odometry_near, near_cfg
    views = pyr.ensure(range(n))
    results = _in_pair_order(odometry + register_loops(views, T_base_cam_robot, cfg, odometry), cfg)
    # wall time of the views' pyramids and the pairs together (a checked alignment builds each
    # pyramid when its first pair runs); the pyramids' own time summed over the threads beside it
    t["views_and_pairs"] = time.perf_counter() - t0
    t["prepare_summed"] = pyr.seconds
    t0 = time.perf_counter()
    T_opt, edges, kept = optimise_graph(results, T_base_cam_robot, cfg)
    t["graph"] = time.perf_counter() - t0
    rec = Reconstruction(None, T_opt, edges, kept, 0.0, t, depth_quantile=cfg.max_depth_quantile)
    if check:
        worst = pose_inconsistency(T_base_cam_robot, T_opt, cfg)
        if worst > consistency_sigmas:
            near = reconstruct(clouds_cam, T_base_cam_robot, near_cfg, merge=False)
            worst_near = pose_inconsistency(T_base_cam_robot, near.T_base_cam, cfg)
            warn(f"the refinement with every point moved a view by {worst:.1f} x the stated input accuracy "
                 f"({_accuracy(cfg)}): far, noisy points; with the nearer {near_fraction:.0%} of each view "
                 f"{worst_near:.1f} x" + ("; that result is kept" if worst_near < worst else "; the first is kept")
                 + _choose_hint())
            if worst_near < worst:
                near.timings_s |= {"every_point_s": sum(t.values())}
                rec = near
    return merge_reconstruction(rec, clouds_cam, cfg) if merge else rec


def _accuracy(cfg: ReconstructConfig) -> str:
    return f"{cfg.robot_sigma_m * 1e3:.1f} mm / {cfg.robot_sigma_deg:.2f} deg per view"


def _choose_hint() -> str:
    return " (set reconstruct.max_depth_m or max_depth_quantile to choose)"


def optimise_graph(results: list[PairResult], T_base_cam_robot: list[np.ndarray],
                   cfg: ReconstructConfig) -> tuple[list[np.ndarray], list[tuple], list[PairResult]]:
    """The pose graph of the pairs (eq. 6, line process of [27]), anchored as ``cfg.anchor`` says:
    (refined camera poses, the kept edges (source, target, fitness, rmse), the kept pairs)."""
    import open3d as o3d

    from peghole.perception.scan_guard import warn

    reg = o3d.pipelines.registration
    n = len(T_base_cam_robot)
    graph = reg.PoseGraph()
    for T in T_base_cam_robot:  # nodes map camera -> base, initialised at the robot's poses
        graph.nodes.append(reg.PoseGraphNode(np.asarray(T)))
    edges, kept = [], []
    for p in results:
        odometry = p.source - p.target == 1
        if not odometry and p.fitness < cfg.min_overlap:
            continue
        if odometry and p.fitness < 0.1:
            if cfg.anchor != "robot_prior":  # the chain of views would break: nothing ties them together
                raise RegistrationError(f"views {p.target} and {p.source} do not overlap (ICP fitness "
                                        f"{p.fitness:.2f}); plan the scan with more overlap between consecutive views")
            # every view is tied to the robot's pose: the pair is left out, the views keep what
            # their other pairs and the robot say (a small part seen from a few views: zoo:insert:0)
            warn(f"views {p.target} and {p.source} do not overlap (ICP fitness {p.fitness:.2f}): that pair is left "
                 "out, the views rest on their other pairs and the robot's poses")
            continue
        graph.edges.append(reg.PoseGraphEdge(p.source, p.target, p.T, edge_information(p, cfg), uncertain=not odometry))
        edges.append((p.source, p.target, p.fitness, p.rmse))
        kept.append(p)
    reference = 0
    if cfg.anchor == "robot_prior":
        # A world node tied to every view by the robot's pose and its accuracy: the optimiser
        # fuses the ICP edges with the robot's poses, so neither view 0's error nor ICP's sliding
        # along a smooth surface (weak directions of its information matrix) is inherited.
        graph.nodes.append(reg.PoseGraphNode(np.eye(4)))
        reference = n
        info_robot = np.diag([1.0 / np.radians(cfg.robot_sigma_deg) ** 2] * 3 + [1.0 / cfg.robot_sigma_m**2] * 3)
        for i, T in enumerate(T_base_cam_robot):
            graph.edges.append(reg.PoseGraphEdge(i, n, np.asarray(T), info_robot, uncertain=False))
    # Global optimisation with line process (eq. 6 + [27]).
    option = reg.GlobalOptimizationOption(max_correspondence_distance=cfg.icp_max_corr_m[-1],
                                          edge_prune_threshold=cfg.edge_prune_threshold,
                                          preference_loop_closure=1.0, reference_node=reference)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(), option)
    T_opt = [np.asarray(graph.nodes[i].pose).copy() for i in range(n)]
    if cfg.anchor == "fit":
        # Re-anchor the graph (fixed on view 0) rigidly to all n robot poses.
        T_fix = fit_poses_rigidly(T_opt, T_base_cam_robot)
        T_opt = [T_fix @ T for T in T_opt]
    return T_opt, edges, kept


def merge_reconstruction(rec: Reconstruction, clouds_cam: list, cfg: ReconstructConfig) -> Reconstruction:
    """Eq. 7: the views merged at the refined poses (``merge_views``), into ``rec``."""
    import time

    import open3d as o3d

    t0 = time.perf_counter()
    P, rec.labels, rec.merge_voxel_m = merge_views(clouds_cam, rec.T_base_cam, cfg.merge_voxel_m, cfg.max_merged_points)
    rec.cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    rec.timings_s["merge"] = time.perf_counter() - t0
    return rec


def edge_residuals(rec: Reconstruction, T_base_cam_input: list[np.ndarray] | None = None) -> list[dict]:
    """Per kept pair: how far the refined poses disagree with its ICP result (mm, deg), with its
    fitness and inlier RMS (mm); given the input poses, also how far its ICP result moved the pair
    from their relative pose (``input_move_mm`` / ``_deg``: what the consistency check tests)."""
    out = []
    for p in rec.pairs:
        T_rel = spatial.invert(rec.T_base_cam[p.target]) @ rec.T_base_cam[p.source]
        dt, dr = spatial.pose_error(T_rel, p.T)
        row = {"source": p.source, "target": p.target, "fitness": p.fitness, "rmse_mm": p.rmse * 1e3,
               "correspondences": p.correspondences, "disagreement_mm": dt * 1e3,
               "disagreement_deg": float(np.degrees(dr))}
        if T_base_cam_input is not None:
            mt, mr = spatial.pose_error(spatial.invert(T_base_cam_input[p.target]) @ T_base_cam_input[p.source], p.T)
            row |= {"input_move_mm": mt * 1e3, "input_move_deg": float(np.degrees(mr))}
        out.append(row)
    return out
