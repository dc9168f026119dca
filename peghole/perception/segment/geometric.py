"""The geometric baseline that needs no training: table-plane removal (RANSAC) and Euclidean
clustering (DBSCAN), then the cluster whose size best matches workpiece B.

Clusters are described by their height above the plane and the two extents of their footprint
along its principal axes; the cluster nearest B's (24 mm; 41 x 28 mm) in those three numbers,
scaled by ``size_tolerance_m``, wins if it is within 3 tolerances. Pixels of B within
``plane_threshold_m`` of the table are lost, and a distractor closer than ``cluster_eps_m`` joins
B's cluster - the failures a trained segmenter avoids.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.perception.registration import fit_plane_o3d
from peghole.sensors.camera import Intrinsics, points_from_depth


class GeometricConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    plane_threshold_m: float = Field(0.002, gt=0)
    plane_iterations: int = Field(300, ge=10)
    cluster_eps_m: float = Field(0.012, gt=0, description="DBSCAN radius (tuned on the val split: 4 mm splits B at its 10 mm collar step)")
    cluster_min_points: int = Field(5, ge=1)
    target_height_m: float = 0.024
    target_extents_m: tuple[float, float] = (0.041, 0.028)
    size_tolerance_m: float = Field(0.006, gt=0)


class GeometricSegmenter:
    """``segment(depth) -> mask`` for depth images with intrinsics ``K``."""

    name = "geometric"

    def __init__(self, K: Intrinsics, cfg: GeometricConfig | None = None) -> None:
        self.K, self.cfg = K, cfg or GeometricConfig()

    def segment(self, depth: np.ndarray) -> np.ndarray:
        import open3d as o3d

        cfg = self.cfg
        mask = np.zeros(depth.shape, bool)
        pts, idx = points_from_depth(depth, self.K)
        if len(pts) < 10:
            return mask
        plane, _ = fit_plane_o3d(pts, cfg.plane_threshold_m, cfg.plane_iterations, 0)
        n, d = plane[:3], float(plane[3])
        if d < 0:  # the normal towards the camera (at the origin): height above the table > 0
            n, d = -n, -d
        h = pts @ n + d
        above = h > cfg.plane_threshold_m
        if above.sum() < cfg.cluster_min_points:
            return mask
        obj = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[above]))
        labels = np.asarray(obj.cluster_dbscan(cfg.cluster_eps_m, cfg.cluster_min_points))
        P, H, I = pts[above], h[above], idx[above]
        best, best_score = None, np.inf
        for lab in range(labels.max() + 1 if len(labels) else 0):
            sel = labels == lab
            if sel.sum() < 10:
                continue
            q = P[sel] - np.outer(H[sel], n)  # footprint on the plane
            q = q - q.mean(axis=0)
            _, _, Vt = np.linalg.svd(q, full_matrices=False)
            ext = np.sort(np.ptp(q @ Vt[:2].T, axis=0))[::-1]
            tgt = np.array(sorted(cfg.target_extents_m, reverse=True))
            score = np.sqrt(((H[sel].max() - cfg.target_height_m) ** 2 + np.sum((ext - tgt) ** 2))) / cfg.size_tolerance_m
            if score < best_score:
                best, best_score = sel, score
        if best is not None and best_score <= 3.0:
            mask.ravel()[I[best]] = True
        return mask
