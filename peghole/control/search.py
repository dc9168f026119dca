"""Search patterns for the hole (seed section 4.3): the Lissajous path of eq. 19 and the classic
Archimedean spiral as a baseline — pure functions of the time since contact, returning the
offset (x_e, y_e) in the peg frame's x–y plane, metres.

The search presses while it slides: the desired tip runs ``press_depth_m`` *under* the surface
("some millimetres under", section 4.4), so the admittance stiffness along z_e turns that depth
into the pressing force, F = K_z · depth. ``search_target`` builds that desired pose.

Defaults: the seed gives no amplitudes or frequencies for eq. 19. a = 6 mm covers its ~4 mm mean
hole error; 0.9 / 1.0 Hz (ratio 9:10, one full pattern in 10 s) leaves no point of the disc
farther than 0.7 mm from the path after one pattern (1.5 mm after 5 s, the seed's mean search
time), at a peak speed of 51 mm/s. Tune against the clearance and friction of the task.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.errors import ControlError
from peghole.spatial import check_transform, transform_from


class LissajousParams(BaseModel):
    """eq. 19: x_e = a_x sin(ω_x (t − t_c)), y_e = a_y sin(ω_y (t − t_c))."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    a_x_m: float = Field(0.006, gt=0.0, lt=0.1, description="amplitude along x_e, m")
    a_y_m: float = Field(0.006, gt=0.0, lt=0.1, description="amplitude along y_e, m")
    omega_x_rad_s: float = Field(2 * np.pi * 0.9, gt=0.0, description="frequency along x_e, rad/s")
    omega_y_rad_s: float = Field(2 * np.pi * 1.0, gt=0.0, description="frequency along y_e, rad/s")

    def period_s(self, max_denominator: int = 100) -> float | None:
        """Time after which the path repeats (s), or None if ω_x/ω_y is not a ratio of
        integers up to ``max_denominator``."""
        ratio = Fraction(self.omega_x_rad_s / self.omega_y_rad_s).limit_denominator(max_denominator)
        if abs(float(ratio) - self.omega_x_rad_s / self.omega_y_rad_s) > 1e-9:
            return None
        # ω_x = p ω_0 and ω_y = q ω_0 with p/q in lowest terms: the path repeats after 2π/ω_0
        return 2 * np.pi * ratio.numerator / self.omega_x_rad_s

    def peak_speed_m_s(self) -> float:
        return float(np.hypot(self.a_x_m * self.omega_x_rad_s, self.a_y_m * self.omega_y_rad_s))


class SpiralParams(BaseModel):
    """Archimedean spiral r = pitch · θ / 2π from the centre, travelled at a constant speed,
    out to ``max_radius_m`` (where it stays: the pattern is exhausted)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    pitch_m: float = Field(0.001, gt=0.0, lt=0.05, description="radial gap between turns, m")
    speed_m_s: float = Field(0.01, gt=0.0, lt=1.0, description="path speed, m/s")
    max_radius_m: float = Field(0.006, gt=0.0, lt=0.1, description="outer radius, m")

    def duration_s(self) -> float:
        """Time to reach ``max_radius_m``."""
        b = self.pitch_m / (2 * np.pi)
        return float(_spiral_arc_length(self.max_radius_m / b, b) / self.speed_m_s)


def lissajous(t: float | np.ndarray, params: LissajousParams | None = None, t_c: float = 0.0) -> np.ndarray:
    """eq. 19 at time ``t`` (s; contact at ``t_c``): (2,) or (N, 2) offset in m."""
    p = params or LissajousParams()
    tau = np.asarray(t, dtype=np.float64) - t_c
    return np.stack([p.a_x_m * np.sin(p.omega_x_rad_s * tau), p.a_y_m * np.sin(p.omega_y_rad_s * tau)], axis=-1)


def _spiral_arc_length(theta: np.ndarray, b: float) -> np.ndarray:
    """Arc length of r = b θ from θ = 0: (b/2)(θ √(1 + θ²) + asinh θ)."""
    return 0.5 * b * (theta * np.sqrt(1.0 + theta**2) + np.arcsinh(theta))


def spiral(t: float | np.ndarray, params: SpiralParams | None = None, t_c: float = 0.0) -> np.ndarray:
    """Archimedean spiral at time ``t`` (s; contact at ``t_c``) at constant path speed:
    (2,) or (N, 2) offset in m; held at the outer end after ``duration_s``."""
    p = params or SpiralParams()
    b = p.pitch_m / (2 * np.pi)
    s = p.speed_m_s * np.clip(np.asarray(t, dtype=np.float64) - t_c, 0.0, p.duration_s())
    # invert s(θ) = v t by Newton's method (s is convex, increasing; ds/dθ = b √(1 + θ²))
    theta = np.sqrt(2.0 * s / b)
    for _ in range(30):
        step = (_spiral_arc_length(theta, b) - s) / (b * np.sqrt(1.0 + theta**2))
        theta = np.maximum(theta - step, 0.0)
        if np.all(np.abs(step) < 1e-12):
            break
    r = b * theta
    return np.stack([r * np.cos(theta), r * np.sin(theta)], axis=-1)


def press_depth_m(force_N: float, stiffness_z_N_m: float) -> float:
    """How far under the surface to run the desired tip so that the admittance presses with
    ``force_N``: depth = F / K_z (m)."""
    if not force_N >= 0.0 or not stiffness_z_N_m > 0.0:
        raise ControlError(f"press_depth_m(force_N={force_N}, stiffness_z_N_m={stiffness_z_N_m}): need F ≥ 0 N "
                           "and K_z > 0 N/m (Table 1: 150 N/m)")
    return force_N / stiffness_z_N_m


def search_target(T_base_contact: np.ndarray, offset_xy_m: np.ndarray, press_depth: float) -> np.ndarray:
    """T_base_des of the search: the tip pose at contact (z_e along n̂, into the surface), moved
    by the pattern's offset in its x_e–y_e plane and ``press_depth`` (m) along z_e."""
    T = check_transform(T_base_contact, "T_base_contact")
    offset = np.asarray(offset_xy_m, dtype=np.float64).reshape(2)
    if np.abs(offset).max() > 0.1 or abs(press_depth) > 0.1:
        raise ControlError(f"search offset {offset} m / press depth {press_depth} m exceed 0.1 m; "
                           "lengths are metres — convert millimetres first")
    return T @ transform_from(p=np.array([offset[0], offset[1], press_depth]))


