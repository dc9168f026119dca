"""SE(3) helpers over numpy arrays.

Every pose is a (4, 4) float64 homogeneous matrix named ``T_<to>_<from>``: it maps points from
frame <from> to frame <to>, ``p_to = T_to_from @ p_from``; compose as ``T_a_c = T_a_b @ T_b_c``.
Rotations use scipy's Rotation; angles are radians, lengths metres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from peghole.errors import PegholeError


def check_transform(T: np.ndarray, name: str = "T", tol: float = 1e-6) -> np.ndarray:
    """Validate a homogeneous transform; return it as float64 (4, 4).

    A rotation part off orthonormal by more than ``tol`` but at most ``ORTHONORMAL_TOL`` (1e-3:
    text files with 6 decimals are off by ~1e-6, recorded trajectories by ~1e-4) is replaced by
    the nearest rotation with a ``TransformWarning``; beyond that it is refused with the figure."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise PegholeError(f"{name} must be a finite (4, 4) transform, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > tol or abs(np.linalg.det(R) - 1.0) > tol:
        return orthonormalize_transform(T, name, tol)
    if np.abs(T[3] - [0, 0, 0, 1]).max() > tol:
        raise PegholeError(f"{name} must have last row [0, 0, 0, 1]")
    return T


def transform_from(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """Build T from a rotation matrix (3, 3) and a translation (3,)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if p is not None:
        T[:3, 3] = p
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: T_b_a from T_a_b."""
    R, p = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ p
    return Ti


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Transform (N, 3) points by T."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


def rotate(T: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate (N, 3) or (3,) direction vectors by T (no translation)."""
    return np.asarray(vectors, dtype=np.float64) @ T[:3, :3].T


def rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix()


def transform_from_rotvec(rotvec: np.ndarray, p: np.ndarray) -> np.ndarray:
    return transform_from(rotvec_to_matrix(rotvec), p)


def rotation_angle(R: np.ndarray) -> float:
    """Angle (rad) of a rotation matrix."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation distance in metres, rotation angle in radians) between two poses."""
    dT = invert(T_a) @ T_b
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), rotation_angle(dT[:3, :3])


def angle_between(u: np.ndarray, v: np.ndarray) -> float:
    """Angle (rad) between two 3-vectors."""
    u = np.asarray(u, float)
    v = np.asarray(v, float)
    c = np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v))
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam of a camera at ``eye`` looking at ``target`` (optical convention: z forward,
    x right, y down in the image)."""
    eye = np.asarray(eye, float)
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking along up: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0])
        if np.linalg.norm(x) < 1e-9:
            x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return transform_from(np.column_stack([x, y, z]), eye)


def frame_from_axis(axis: np.ndarray, origin: np.ndarray | None = None) -> np.ndarray:
    """A transform whose z axis is ``axis`` (unit), x/y chosen deterministically."""
    z = np.asarray(axis, float) / np.linalg.norm(axis)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - np.dot(ref, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return transform_from(np.column_stack([x, y, z]), origin)


def perturb(T: np.ndarray, rng: np.random.Generator, sigma_t: float, sigma_r: float) -> np.ndarray:
    """T composed with a small random motion: Gaussian translation (m) and rotation vector (rad)
    of the given per-axis standard deviations, applied in T's own frame."""
    dT = transform_from_rotvec(rng.normal(scale=sigma_r, size=3), rng.normal(scale=sigma_t, size=3))
    return T @ dT


# ----------------------------------------------------------------- tolerant transforms (issue #24)

ORTHONORMAL_TOL = 1e-3  # largest |R Rᵀ - I| (or |det R - 1|) that check_transform repairs


class TransformWarning(UserWarning):
    """A transform was accepted after a repair (its rotation orthonormalized); the message says by how much."""


def orthonormality_error(R: np.ndarray) -> float:
    """max(|R Rᵀ - I|, |det R - 1|) of a (3, 3) matrix."""
    R = np.asarray(R, dtype=np.float64)
    return float(max(np.abs(R @ R.T - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0)))


def orthonormalize_transform(T: np.ndarray, name: str = "T", tol: float = 1e-6,
                             max_error: float = ORTHONORMAL_TOL) -> np.ndarray:
    """T with its rotation part replaced by the nearest rotation (SVD, Frobenius norm) and its last
    row set to [0, 0, 0, 1], when the rotation is off by at most ``max_error``; silent up to
    ``tol``, a ``TransformWarning`` above it; a PegholeError with the figure beyond ``max_error``."""
    import warnings

    T = np.asarray(T, dtype=np.float64)
    err = orthonormality_error(T[:3, :3])
    row = float(np.abs(T[3] - [0, 0, 0, 1]).max())
    if err > max_error:
        raise PegholeError(f"{name} has a rotation part that is not orthonormal: max(|R Rᵀ - I|, |det R - 1|) = "
                           f"{err:.3g}, more than the tolerance {max_error:g}; give a rotation matrix "
                           "(re-orthonormalize it, or check the file's row/column order)")
    if row > max_error:
        raise PegholeError(f"{name} must have last row [0, 0, 0, 1], it is off by {row:.3g}")
    if max(err, row) <= tol:
        return T
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = T[:3, 3]
    warnings.warn(f"{name}: rotation part off orthonormal by {err:.2g} (tolerance {max_error:g}): replaced by the "
                  "nearest rotation", TransformWarning, stacklevel=3)
    return out
