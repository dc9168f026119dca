"""SE(3) helpers over numpy arrays.

Every pose is a (4, 4) float64 homogeneous matrix named ``T_<to>_<from>``: it maps points from
frame <from> to frame <to>, ``p_to = T_to_from @ p_from``; compose as ``T_a_c = T_a_b @ T_b_c``.
Rotations use scipy's Rotation, except the SO(3) section at the end, written out for the 1 kHz
control loop; angles are radians, lengths metres.
"""

from __future__ import annotations

import math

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


# ----------------------------------------------------------------------------- SO(3) for the control loop
#
# Rotation vectors φ (3,) in rad, R = exp([φ]×). These run at 1 kHz in the admittance filter and
# the CLIK task, so they are written out in floats rather than through scipy's Rotation (~20 µs a
# call). Pinocchio's exp3 / Jexp3 / skew are faster still and agree to 1e-15 (exp) and 5e-11 (the
# Jacobian near |φ| = 1e-5, where these series switch) - but the contact simulation amplifies
# any last-bit change: with them, benchmarks/insertion.py --trials 6 moved its peak force by
# 0.12 N on the same seeds. tests/test_spatial.py checks them against Pinocchio, scipy and finite differences.

_I3 = np.eye(3)


def skew(v: np.ndarray) -> np.ndarray:
    """S(v), (3, 3): S(v) w = v × w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_left_jacobian(phi: np.ndarray) -> np.ndarray:
    """T(φ), (3, 3): the angular velocity ``Ṙ Rᵀ = [T(φ) φ̇]×`` of ``R = exp([φ]×)`` (the left
    Jacobian of SO(3); Pinocchio's Jexp3(−φ))."""
    theta = math.sqrt(float(phi @ phi))
    S = skew(phi)
    if theta < 1e-6:  # series: I + S/2 + S²/6
        return _I3 + 0.5 * S + S @ S / 6.0
    return (_I3 + (1.0 - math.cos(theta)) / theta**2 * S
            + (theta - math.sin(theta)) / theta**3 * S @ S)


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """exp([φ]×), (3, 3), by Rodrigues' formula (the rotation of rotation vector φ, rad)."""
    theta = math.sqrt(float(phi @ phi))
    S = skew(phi)
    if theta < 1e-6:  # series: I + S + S²/2
        return _I3 + S + 0.5 * S @ S
    return _I3 + math.sin(theta) / theta * S + (1.0 - math.cos(theta)) / theta**2 * S @ S


def so3_log(R: np.ndarray) -> np.ndarray:
    """The rotation vector φ (3,) rad, |φ| ≤ π, with exp([φ]×) = R — via the quaternion
    (Shepperd's largest-component method), accurate at every angle including π."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = np.asarray(R, dtype=np.float64).ravel().tolist()
    tr = r00 + r11 + r22
    if tr >= max(r00, r11, r22):
        w = 0.5 * math.sqrt(max(1.0 + tr, 0.0))
        x, y, z = (r21 - r12) / (4 * w), (r02 - r20) / (4 * w), (r10 - r01) / (4 * w)
    elif r00 >= r11 and r00 >= r22:
        x = 0.5 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        w, y, z = (r21 - r12) / (4 * x), (r01 + r10) / (4 * x), (r02 + r20) / (4 * x)
    elif r11 >= r22:
        y = 0.5 * math.sqrt(max(1.0 - r00 + r11 - r22, 0.0))
        w, x, z = (r02 - r20) / (4 * y), (r01 + r10) / (4 * y), (r12 + r21) / (4 * y)
    else:
        z = 0.5 * math.sqrt(max(1.0 - r00 - r11 + r22, 0.0))
        w, x, y = (r10 - r01) / (4 * z), (r02 + r20) / (4 * z), (r12 + r21) / (4 * z)
    if w < 0.0:  # the shorter way round
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return np.array([2.0 * x, 2.0 * y, 2.0 * z])  # small angle: φ ≈ 2 v
    angle = 2.0 * math.atan2(s, w)
    return np.array([x, y, z]) * (angle / s)


def checked_pose(T: np.ndarray, name: str, tol: float = 1e-6) -> np.ndarray:
    """``check_transform`` for the 1 kHz loop: the same tests (finite (4, 4), orthonormal
    rotation with det +1, last row [0, 0, 0, 1]) in a few µs instead of ~25 µs."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        return check_transform(T, name, tol)
    a, b, c, _, d, e, f, _, g, h, i, _, l0, l1, l2, l3 = T.ravel().tolist()
    # R Rᵀ − I, entry by entry, and det R
    rr = ((a * a + b * b + c * c - 1.0), (d * d + e * e + f * f - 1.0), (g * g + h * h + i * i - 1.0),
          (a * d + b * e + c * f), (a * g + b * h + c * i), (d * g + e * h + f * i))
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    ok = (math.isfinite(sum(T.ravel().tolist())) and max(abs(x) for x in rr) <= tol and abs(det - 1.0) <= tol
          and abs(l0) <= tol and abs(l1) <= tol and abs(l2) <= tol and abs(l3 - 1.0) <= tol)
    return T if ok else check_transform(T, name, tol)  # the slow path raises with its message


def random_rotation(rng: np.random.Generator, angle_rad: float) -> np.ndarray:
    """A rotation (3, 3) by exactly ``angle_rad`` about an axis drawn uniformly on the sphere."""
    axis = rng.normal(size=3)
    return rotvec_to_matrix(axis / np.linalg.norm(axis) * angle_rad)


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
