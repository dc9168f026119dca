"""Pinhole intrinsics, one depth capture (``View``) and depth-image <-> point-cloud conversion."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole.errors import SensorError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera: focal lengths and principal point in pixels, image size."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @staticmethod
    def from_fov(width: int, height: int, hfov_deg: float) -> "Intrinsics":
        """Square pixels, principal point at the image centre, given horizontal field of view."""
        f = 0.5 * width / np.tan(0.5 * np.radians(hfov_deg))
        return Intrinsics(width, height, f, f, 0.5 * width - 0.5, 0.5 * height - 0.5)

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) pixel coordinates (u, v)."""
        z = p_cam[:, 2]
        return np.column_stack([self.fx * p_cam[:, 0] / z + self.cx, self.fy * p_cam[:, 1] / z + self.cy])


@dataclass
class View:
    """One depth capture: z-depth image (H, W) in metres (0/NaN = no return), the camera's
    intrinsics and the pose the robot believes the camera had, T_base_cam."""

    depth: np.ndarray
    K: Intrinsics
    T_base_cam: np.ndarray


def points_from_depth(depth: np.ndarray, K: Intrinsics, min_z: float = 1e-3,
                      window: tuple[int, int, int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a z-depth image (H, W) in metres to (N, 3) camera-frame points.

    Pixels that are 0, NaN or below ``min_z`` are invalid (no return). ``window`` = (u0, u1, v0,
    v1) restricts to the pixels u0 <= u < u1, v0 <= v < v1. Also returns the (N,) flat pixel
    indices (into the whole image) of the valid pixels.
    """
    depth = np.asarray(depth)
    if depth.shape != (K.height, K.width):
        raise SensorError(f"depth image has shape {depth.shape}, the intrinsics say {(K.height, K.width)}")
    u0, u1, v0, v1 = window if window is not None else (0, K.width, 0, K.height)
    sub = depth[v0:v1, u0:u1]
    with np.errstate(invalid="ignore"):
        vs, us = np.nonzero(np.isfinite(sub) & (sub > min_z))
    z = sub[vs, us].astype(np.float64)
    u, v = us + u0, vs + v0
    x = (u - K.cx) * z / K.fx
    y = (v - K.cy) * z / K.fy
    return np.column_stack([x, y, z]), v * K.width + u