# --- the peg's yaw about the hole axis (square and rectangular holes) -------------------------------
def yaw_match(x_tool: np.ndarray, x_hole: np.ndarray, n: np.ndarray, symmetry: int) -> float:
    """The turn (rad, right hand about ``n``) that brings the peg's w side ``x_tool`` onto the
    nearest direction equivalent to the hole's ``x_hole`` under the opening's ``symmetry``
    (4: square, every 90°; 2: rectangle, every 180°; 1: a keyed bore, only the key itself):
    the result lies in (−π/s, π/s], so the wrist turns at most 45° for a square, 90° for a
    rectangle and 180° for a key. Both vectors are projected
    onto the plane normal to ``n`` first; ``symmetry`` 0 (round) needs no turn: 0."""
    if symmetry == 0:
        return 0.0
    if symmetry not in (1, 2, 4):
        raise ControlError(f"yaw_match: symmetry {symmetry} must be 0 (round), 1 (keyed), 2 (rect) or 4 (square)")
    n = np.asarray(n, float) / np.linalg.norm(n)
    a, b = (np.asarray(v, float) - (np.asarray(v, float) @ n) * n for v in (x_tool, x_hole))
    if np.linalg.norm(a) < 1e-9 or np.linalg.norm(b) < 1e-9:
        raise ControlError("yaw_match: x_tool and x_hole must not lie along n (they give the yaw about it)")
    yaw = float(np.arctan2(n @ np.cross(a, b), a @ b))  # signed angle from a to b about n
    period = 2 * np.pi / symmetry
    wrapped = float(np.mod(yaw + 0.5 * period, period) - 0.5 * period)
    return 0.5 * period if np.isclose(wrapped, -0.5 * period) else wrapped


def yaw_oscillation(t: float | np.ndarray, amplitude_rad: float, frequency_hz: float,
                    ramp_s: float = 0.0) -> np.ndarray:
    """The rotation search about the hole axis: ψ(t) = A min(t / ramp, 1) sin(2π f t) (rad),
    t the search's yaw clock (s). Pressing while it turns, the peg drops once its yaw passes
    within the capture window of the hole's (the xy analogue is eq. 19)."""
    if not amplitude_rad >= 0.0 or not frequency_hz > 0.0 or not ramp_s >= 0.0:
        raise ControlError(f"yaw_oscillation: amplitude {amplitude_rad} rad ≥ 0, frequency {frequency_hz} Hz > 0 "
                           f"and ramp {ramp_s} s ≥ 0 needed")
    t = np.asarray(t, dtype=np.float64)
    ramp = np.minimum(t / ramp_s, 1.0) if ramp_s > 0.0 else 1.0
    return amplitude_rad * ramp * np.sin(2 * np.pi * frequency_hz * t)
