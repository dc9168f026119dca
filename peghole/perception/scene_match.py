"""Find a CAD model in a recorded scan of a cluttered scene (a user's own data, issue #9).

1. Crop to the region of interest; fit the support plane (a deterministic RANSAC, the same for
   every seed) and drop it; split the rest into Euclidean clusters (Open3D DBSCAN). Clusters
   merge with their neighbours on a coarse scan, so only clusters *smaller* than the model are
   ruled out.
2. Hypotheses, for every plausible cluster: the model resting on the plane in each of its stable
   poses (trimesh, on the convex hull), turned about the plane normal on a fixed yaw grid, at
   positions spread over the cluster. Without a plane (or with ``ransac_with_plane``), FPFH +
   RANSAC candidates (the seed drives them) and random rotations take part; they are off by
   default with a plane because Open3D's RANSAC is not repeatable run to run (multithreaded),
   and on the SICK scan a RANSAC candidate then took the win in some runs and not in others. The grid is fixed on purpose: sharp ICP from starts inside one basin stops up to 8 mm
   / 9 deg apart on the SICK scan (the scan pins the pose only that well), so a random grid would
   make the answer depend on the seed.
3. Every hypothesis is scored cheaply against a distance field of the scan (the share of the
   model's sensor-facing samples that lie on scanned surface; under the table counts against
   it); the best distinct ones per cluster get a coarse-to-fine point-to-plane ICP of the scan
   onto the model (exact normals, Tukey kernel, only scan points near the model), kept above the
   support plane.
4. Each finalist is verified at full resolution:
   *support*    - of the scan points in the object's region (their ray from the sensor meets the
                  posed model, or they lie within ``verify`` of it), the share within ``verify``
                  of the model surface;
   *RMS*        - of those inliers;
   *overlap*    - the share of the model's visible side (ray-cast from the sensor, above the
                  support plane band, inside the ROI) with a scan point within max(verify, spacing);
   *free space* - the share of region points that lie behind the model surface (the sensor could
                  not have seen them if the model were there).
   The best (support + overlap - free space) is settled (a wide Cauchy ICP on the points it
   explains, then the sharp stages) and must pass every bound, so a wrong or wrongly scaled
   model is reported as not found instead of being forced into the scene. *consensus* counts
   the finalists (independent starts) that ended at the winning pose.

The sensor position matters for what "visible" means: a depth image or a multi-view scan knows
it; a bare point cloud does not, and the default puts the sensor ``sensor_distance_m`` above the
plane's centroid along its normal (on the objects' side).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.errors import SensorError
from peghole.perception.registration import (fit_plane_ransac, icp_point_to_plane_repeatable, point_spacing,
                                              ransac_on_features, surface_noise, voxel_fpfh)

Vec3 = tuple[float, float, float]


class SceneMatchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    roi_m: tuple[float, float, float, float, float, float] | None = Field(
        None, description="xmin, xmax, ymin, ymax, zmin, zmax of the region of interest (scan frame, m)")
    remove_plane: bool = True
    plane_threshold_m: float = Field(0.012, gt=0, description="support-plane RANSAC inlier distance")
    plane_iterations: int = Field(400, ge=10)
    plane_seed: int = Field(0, description="the plane fit's own seed: the scene is prepared alike for every search seed")
    sensor_origin_m: Vec3 | None = Field(None, description="where the sensor was (scan frame); default: see sensor_distance_m")
    sensor_distance_m: float = Field(1.0, gt=0, description="default sensor position: this far above the plane's centroid")
    cluster_distance_m: float | None = Field(None, description="Euclidean clustering distance; default 2.5 x point spacing")
    min_cluster_points: int = Field(30, ge=3)
    size_ratio: tuple[float, float] = Field((0.3, 4.0), description="cluster extent / model extent that is plausible (clusters merge with neighbours: a generous upper bound)")
    model_spacing_m: float | None = Field(None, description="model sampling for ICP and verification; default 0.6 x scan spacing")
    coarse_spacing_m: float | None = Field(None, description="model sampling for hypothesis scoring; default max(2 x scan spacing, model diagonal / 40)")
    yaw_step_deg: float = Field(15.0, gt=0, description="yaw grid of the resting hypotheses")
    position_step_m: float = Field(0.015, gt=0, description="spacing of the hypothesis positions over a cluster")
    resting_hypotheses: bool = Field(True, description="the resting-pose grid; off = FPFH + RANSAC candidates only")
    stable_poses: int = Field(8, ge=1, description="most probable resting poses tried")
    min_stable_probability: float = Field(0.01, ge=0, le=1)
    random_rotations: int = Field(64, ge=1, description="rotations tried per position when there is no plane")
    ransac_runs: int = Field(4, ge=0, description="FPFH + RANSAC candidates (one seed each)")
    ransac_with_plane: bool = Field(False, description="also add RANSAC candidates when the resting grid runs: "
                                    "Open3D's RANSAC is multithreaded and not repeatable even with a seed, and on "
                                    "an ambiguous scan a RANSAC candidate can take the win from run to run")
    ransac_iterations: int = Field(50000, ge=100)
    finalists_per_cluster: int = Field(6, ge=1, description="best distinct hypotheses per cluster refined by ICP and verified")
    icp_iterations: int = Field(30, ge=1)
    icp_max_points: int | None = Field(6000, ge=100, description="most scan points in one ICP stage (a dense scan's "
                                       "cost): more are voxel-downsampled to about this many, except in the winner's "
                                       "last sharp stage and the verification, which use every point; None: every "
                                       "point everywhere")
    settle_distance: float = Field(5.0, gt=0, description="settling ICP: correspondence distance / scan spacing")
    settle_kernel: float = Field(1.5, gt=0, description="settling ICP: Cauchy kernel width / scan spacing")
    verify_m: float | None = Field(None, description="inlier distance of support and RMS; default max(4 mm, 2.5 x scan noise)")
    min_support: float = Field(0.75, ge=0, le=1)
    min_overlap: float = Field(0.45, ge=0, le=1)
    max_rmse_m: float = Field(0.004, gt=0)
    max_free_space: float = Field(0.15, ge=0, le=1, description="most region points the model may hide (would be behind it)")
    min_inside_roi: float = Field(0.6, ge=0, le=1, description="share of the model's visible side that must lie in the ROI")
    consensus_m: float = Field(0.005, gt=0, description="finalists this close to the winner count as agreeing")
    consensus_deg: float = Field(5.0, gt=0)
    distinct_m: float = Field(0.015, gt=0, description="a finalist this far from the winner (or distinct_deg) is a rival pose")
    distinct_deg: float = Field(15.0, gt=0)
    min_margin: float = Field(0.05, ge=0, description="the winner's score (support + overlap - free space) must beat "
                              "the best rival pose by this much, or the result is ambiguous (not accepted); 0: "
                              "the settled winner is accepted whatever the rivals score")
    # without roi_m: the part searched on every support surface too (perception.scene_regions)
    search_regions: bool = Field(True, description="without a ROI, also search the neighbourhood of every support "
                                                   "surface (the part may rest on a box, not on the floor)")
    max_regions: int = Field(8, ge=1, description="support surfaces searched, largest first")
    max_support_planes: int = Field(8, ge=1, description="planes peeled off the scan to find support surfaces")
    patches_per_plane: int = Field(2, ge=1, description="connected patches of each plane kept as surfaces")
    region_plane_threshold_m: float = Field(0.004, gt=0, description="plane band when peeling support surfaces")
    min_region_points: int = Field(50, ge=3, description="a support surface holds at least this many points")
    min_patch_width: float = Field(0.3, gt=0, description="a surface's second-largest side, over the part's extent")
    region_margin: float = Field(0.5, ge=0, description="a surface's ROI: its box grown by this x the part's extent")
    zoom: float = Field(0.75, gt=0, description="close look: a box of +- this x the part's extent around a candidate")
    zoom_min_support: float = Field(0.6, ge=0, le=1, description="candidates with less support get no close look")
    max_close_looks: int = Field(12, ge=1, description="most candidate places looked at closely")


@dataclass
class PreparedScene:
    points: np.ndarray  # (N, 3) the scan inside the ROI (m)
    objects: np.ndarray  # (M, 3) the points off the support plane
    plane: np.ndarray | None  # (4,) n.p + d = 0, n towards the sensor; None without plane removal
    origin: np.ndarray  # (3,) sensor position
    spacing: float  # median nearest-neighbour distance (m)
    noise: float  # median local surface noise (m)
    clusters: list[np.ndarray]  # index arrays into ``objects``, largest first
    origin_known: bool = False


@dataclass
class PreparedModel:
    vertices: np.ndarray
    faces: np.ndarray
    samples: np.ndarray  # (K, 3) fine surface samples, model frame
    normals: np.ndarray
    coarse: np.ndarray  # (k, 3) coarse samples for hypothesis scoring
    coarse_normals: np.ndarray
    raycast: object  # open3d.t.geometry.RaycastingScene of the mesh, model frame
    stable: list[np.ndarray]  # rotations that rest the model on z = 0 (+z up), most probable first
    stable_probability: list[float]
    extent: float  # bounding-box diagonal (m)
    tree: object = None  # scipy cKDTree of the samples (ICP)
    centre: np.ndarray = None  # bounding-box centre (model frame)

    def __post_init__(self) -> None:
        self.centre = 0.5 * (self.vertices.min(0) + self.vertices.max(0))


@dataclass
class Verification:
    support: float
    rmse: float
    overlap: float
    free_space: float  # share of region points behind the model surface (the model would hide them)
    region_points: int
    visible_points: int
    inside_roi: float = 1.0  # share of the visible side inside the ROI (the rest cannot be covered)


@dataclass
class MatchResult:
    found: bool
    T_scene_model: np.ndarray  # model (CAD) frame -> scan frame
    support: float
    rmse: float
    overlap: float
    free_space: float
    consensus: int  # finalists that agree with the winner
    finalists: int
    region_points: int
    verdict: str
    scene: dict = field(default_factory=dict)  # spacing, noise, plane, points, clusters
    candidates: list[dict] = field(default_factory=list)
    timings_s: dict = field(default_factory=dict)
    runner_up: dict | None = None  # best finalist at a clearly different pose, and the score margin
    ambiguous: bool = False  # every check passed, but the runner-up is within min_margin (not accepted)


# ----------------------------------------------------------------------------- scene


def euclidean_clusters(points: np.ndarray, distance: float, min_points: int) -> list[np.ndarray]:
    """Index arrays of the connected components of the ``distance`` graph (Open3D DBSCAN with
    one neighbour = single linkage), at least ``min_points`` each, largest first."""
    import open3d as o3d

    if len(points) == 0:
        return []
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    labels = np.asarray(pcd.cluster_dbscan(distance, 1, print_progress=False))
    clusters = [np.flatnonzero(labels == k) for k in range(labels.max() + 1)]
    return sorted((c for c in clusters if len(c) >= min_points), key=lambda c: (-len(c), int(c[0])))


def crop_roi(points: np.ndarray, roi: tuple[float, ...] | None) -> np.ndarray:
    P = np.asarray(points, dtype=np.float64)
    P = P[np.all(np.isfinite(P), axis=1)]
    if roi is None:
        return P
    lo, hi = np.array(roi[0::2]), np.array(roi[1::2])
    if np.any(hi <= lo):
        raise SensorError(f"the region of interest {roi} is empty: each max must exceed its min")
    return P[np.all((P >= lo) & (P <= hi), axis=1)]


def prepare_scene(points: np.ndarray, cfg: SceneMatchConfig, origin: np.ndarray | None = None,
                  model_extent: float | None = None) -> PreparedScene:
    """ROI, support plane, off-plane points and clusters; deterministic (``cfg.plane_seed``)."""
    import open3d as o3d

    n_all = int(np.sum(np.all(np.isfinite(np.asarray(points, float)), axis=1))) if len(points) else 0
    if n_all < cfg.min_cluster_points:
        raise SensorError(f"the scan has {n_all} finite points; it is empty or all NaN")
    P = crop_roi(points, cfg.roi_m)
    if len(P) < cfg.min_cluster_points:
        raise SensorError(f"only {len(P)} of {n_all} scan points lie inside the region of interest {cfg.roi_m} (m); "
                          "check --roi (in the scan's units) and --units")
    spacing = point_spacing(P)
    noise = surface_noise(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P)))
    plane = None
    objects = P
    known = origin is not None
    if cfg.sensor_origin_m is not None:
        origin, known = np.asarray(cfg.sensor_origin_m, float), True
    if cfg.remove_plane:
        plane, on_plane = fit_plane_ransac(P, cfg.plane_threshold_m, cfg.plane_iterations,
                                           np.random.default_rng(cfg.plane_seed))
        if origin is not None:
            side = np.sign(origin @ plane[:3] + plane[3])
        else:
            h = P[~on_plane] @ plane[:3] + plane[3]
            side = np.sign(np.median(h)) if len(h) else 1.0
        plane = plane * (side or 1.0)  # normal towards the sensor (or the objects)
        objects = P[(P @ plane[:3] + plane[3]) > cfg.plane_threshold_m]
        if origin is None:
            origin = P[on_plane].mean(0) + cfg.sensor_distance_m * plane[:3]
    if origin is None:
        origin = P.mean(0) + np.array([0.0, 0.0, cfg.sensor_distance_m])
    dist = cfg.cluster_distance_m or 2.5 * spacing
    clusters = euclidean_clusters(objects, dist, cfg.min_cluster_points)
    return PreparedScene(P, objects, plane, np.asarray(origin, float), spacing, noise, clusters, known)


# ----------------------------------------------------------------------------- model

_MODEL_CACHE: dict[tuple, PreparedModel] = {}


def _sample_surface(mesh, spacing: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Even samples (about one per spacing^2) with triangle normals; a fixed seed."""
    import open3d as o3d

    n = int(np.clip(4.0 * mesh.get_surface_area() / spacing**2, 500, 400_000))
    o3d.utility.random.seed(seed)
    pcd = mesh.sample_points_uniformly(n, use_triangle_normal=True).voxel_down_sample(spacing)
    pcd.normalize_normals()
    return np.asarray(pcd.points), np.asarray(pcd.normals)


