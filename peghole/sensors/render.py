"""Ideal z-depth images by ray casting triangle meshes (Open3D RaycastingScene)."""

from __future__ import annotations

import numpy as np

from peghole import spatial
from peghole.sensors.camera import Intrinsics


class RaycastScene:
    """Static triangle meshes in the world frame, ray cast through pixel centres.

    ``add`` takes (V, 3) vertices, (F, 3) faces and T_world_mesh; returns the geometry id that
    ``render`` reports per pixel (so labels come from the ray caster itself).
    """

    def __init__(self) -> None:
        import open3d as o3d

        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self.names: dict[int, str] = {}

    def add(self, vertices: np.ndarray, faces: np.ndarray, T_world_mesh: np.ndarray, name: str) -> int:
        o3d = self._o3d
        v = spatial.apply(T_world_mesh, vertices).astype(np.float32)
        gid = self._scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))
        self.names[int(gid)] = name
        return int(gid)

    def render(self, T_world_cam: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(depth, cos_incidence, geometry_id) images (H, W).

        depth: z-depth in metres (create_rays_pinhole's rays have unit z, so t_hit is z-depth),
        inf where nothing is hit; geometry_id: -1 for no hit.
        """
        o3d = self._o3d
        T_cam_world = spatial.invert(T_world_cam)
        # Open3D's pinhole rays put pixel corners at integer coordinates (pixel u's centre is
        # u + 0.5); peghole, like OpenCV, puts pixel centres at integers: shift cx, cy by +0.5.
        K_o3d = K.K.copy()
        K_o3d[:2, 2] += 0.5
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(K_o3d), o3d.core.Tensor(T_cam_world), K.width, K.height)
        ans = self._scene.cast_rays(rays, nthreads=0)
        depth = ans["t_hit"].numpy().astype(np.float64)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        gid[~np.isfinite(depth)] = -1
        n = ans["primitive_normals"].numpy()
        d = rays.numpy()[..., 3:]
        cos = np.abs(np.sum(n * d, axis=-1)) / np.maximum(np.linalg.norm(d, axis=-1), 1e-12)
        return depth, cos, gid
