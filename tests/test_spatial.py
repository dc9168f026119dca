"""SO(3) helpers of the 1 kHz loop (peghole.spatial): against finite differences, scipy and
Pinocchio."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from peghole.errors import PegholeError
from peghole.spatial import checked_pose, skew, so3_exp, so3_left_jacobian, so3_log, transform_from

T_BASE_DES = transform_from(Rotation.from_euler("xyz", [2.8, 0.3, -1.1]).as_matrix(), [0.5, -0.1, 0.2])


def test_left_jacobian_against_finite_differences():
    rng = np.random.default_rng(3)
    for _ in range(5):
        phi, dphi = rng.normal(size=3), rng.normal(size=3)
        eps = 1e-6
        Rp = Rotation.from_rotvec(phi + eps * dphi).as_matrix()
        Rm = Rotation.from_rotvec(phi - eps * dphi).as_matrix()
        R = Rotation.from_rotvec(phi).as_matrix()
        W = (Rp - Rm) / (2 * eps) @ R.T  # Ṙ Rᵀ = [ω]×
        np.testing.assert_allclose(W, skew(so3_left_jacobian(phi) @ dphi), atol=1e-7)
    np.testing.assert_allclose(so3_left_jacobian(np.full(3, 1e-9)), np.eye(3), atol=1e-8)


def test_so3_exp_log_match_scipy_at_every_angle():
    """The 1 kHz loop's Rodrigues exp and quaternion log agree with scipy, near 0 and π too."""
    rng = np.random.default_rng(5)
    for angle in [0.0, 1e-9, 1e-4, 0.3, 2.0, np.pi - 1e-7, np.pi]:
        for _ in range(20):
            axis = rng.normal(size=3)
            phi = axis / np.linalg.norm(axis) * angle
            R = Rotation.from_rotvec(phi).as_matrix()
            np.testing.assert_allclose(so3_exp(phi), R, atol=1e-12)
            np.testing.assert_allclose(so3_exp(so3_log(R)), R, atol=1e-12)
            assert np.linalg.norm(so3_log(R)) <= np.pi + 1e-12
    np.testing.assert_allclose(so3_log(Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()), [0.1, -0.2, 0.3],
                               atol=1e-12)


def test_checked_pose_refuses_what_check_transform_refuses():
    assert checked_pose(T_BASE_DES, "T") is not None
    for bad, msg in [(np.diag([1.0, 1.0, 2.0, 1.0]), "orthonormal"), (np.diag([1.0, 1.0, -1.0, 1.0]), "orthonormal"),
                     (np.full((4, 4), np.nan), "finite"), (np.eye(3), "finite")]:
        with pytest.raises(PegholeError, match=msg):
            checked_pose(bad, "T")
    T = T_BASE_DES.copy()
    T[3, 0] = 0.5
    with pytest.raises(PegholeError, match="last row"):
        checked_pose(T, "T")


def test_so3_helpers_agree_with_pinocchio():
    """The written-out helpers give Pinocchio's numbers (exp3, log3, skew; Jexp3(-phi) is the left
    Jacobian) - they are kept written out only so the control loop's last bits do not move."""
    import pinocchio as pin

    rng = np.random.default_rng(11)
    for scale in (1e-8, 1e-3, 0.5, 2.5):
        for _ in range(50):
            phi = rng.normal(size=3) * scale
            R = so3_exp(phi)
            np.testing.assert_allclose(R, pin.exp3(phi), atol=1e-14)
            np.testing.assert_allclose(so3_log(R), pin.log3(R), atol=1e-12)
            np.testing.assert_allclose(skew(phi), pin.skew(phi), atol=0)
            np.testing.assert_allclose(so3_left_jacobian(phi), pin.Jexp3(-phi), atol=1e-9)
