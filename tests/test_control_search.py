"""Search patterns (eq. 19 and the spiral baseline): coverage, pitch, amplitudes, pressing."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial import cKDTree

from peghole.control.admittance import AdmittanceGains
from peghole.control.search import (LissajousParams, SpiralParams, lissajous, press_depth_m, search_target,
                                    spiral)
from peghole.errors import ControlError
from peghole.spatial import frame_from_axis


def _disc(radius: float, n: int = 101) -> np.ndarray:
    g = np.mgrid[-radius:radius:n * 1j, -radius:radius:n * 1j].reshape(2, -1).T
    return g[np.hypot(*g.T) <= radius]


def _max_gap(path: np.ndarray, radius: float) -> float:
    """Farthest any point of the disc lies from the path (m)."""
    return float(cKDTree(path).query(_disc(radius))[0].max())


def test_lissajous_is_eq19_and_respects_amplitudes():
    p = LissajousParams(a_x_m=0.004, a_y_m=0.007, omega_x_rad_s=5.0, omega_y_rad_s=6.0)
    t = np.arange(0.0, 20.0, 1e-3)
    xy = lissajous(t, p, t_c=1.5)
    np.testing.assert_allclose(xy[:, 0], 0.004 * np.sin(5.0 * (t - 1.5)))
    np.testing.assert_allclose(xy[:, 1], 0.007 * np.sin(6.0 * (t - 1.5)))
    assert np.abs(xy[:, 0]).max() <= 0.004 and np.abs(xy[:, 1]).max() <= 0.007
    assert np.abs(xy[:, 0]).max() > 0.004 * 0.999 and np.abs(xy[:, 1]).max() > 0.007 * 0.999
    np.testing.assert_array_equal(lissajous(1.5, p, t_c=1.5), [0.0, 0.0])  # starts at the estimate
    assert lissajous(0.3).shape == (2,)


def test_lissajous_defaults_cover_the_disc():
    p = LissajousParams()
    assert p.period_s() == pytest.approx(10.0)
    t = np.arange(0.0, p.period_s(), 1e-3)
    gap = _max_gap(lissajous(t, p), p.a_x_m)
    gap_5s = _max_gap(lissajous(t[t < 5.0], p), p.a_x_m)
    print(f"\nLissajous a = {p.a_x_m * 1e3:.0f} mm: max gap {gap * 1e3:.2f} mm after a period, "
          f"{gap_5s * 1e3:.2f} mm after 5 s; peak speed {p.peak_speed_m_s() * 1e3:.0f} mm/s")
    assert gap < 0.8e-3 and gap_5s < 1.6e-3
    np.testing.assert_allclose(lissajous(t[:100] + p.period_s(), p), lissajous(t[:100], p), atol=1e-12)


def test_spiral_radius_grows_by_the_pitch_each_turn():
    p = SpiralParams(pitch_m=0.0015, speed_m_s=0.02, max_radius_m=0.01)
    t = np.linspace(0.0, p.duration_s(), 20001)
    xy = spiral(t, p)
    r = np.hypot(*xy.T)
    theta = np.unwrap(np.arctan2(xy[:, 1], xy[:, 0]))
    np.testing.assert_allclose(r[1:], p.pitch_m * theta[1:] / (2 * np.pi), atol=1e-9)  # r = pitch θ / 2π
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / (t[1] - t[0])
    np.testing.assert_allclose(speed[10:], p.speed_m_s, rtol=1e-3)  # constant path speed
    assert r[-1] == pytest.approx(p.max_radius_m, rel=1e-6) and r.max() <= p.max_radius_m * (1 + 1e-9)
    np.testing.assert_allclose(spiral(p.duration_s() + 5.0, p), xy[-1], atol=1e-6)  # exhausted: holds
    assert _max_gap(xy, p.max_radius_m) < p.pitch_m  # covers its disc to the pitch


def test_pressing_depth_and_search_target():
    K_z = AdmittanceGains().K_p[2]
    depth = press_depth_m(0.75, K_z)
    assert depth == pytest.approx(0.005)  # 0.75 N at Table 1's 150 N/m: "some millimetres under"
    n_hat = np.array([0.1, -0.2, -1.0])
    T_contact = frame_from_axis(n_hat, np.array([0.5, 0.1, 0.2]))
    T_des = search_target(T_contact, [0.003, -0.002], depth)
    d = T_des[:3, 3] - T_contact[:3, 3]
    n = n_hat / np.linalg.norm(n_hat)
    assert d @ n == pytest.approx(depth)  # under the surface, along n̂
    assert np.linalg.norm(d - (d @ n) * n) == pytest.approx(np.hypot(0.003, 0.002))
    np.testing.assert_allclose(T_des[:3, :3], T_contact[:3, :3])


def test_bad_parameters():
    with pytest.raises(ValidationError):
        LissajousParams(a_x_m=-0.001)
    with pytest.raises(ValidationError):
        LissajousParams(a_x_m=6.0)  # millimetres passed as metres
    with pytest.raises(ControlError, match="millimetres"):
        search_target(np.eye(4), [3.0, 2.0], 0.005)
    with pytest.raises(ControlError, match="K_z"):
        press_depth_m(1.0, 0.0)
    assert LissajousParams(omega_x_rad_s=1.0, omega_y_rad_s=np.pi).period_s() is None