def prepare_model(vertices: np.ndarray, faces: np.ndarray, spacing: float, coarse_spacing: float,
                  cfg: SceneMatchConfig) -> PreparedModel:
    """Samples, ray-casting scene and stable resting poses of a mesh (metres); memoised."""
    import open3d as o3d
    import trimesh

    V = np.ascontiguousarray(vertices, dtype=np.float64)
    F = np.ascontiguousarray(faces, dtype=np.int64)
    key = (hashlib.sha1(V.tobytes() + F.tobytes()).hexdigest(), round(spacing, 6), round(coarse_spacing, 6),
           cfg.stable_poses, cfg.min_stable_probability)
    if key in _MODEL_CACHE:
        return _MODEL_CACHE[key]
    if len(_MODEL_CACHE) >= 16:  # bounded whatever parts a campaign draws
        _MODEL_CACHE.clear()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F))
    mesh.compute_triangle_normals()
    samples, normals = _sample_surface(mesh, spacing)
    coarse, coarse_n = _sample_surface(mesh, coarse_spacing)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    # Stable poses on the hull of the samples (a few hundred faces; the full hull takes seconds).
    tm = trimesh.Trimesh(V, F, process=False)
    com = tm.center_mass if tm.is_volume else samples.mean(0)
    hull = trimesh.convex.convex_hull(coarse)
    Ts, prob = hull.compute_stable_poses(center_mass=com, n_samples=1, threshold=0.0)
    order = [i for i in np.argsort(-prob) if prob[i] >= cfg.min_stable_probability][:cfg.stable_poses]
    if not order:
        order = [int(np.argmax(prob))]
    model = PreparedModel(V, F, samples, normals, coarse, coarse_n, scene, [Ts[i][:3, :3] for i in order],
                          [float(prob[i]) for i in order], float(np.linalg.norm(V.max(0) - V.min(0))))
    from scipy.spatial import cKDTree

    model.tree = cKDTree(samples)
    if len(_MODEL_CACHE) > 8:
        _MODEL_CACHE.clear()
    _MODEL_CACHE[key] = model
    return model


