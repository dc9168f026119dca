"""Admittance filter (eq. 13–14): step responses against the analytic second-order system."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from peghole.control.admittance import AdmittanceFilter, AdmittanceGains
from peghole.errors import ControlError
from peghole.spatial import so3_left_jacobian, transform_from

DT = 1e-3
T_BASE_DES = transform_from(Rotation.from_euler("xyz", [2.8, 0.3, -1.1]).as_matrix(), [0.5, -0.1, 0.2])


def step_response(t: np.ndarray, M: float, D: float, K: float, u: float) -> np.ndarray:
    """x(t) of M ẍ + D ẋ + K x = u·1(t), x(0) = ẋ(0) = 0 (under- or over-damped)."""
    wn, zeta = np.sqrt(K / M), D / (2.0 * np.sqrt(K * M))
    if zeta < 1.0:
        wd = wn * np.sqrt(1.0 - zeta**2)
        decay = np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / np.sqrt(1.0 - zeta**2) * np.sin(wd * t))
    else:
        r1, r2 = -wn * (zeta - np.sqrt(zeta**2 - 1)), -wn * (zeta + np.sqrt(zeta**2 - 1))
        decay = (r2 * np.exp(r1 * t) - r1 * np.exp(r2 * t)) / (r2 - r1)
    return u / K * (1.0 - decay)


def _run(filt: AdmittanceFilter, h_base: np.ndarray, seconds: float):
    n = int(round(seconds / filt.dt))
    disp, poses = [], []
    for _ in range(n):
        poses.append(filt.step(h_base, T_BASE_DES))
        disp.append(filt.displacement)
    return np.arange(1, n + 1) * filt.dt, disp, poses


def test_table1_defaults():
    g = AdmittanceGains()
    assert g.M_p == (15, 15, 15, 0.5, 0.5, 0.5) and g.D_p == (30, 30, 30, 1, 1, 1)
    assert g.K_p == (45, 45, 150, 1.5, 1.5, 1.5)
    np.testing.assert_allclose(g.natural_frequency()[:3], [np.sqrt(3), np.sqrt(3), np.sqrt(10)])


@pytest.mark.parametrize("gains", [AdmittanceGains(),
                                   AdmittanceGains(M_p=(2, 3, 4, .1, .2, .3), D_p=(200, 10, 40, 5, 1, .4),
                                                   K_p=(500, 100, 900, 10, 3, 2))])
def test_translational_step_matches_analytic(gains):
    f_tool = np.array([2.0, -1.0, 3.0])  # N along the peg frame's axes
    h_base = np.concatenate([T_BASE_DES[:3, :3] @ f_tool, np.zeros(3)])
    t, disp, poses = _run(AdmittanceFilter(gains, DT), h_base, 6.0)
    disp = np.asarray(disp)
    for i in range(3):
        expected = step_response(t, gains.M_p[i], gains.D_p[i], gains.K_p[i], f_tool[i])
        np.testing.assert_allclose(disp[:, i], expected, atol=1e-10)
    np.testing.assert_allclose(disp[:, 3:], 0.0, atol=1e-15)
    # eq. 14: the reference sits at p_d + R_d Δp
    np.testing.assert_allclose(poses[-1][:3, 3], T_BASE_DES[:3, 3] + T_BASE_DES[:3, :3] @ disp[-1, :3], atol=1e-12)


@pytest.mark.slow
def test_rotational_step_about_a_tilted_axis_matches_analytic():
    gains = AdmittanceGains()  # equal rotational gains on the three axes
    axis = np.array([1.0, 2.0, -1.0]) / np.sqrt(6.0)
    mu = 0.4  # N·m about the axis, in the peg frame
    h_base = np.concatenate([np.zeros(3), T_BASE_DES[:3, :3] @ (mu * axis)])
    t, disp, poses = _run(AdmittanceFilter(gains, DT), h_base, 8.0)
    expected = step_response(t, gains.M_p[3], gains.D_p[3], gains.K_p[3], mu)
    angles = np.array([np.linalg.norm(Rotation.from_matrix(T_BASE_DES[:3, :3].T @ T[:3, :3]).as_rotvec())
                       for T in poses])
    np.testing.assert_allclose(angles, expected, atol=1e-10)
    np.testing.assert_allclose(np.asarray(disp)[:, 3:] @ axis, expected, atol=1e-10)
    assert expected[-1] == pytest.approx(mu / 1.5, rel=1e-3)  # settles at μ / K


def test_general_moment_settles_at_the_static_equilibrium():
    """A moment on all three axes with unequal stiffness: the nonlinear map T(φ)ᵀ couples the
    axes, and the filter settles where K φ = T(φ)ᵀ μ."""
    gains = AdmittanceGains(K_p=(45, 45, 150, 1.0, 2.0, 3.0))
    mu = np.array([0.5, -0.8, 1.2])
    filt = AdmittanceFilter(gains, dt=0.01)
    _run(filt, np.concatenate([np.zeros(3), T_BASE_DES[:3, :3] @ mu]), 40.0)
    phi = filt.displacement[3:]
    np.testing.assert_allclose(np.asarray(gains.K_p[3:]) * phi, so3_left_jacobian(phi).T @ mu, atol=1e-9)
    assert np.linalg.norm(phi) > 0.5  # large enough for the coupling to matter


def test_reference_twist_is_the_rate_of_the_reference_pose():
    filt = AdmittanceFilter(dt=DT)
    h = np.array([3.0, 1.0, -2.0, 0.2, -0.3, 0.1])
    for _ in range(300):
        T0 = filt.step(h, T_BASE_DES)
    twist0 = filt.twist_ref
    T1 = filt.step(h, T_BASE_DES)
    twist1 = filt.twist_ref
    v_fd = (T1[:3, 3] - T0[:3, 3]) / DT
    w_fd = Rotation.from_matrix(T1[:3, :3] @ T0[:3, :3].T).as_rotvec() / DT
    np.testing.assert_allclose(v_fd, 0.5 * (twist0[:3] + twist1[:3]), rtol=1e-3, atol=1e-7)
    np.testing.assert_allclose(w_fd, 0.5 * (twist0[3:] + twist1[3:]), rtol=1e-3, atol=1e-7)


def test_bad_inputs():
    with pytest.raises(ValidationError):
        AdmittanceGains(M_p=(0, 15, 15, 0.5, 0.5, 0.5))
    filt = AdmittanceFilter()
    with pytest.raises(ControlError, match="h_ext"):
        filt.step(np.zeros(3), T_BASE_DES)