# ----------------------------------------------------------------------------- scoring


class DistanceField:
    """Distance (m) from any point to the nearest scan point, on a voxel grid (scipy EDT); a
    one-cell border of +inf answers every point outside the grid."""

    def __init__(self, points: np.ndarray, cell: float, margin: float):
        from scipy import ndimage

        self.lo = points.min(0) - margin - cell
        self.inv = 1.0 / cell
        shape = np.ceil((points.max(0) + margin - self.lo) / cell).astype(int) + 2
        occ = np.zeros(shape, bool)
        occ[tuple(((points - self.lo) * self.inv).astype(int).T)] = True
        d = (ndimage.distance_transform_edt(~occ) * cell).astype(np.float32)
        d[[0, -1]], d[:, [0, -1]], d[:, :, [0, -1]] = np.inf, np.inf, np.inf
        self.d = d
        self.flat = d.ravel()
        self.shape = np.array(shape)
        self.strides = np.array([shape[1] * shape[2], shape[2], 1])

    def __call__(self, p: np.ndarray) -> np.ndarray:
        idx = ((p - self.lo) * self.inv).astype(np.int64)
        np.clip(idx, 0, self.shape - 1, out=idx)
        return self.flat[idx @ self.strides]

    def at_axes(self, X: np.ndarray) -> np.ndarray:
        """The lookup of points given axis first, (3, ...): the same cells as ``__call__`` (the
        same arithmetic per coordinate), 3x faster on the hypothesis grid (long inner loops)."""
        lin = np.zeros(X.shape[1:], np.int64)
        for a in range(3):  # per axis: the cell, clipped to the grid, times its stride
            i = ((X[a] - self.lo[a]) * self.inv).astype(np.int64)
            np.clip(i, 0, self.shape[a] - 1, out=i)
            lin += i * self.strides[a]
        return self.flat[lin]

    def within(self, tau: float) -> "DistanceField":
        """The same lookup answering ``distance < tau`` as a boolean."""
        out = object.__new__(DistanceField)
        out.__dict__.update(self.__dict__)
        out.flat = self.flat < tau
        return out


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _plane_frame(n: np.ndarray) -> np.ndarray:
    """A rotation whose z axis is ``n`` (scan frame)."""
    return spatial.frame_from_axis(n)[:3, :3]


def _hypotheses(scene: PreparedScene, model: PreparedModel, cfg: SceneMatchConfig,
                rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rotations (R, 3, 3), translations per rotation and position (R, P, 3)) for each cluster."""
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    out = []
    lo_r, hi_r = cfg.size_ratio
    for idx in scene.clusters:
        C = scene.objects[idx]
        extent = float(np.linalg.norm(C.max(0) - C.min(0)))
        if not (lo_r * model.extent <= extent <= hi_r * model.extent):
            continue
        pos = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(C)).voxel_down_sample(cfg.position_step_m).points)
        if scene.plane is not None:
            n, d = scene.plane[:3], scene.plane[3]
            Rp = _plane_frame(n)
            yaws = np.arange(0.0, 2 * np.pi - 1e-9, np.radians(cfg.yaw_step_deg))
            R = np.array([Rp @ _yaw(a) @ Rs for Rs in model.stable for a in yaws])
            Q = np.einsum("rij,kj->rki", R, model.coarse)  # rotated coarse samples
            h = Q @ n  # height above a plane through the origin
            lift = -h.min(1) - d  # along n, so that the lowest sample touches the plane
            centre = Q.mean(1)
            centre -= (centre @ n)[:, None] * n  # in-plane centre of the rotated model
            pos_in = pos - (pos @ n)[:, None] * n
            t = pos_in[None, :, :] - centre[:, None, :] + lift[:, None, None] * n
        else:
            R = Rotation.random(cfg.random_rotations, random_state=int(rng.integers(2**31))).as_matrix()
            centre = np.einsum("rij,j->ri", R, model.coarse.mean(0))
            t = pos[None, :, :] - centre[:, None, :]
        out.append((R, t))
    return out


def coarse_scores(R: np.ndarray, t: np.ndarray, scene: PreparedScene, model: PreparedModel, covered_at: DistanceField,
                  plane_band: float) -> np.ndarray:
    """(R, P) scores: share of the sensor-facing model samples that lie on scanned surface
    (``covered_at``: the scan's distance field thresholded); samples below the support plane
    count as uncovered, those on it (removed from the scan) are left out. Facing is judged from
    the direction to the sensor at the positions' centre."""
    Q = np.einsum("rij,kj->rki", R, model.coarse)  # (R, K, 3)
    N = np.einsum("rij,kj->rki", R, model.coarse_normals)
    u = scene.origin - t.reshape(-1, 3).mean(0)
    rows, cols = np.nonzero(N @ (u / np.linalg.norm(u)) > 0)  # the sensor-facing samples: only they count
    per_row = np.bincount(rows, minlength=len(R))  # facing samples of each rotation (rows come sorted)
    has = per_row > 0
    first = (np.cumsum(per_row) - per_row)[has]  # where each rotation's samples start
    Qf = np.ascontiguousarray(Q[rows, cols].T)  # (3, F): axis first, for the lookup
    tt = np.ascontiguousarray(t.transpose(1, 2, 0))  # (P, 3, R)
    if scene.plane is not None:
        n, d = scene.plane[:3], scene.plane[3]
        hQ = (Q @ n)[rows, cols]  # (F,)
        ht = np.ascontiguousarray((t @ n + d).T)  # (P, R)

    def per_rotation(mask: np.ndarray) -> np.ndarray:  # count of a (F,) mask within each rotation's samples
        c = np.zeros(len(R), np.int64)
        c[has] = np.add.reduceat(mask, first, dtype=np.int64)
        return c

    out = np.zeros(t.shape[:2])
    for j in range(t.shape[1]):
        covered = covered_at.at_axes(Qf + np.repeat(tt[j], per_row, axis=1))  # the sums of Q + t[:, j, None, :]
        f = np.ones(len(rows), bool)
        if scene.plane is not None:
            h = hQ + np.repeat(ht[j], per_row)
            covered &= h > plane_band
            f = np.abs(h) >= plane_band
        out[:, j] = per_rotation(covered & f) / np.maximum(per_rotation(f), 1)  # covered facing over facing
    return out


def _visible(model: PreparedModel, T_scene_model: np.ndarray, scene: PreparedScene, plane_band: float,
             raycast: bool, points: np.ndarray | None = None, normals: np.ndarray | None = None) -> np.ndarray:
    """Mask of model samples the sensor sees at this pose (ray-cast, or back-face culling when
    ``raycast`` is False) that are not on or under the support plane."""
    import open3d as o3d

    M = model.samples if points is None else points
    Nm = model.normals if normals is None else normals
    P = spatial.apply(T_scene_model, M)
    if raycast:
        o = spatial.apply(spatial.invert(T_scene_model), scene.origin[None])[0]
        d = M - o
        dist = np.linalg.norm(d, axis=1)
        rays = np.hstack([np.broadcast_to(o, M.shape), d / dist[:, None]]).astype(np.float32)
        t_hit = model.raycast.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        vis = np.abs(t_hit - dist) < max(1e-3, 0.02 * model.extent)
    else:
        vis = np.sum(spatial.rotate(T_scene_model, Nm) * (scene.origin - P), axis=1) > 0
    if scene.plane is not None:
        vis &= P @ scene.plane[:3] + scene.plane[3] > plane_band
    return vis


def thin_to(points: np.ndarray, spacing: float, max_points: int | None) -> np.ndarray:
    """``points`` (N, 3) of a scanned surface, voxel-downsampled to about ``max_points`` when there
    are more (a surface's count goes with 1 / voxel^2, so the voxel is spacing x sqrt(N / max));
    unchanged otherwise."""
    from peghole.perception.scan_guard import voxel_downsample

    if max_points is None or len(points) <= max_points:
        return points
    return voxel_downsample(points, spacing * np.sqrt(len(points) / max_points))


def refine(T_scene_model: np.ndarray, scene: PreparedScene, scan_points: np.ndarray, model: PreparedModel,
           cfg: SceneMatchConfig, stages: tuple[float, ...], max_points: int | None = None) -> np.ndarray:
    """Coarse-to-fine point-to-plane ICP (Tukey kernel) of the scan onto the model surface (exact
    normals); only scan points within each stage's distance of the model take part, so clutter
    beside the part does not pull; at most about ``max_points`` of them (``thin_to``). After each
    stage the part is kept above the support plane."""
    T = np.asarray(T_scene_model, float)
    P = np.asarray(scan_points)
    for corr in stages:
        centre = spatial.apply(T, model.centre[None])[0]
        near = np.linalg.norm(P - centre, axis=1) < 0.5 * model.extent + corr
        if near.sum() < 10:
            return T
        X = icp_point_to_plane_repeatable(thin_to(P[near], scene.spacing, max_points), model.samples, model.normals,
                                          model.tree, spatial.invert(T), corr, "tukey", corr, cfg.icp_iterations)
        T = _above_plane(spatial.invert(X), model, scene, cfg.plane_threshold_m)
    return T


def settle(T_scene_model: np.ndarray, scene: PreparedScene, scan_points: np.ndarray, model: PreparedModel,
           cfg: SceneMatchConfig, stages: tuple[float, ...], verify_m: float) -> np.ndarray:
    """On the scan points the winner explains (within 2 x verify of it), an ICP with a wide
    Cauchy kernel run to convergence - a minimum that does not depend on where in the basin it
    starts - then the sharp ``refine`` stages from there. All but the last stage on at most about
    ``cfg.icp_max_points`` of the points (``thin_to``: up to 500 Cauchy iterations on a dense
    scan), the last on every point."""
    import open3d as o3d

    T = np.asarray(T_scene_model, float)
    P = np.asarray(scan_points)
    d = model.raycast.compute_distance(o3d.core.Tensor(spatial.apply(spatial.invert(T), P).astype(np.float32))).numpy()
    own = d < 2.0 * verify_m
    if own.sum() < 10:
        return T
    X = icp_point_to_plane_repeatable(thin_to(P[own], scene.spacing, cfg.icp_max_points), model.samples,
                                      model.normals, model.tree, spatial.invert(T), cfg.settle_distance * scene.spacing,
                                      "cauchy", cfg.settle_kernel * scene.spacing, 500)
    T = _above_plane(spatial.invert(X), model, scene, cfg.plane_threshold_m)
    T = refine(T, scene, P, model, cfg, stages[:-1], cfg.icp_max_points)
    return refine(T, scene, P, model, cfg, stages[-1:])  # the final pass on every point


def _above_plane(T_scene_model: np.ndarray, model: PreparedModel, scene: PreparedScene, band: float) -> np.ndarray:
    """Lift the model along the plane normal until no sample lies below the support plane (ICP
    only sees the visible side and may sink the part into the table)."""
    if scene.plane is None:
        return T_scene_model
    n, d = scene.plane[:3], scene.plane[3]
    low = float(np.min(spatial.apply(T_scene_model, model.coarse) @ n + d))
    tol = 0.5 * band
    if low >= -tol:
        return T_scene_model
    return spatial.transform_from(p=(-low - tol) * n) @ T_scene_model


def verify(T_scene_model: np.ndarray, scene: PreparedScene, model: PreparedModel, verify_m: float,
           plane_band: float, tree=None, roi: tuple[float, ...] | None = None) -> Verification:
    """Support, inlier RMS, overlap and free-space share of the model at this pose (module doc)."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    tree = tree or cKDTree(scene.objects)
    T_model_scene = spatial.invert(T_scene_model)
    # Overlap: the visible side covered by scan points.
    vis = _visible(model, T_scene_model, scene, plane_band, raycast=True)
    Pv = spatial.apply(T_scene_model, model.samples[vis])
    inside = 1.0
    if roi is not None and len(Pv):  # what lies outside the crop cannot be covered
        keep = np.all((Pv >= np.array(roi[0::2])) & (Pv <= np.array(roi[1::2])), axis=1)
        inside, Pv = float(keep.mean()), Pv[keep]
    dv, _ = tree.query(Pv, distance_upper_bound=1.0) if len(Pv) else (np.array([np.inf]), None)
    overlap = float(np.mean(dv < max(verify_m, scene.spacing))) if len(Pv) else 0.0
    # Support: scan points in the object's region (ray meets the model, or close to it).
    centre = spatial.apply(T_scene_model, model.centre[None])[0]
    near = np.linalg.norm(scene.objects - centre, axis=1) < 0.5 * model.extent + 2 * verify_m
    S = spatial.apply(T_model_scene, scene.objects[near])
    if len(S) == 0:
        return Verification(0.0, float("inf"), overlap, 0.0, 0, len(Pv), inside)
    o = spatial.apply(T_model_scene, scene.origin[None])[0]
    d = S - o
    rng_ = np.linalg.norm(d, axis=1)
    rays = np.hstack([np.broadcast_to(o, S.shape), d / rng_[:, None]]).astype(np.float32)
    t_hit = model.raycast.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    dist = model.raycast.compute_distance(o3d.core.Tensor(S.astype(np.float32))).numpy()
    hit = np.isfinite(t_hit)
    inl = dist < verify_m
    region = hit | inl
    n_region = int(region.sum())
    if n_region == 0:
        return Verification(0.0, float("inf"), overlap, 0.0, 0, len(Pv), inside)
    support = float(inl.sum() / n_region)
    rmse = float(np.sqrt(np.mean(dist[inl] ** 2))) if inl.any() else float("inf")
    behind = hit & ~inl & (rng_ > t_hit + verify_m)
    return Verification(support, rmse, overlap, float(behind.sum() / n_region), n_region, len(Pv), inside)


def _ransac_candidates(scene: PreparedScene, model: PreparedModel, cfg: SceneMatchConfig,
                       rng: np.random.Generator) -> list[np.ndarray]:
    """T_scene_model from FPFH + RANSAC (model samples -> off-plane scan), one per seed."""
    import open3d as o3d

    if cfg.ransac_runs == 0 or len(scene.objects) < 30:
        return []
    v = 1.3 * scene.spacing
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene.objects))
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(model.samples))
    src.normals = o3d.utility.Vector3dVector(model.normals)
    src, fs = voxel_fpfh(src, v, 5 * v)
    tgt, ft = voxel_fpfh(tgt, v, 5 * v, scene.origin)
    out = []
    for _ in range(cfg.ransac_runs):
        r = ransac_on_features(src, tgt, fs, ft, 1.5 * v, cfg.ransac_iterations, 0.999, mutual_filter=True,
                               seed=int(rng.integers(2**31)))
        if r.fitness > 0:
            out.append(np.asarray(r.transformation))
    return out


def pose_difference(T_a: np.ndarray, T_b: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """(distance (m) between where the two poses put the model's centre, rotation angle (deg))."""
    c = np.asarray(centre, float)[None]
    dt = float(np.linalg.norm(spatial.apply(T_a, c) - spatial.apply(T_b, c)))
    return dt, float(np.degrees(spatial.rotation_angle(T_a[:3, :3].T @ T_b[:3, :3])))


def _close(T_a: np.ndarray, T_b: np.ndarray, centre: np.ndarray, dist: float, angle_deg: float) -> bool:
    dt, dr = pose_difference(T_a, T_b, centre)
    return dt < dist and dr < angle_deg


def _starts(scene: PreparedScene, model: PreparedModel, cfg: SceneMatchConfig, rng: np.random.Generator,
            verify_m: float, t: dict, t0: float) -> list[tuple[float, np.ndarray, str]]:
    """The ICP starts (coarse score, T_scene_model, origin): the best distinct resting hypotheses of
    every plausible cluster and, where configured, FPFH + RANSAC candidates; timings into ``t``."""
    band = cfg.plane_threshold_m
    tau = max(verify_m, scene.spacing)
    from peghole.perception.scan_guard import check_grid_budget  # bounded memory (issue #24)

    check_grid_budget(scene.objects, 0.5 * tau, 2 * tau, "finding the part")
    covered_at = DistanceField(scene.objects, 0.5 * tau, 2 * tau).within(tau)  # farther is uncovered anyway
    starts: list[tuple[float, np.ndarray, str]] = []  # (coarse score, T_scene_model, origin)

    def distinct(T: np.ndarray) -> bool:
        return not any(_close(T, s[1], model.centre, 0.5 * cfg.position_step_m, 0.5 * cfg.yaw_step_deg) for s in starts)

    for k, (R, tr) in enumerate(_hypotheses(scene, model, cfg, rng) if cfg.resting_hypotheses else []):
        s = coarse_scores(R, tr, scene, model, covered_at, band)
        taken = 0  # every plausible cluster gets its own finalists (a big cluster would crowd out the rest)
        for f in np.argsort(-s, axis=None)[: 20 * cfg.finalists_per_cluster]:
            i, j = np.unravel_index(f, s.shape)
            T = spatial.transform_from(R[i], tr[i, j])
            if distinct(T):
                starts.append((float(s[i, j]), T, f"cluster{k}"))
                taken += 1
                if taken == cfg.finalists_per_cluster:
                    break
    t["hypotheses"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    if not (cfg.resting_hypotheses and scene.plane is not None) or cfg.ransac_with_plane:
        starts += [(float("nan"), T, "ransac") for T in _ransac_candidates(scene, model, cfg, rng)]
    t["ransac"] = time.perf_counter() - t1
    return starts


def match_model(scene: PreparedScene, model: PreparedModel, cfg: SceneMatchConfig,
                rng: np.random.Generator, memo: dict | None = None) -> MatchResult:
    """Find the prepared model in the prepared scene (module docstring). ``memo``: a dict shared by
    calls on one scan with the same model, config (the ROI aside) and seed (scene_regions): a crop
    already searched reuses its ICP starts and refined poses, verified again with this ROI."""
    from scipy.spatial import cKDTree

    t, t0 = {}, time.perf_counter()
    verify_m = cfg.verify_m or max(0.004, 2.5 * scene.noise)
    band = cfg.plane_threshold_m
    info = {"points_roi": len(scene.points), "points_off_plane": len(scene.objects), "clusters": len(scene.clusters),
            "spacing_mm": scene.spacing * 1e3, "noise_mm": scene.noise * 1e3, "verify_mm": verify_m * 1e3,
            "plane": None if scene.plane is None else scene.plane.tolist(), "sensor_origin_m": scene.origin.tolist(),
            "sensor_origin_known": scene.origin_known, "model_extent_mm": model.extent * 1e3}

    def none(why: str) -> MatchResult:
        return MatchResult(False, np.eye(4), 0.0, float("inf"), 0.0, 0.0, 0, 0, 0, f"not found: {why}", info, [],
                           t | {"total": time.perf_counter() - t0})

    if len(scene.objects) < cfg.min_cluster_points:
        return none(f"only {len(scene.objects)} scan points off the support plane")
    # 1. Hypotheses, scored against the scan's distance field (reused for a crop already searched).
    key = hashlib.sha1(scene.points.tobytes()).hexdigest() if memo is not None else None  # the crop
    starts, refined = memo[key] if key in (memo or {}) else (_starts(scene, model, cfg, rng, verify_m, t, t0), None)
    if not starts:
        return none(f"no cluster of the scan has the model's size ({model.extent * 1e3:.0f} mm across; "
                    f"{len(scene.clusters)} clusters) - check --units, --roi and the workpiece")
    # 2. ICP from every start, then verification.
    t1 = time.perf_counter()
    target = scene.objects
    stages = (3.0 * scene.spacing, 2.0 * scene.spacing, max(verify_m, scene.spacing))
    tree = cKDTree(scene.objects)
    if refined is None:  # thinned (icp_max_points): the settle uses every point
        refined = [refine(T, scene, target, model, cfg, stages, cfg.icp_max_points) for _, T, _ in starts]
    if memo is not None:
        memo[key] = (starts, refined)
    finals = []
    for (score, _, name), T in zip(starts, refined):
        v = verify(T, scene, model, verify_m, band, tree, cfg.roi_m)  # with this call's ROI
        finals.append((v.support + v.overlap - v.free_space, T, v, name, score))
    t["refine"] = time.perf_counter() - t1
    finals.sort(key=lambda f: -f[0])
    _, T, v, name, _ = finals[0]
    # 3. Settle: from the winner, a wide smooth ICP (Cauchy kernel) whose minimum does not depend
    #    on where in the basin it starts, then the sharp stages again from there - so the answer
    #    does not depend on which start (seed) won. The scan pins the pose only loosely at this
    #    resolution: sharp ICP from starts in one basin stops up to 8 mm / 9 deg apart.
    t1 = time.perf_counter()
    T = settle(T, scene, target, model, cfg, stages, verify_m)
    v = verify(T, scene, model, verify_m, band, tree, cfg.roi_m)
    t["settle"] = time.perf_counter() - t1
    consensus = sum(_close(T, f[1], model.centre, cfg.consensus_m, cfg.consensus_deg) for f in finals)
    # The best finalist at a clearly different pose: how unique the answer is.
    runner = None
    for f in finals:
        dt, dr = pose_difference(T, f[1], model.centre)
        if dt > cfg.distinct_m or dr > cfg.distinct_deg:
            runner = {"support": f[2].support, "overlap": f[2].overlap, "free_space": f[2].free_space,
                      "score_margin": (v.support + v.overlap - v.free_space) - f[0],
                      "distance_mm": dt * 1e3, "angle_deg": dr}
            break
    checks = [(v.support >= cfg.min_support, f"support {v.support:.2f} (need {cfg.min_support})"),
              (v.overlap >= cfg.min_overlap, f"overlap {v.overlap:.2f} (need {cfg.min_overlap})"),
              (v.rmse <= cfg.max_rmse_m, f"rmse {v.rmse * 1e3:.1f} mm (max {cfg.max_rmse_m * 1e3:.1f})"),
              (v.free_space <= cfg.max_free_space, f"free-space share {v.free_space:.2f} (max {cfg.max_free_space})"),
              (v.inside_roi >= cfg.min_inside_roi, f"{v.inside_roi:.0%} of the visible side inside the ROI "
                                                   f"(need {cfg.min_inside_roi:.0%})")]
    ok = all(c[0] for c in checks)
    verdict = "found" if ok else "not found: best candidate fails " + ", ".join(c[1] for c in checks if not c[0])
    ambiguous = ok and is_ambiguous(runner, cfg)
    if ambiguous:
        ok, verdict = False, ambiguity_verdict(runner, cfg)
    cands = [{"start": f[3], "coarse_score": None if np.isnan(f[4]) else round(f[4], 3),
              "support": round(f[2].support, 3), "overlap": round(f[2].overlap, 3), "rmse_mm": round(f[2].rmse * 1e3, 2),
              "free_space": round(f[2].free_space, 3), "centre_m": np.round(spatial.apply(f[1], model.centre[None])[0], 4).tolist(),
              "T_scene_model": np.round(f[1], 6).tolist()} for f in finals]
    t["total"] = time.perf_counter() - t0
    return MatchResult(ok, T, v.support, v.rmse, v.overlap, v.free_space, consensus, len(finals), v.region_points,
                       verdict, info | {"inside_roi": v.inside_roi, "visible_points": v.visible_points}, cands, t, runner,
                       ambiguous)


def is_ambiguous(runner: dict | None, cfg: SceneMatchConfig) -> bool:
    """A rival pose (clearly different) that explains the scan within ``min_margin`` of the winner."""
    return cfg.min_margin > 0 and runner is not None and runner["score_margin"] < cfg.min_margin


def ambiguity_verdict(runner: dict, cfg: SceneMatchConfig) -> str:
    return (f"ambiguous: a pose {runner['distance_mm']:.0f} mm / {runner['angle_deg']:.0f} deg away explains the "
            f"scan as well (score margin {runner['score_margin']:.3f} < min_margin {cfg.min_margin}; support "
            f"{runner['support']:.2f}, overlap {runner['overlap']:.2f}) - the scan does not pin the pose; add views "
            "or a denser scan (min_margin 0 accepts the settled winner)")


def find_model(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, cfg: SceneMatchConfig,
               rng: np.random.Generator, origin: np.ndarray | None = None, memo: dict | None = None) -> MatchResult:
    """Scan (N, 3) and model mesh (metres) -> MatchResult: prepare both, then match (``memo``:
    ``match_model``)."""
    t0 = time.perf_counter()
    V = np.asarray(vertices, float)
    extent = float(np.linalg.norm(V.max(0) - V.min(0)))
    scene = prepare_scene(points, cfg, origin, extent)
    t_scene = time.perf_counter() - t0
    spacing = cfg.model_spacing_m or max(0.002, 0.6 * scene.spacing)
    coarse = cfg.coarse_spacing_m or max(0.003, 2.0 * scene.spacing, extent / 40)
    t0 = time.perf_counter()
    model = prepare_model(V, faces, spacing, coarse, cfg)
    t_model = time.perf_counter() - t0
    r = match_model(scene, model, cfg, rng, memo)
    r.timings_s = {"scene": t_scene, "model": t_model} | r.timings_s
    return r
