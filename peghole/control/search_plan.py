"""The search region and time budget from the localization's own stated uncertainty (issue #18).

A hole's estimate states its position uncertainty σ (m, per axis in the entry plane: the
``sigma_m`` of ``perception.holes.HoleEstimate``) and, for a square/rect hole, a yaw σ (deg).
The search then covers what the estimate says it may be off by:

* radius R = k σ (``skill.search.sigma_k``, 3: a 2D Gaussian error lies within 3σ with
  probability 1 − exp(−4.5) = 98.9 %), never below the configured spiral's own radius (so a
  small σ changes nothing) and clamped to the hole's neighbourhood: the peg, its centre at R,
  stays on the hole's own face (``face_radius_m``: neither a neighbouring hole nor the part's
  edge within R + the peg's radius);
* the spiral covers R at the hole's capture pitch (``InsertionPlan.search_config``); its path
  to R is L = (b/2)(θ√(1 + θ²) + asinh θ), b = pitch / 2π, θ = R / b (the exact arc length
  of r = bθ, ~ πR² / pitch), travelled at the spiral's speed;
* the spiral at most ``far_speed_m_s`` (20 mm/s: from outside, the peg's edge meets the rim
  edge-on, and at 30 mm/s the impact exceeded the force limit);
* the budget = ``budget_factor`` · L / speed + ``budget_extra_s`` (pauses over dips, local looks,
  a shaped hole's first yaw sweep), never below the configured timeout;
* a budget above ``max_search_s`` is refused before any motion, with the numbers
  (``InsertionRefused``: "stated uncertainty 9.0 mm needs a 141 s search ...; max 90 s").

With ``search.pattern: lissajous`` (the seed's eq. 19) the figure is grown instead: amplitude R on
both axes, the strands as far apart as the configured figure's (its frequency ratio p : q becomes
p' : p' + q − p, p' = ⌈p R / A⌉), the configured peak speed (at most ``far_speed_m_s``); its budget
is ``budget_factor`` periods + ``budget_extra_s``. It covers the square around R's circle and
its speed swings with the sine, so it needs several times the spiral's time for the same σ.

The yaw: a square/rect hole's rotation search sweeps ±max(``yaw_search_deg``, k σ_yaw) at the
same peak turn rate as the configured sweep (frequency scaled down by as much as the amplitude
grows: ±3° at 2 Hz and ±12° at 0.5 Hz both turn at most 38°/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole.control.search import _spiral_arc_length
from peghole.errors import InsertionRefused

#: a widened yaw sweep presses at this share of the press (docs "Square and rectangular holes": 0.3 with
#: ±12° at 0.5 Hz inserted a 10° yaw error at 0 mm; at the full 6 N the peg, turned on its corners, walked
#: ~1 mm off the spot)
WIDE_SWEEP_PRESS_RATIO = 0.3
MAX_RADIUS_M = 0.09  # SpiralParams.max_radius_m < 0.1 m, and the skill's offsets stay under 0.1 m


@dataclass(frozen=True)
class SearchRegion:
    """The scaled search of one hole (metres, seconds)."""

    sigma_m: float
    wanted_m: float  # k σ
    radius_m: float  # the spiral's outer radius: max(configured, min(k σ, neighbourhood))
    clamp_m: float | None  # the neighbourhood (None: not checked)
    pitch_m: float
    path_m: float  # the spiral's path length to radius_m
    budget_s: float  # the search timeout
    speed_m_s: float = 0.03  # the spiral's path speed (far_speed_m_s where that is slower)
    lissajous: object | None = None  # LissajousParams: the configured figure grown to radius_m (pattern lissajous)

    @property
    def clamped(self) -> bool:
        return self.radius_m < self.wanted_m - 1e-9

    @property
    def reach_m(self) -> float:
        """How far the tip goes from the estimated axis: the spiral's radius, a Lissajous square's corner."""
        return self.radius_m * (np.sqrt(2.0) if self.lissajous is not None else 1.0)


def spiral_path_m(radius_m: float, pitch_m: float) -> float:
    """Arc length (m) of the Archimedean spiral r = pitch θ / 2π from the centre to ``radius_m``."""
    b = pitch_m / (2 * np.pi)
    return float(_spiral_arc_length(np.asarray(radius_m / b), b))


def search_region(search, sigma_m: float, pitch_m: float, neighbourhood_m: float | None = None,
                  hole: str = "?") -> SearchRegion | None:
    """The search of a hole whose estimate states ``sigma_m`` (m) with the spiral at ``pitch_m``
    (the plan's capture pitch), or None when the scaling does not apply (``search.sigma_k`` None,
    or k σ within the configured spiral radius: the configured search stands). Raises
    ``InsertionRefused`` when the budget exceeds ``search.max_search_s``."""
    k = search.sigma_k
    if k is None or not np.isfinite(sigma_m):
        return None
    if sigma_m < 0.0:
        raise InsertionRefused(f"hole {hole!r}: stated position uncertainty {sigma_m * 1e3:.2f} mm is negative; "
                               "sigma_m is a standard deviation in metres")
    wanted = k * sigma_m
    lis = search.pattern == "lissajous"
    base = max(search.lissajous.a_x_m, search.lissajous.a_y_m) if lis else search.spiral.max_radius_m
    if wanted <= base:
        return None
    radius = wanted if neighbourhood_m is None else max(min(wanted, neighbourhood_m), base)
    radius = min(radius, MAX_RADIUS_M)
    far = np.inf if search.far_speed_m_s is None else search.far_speed_m_s
    figure = None
    if lis:  # the seed's figure grown to the region at its own strand density and peak speed
        speed = min(search.lissajous.peak_speed_m_s(), far)
        figure = scaled_lissajous(search.lissajous, radius, speed)
        path = lissajous_path_m(figure)
        duration = lissajous_period_s(figure)
        what = f"a {figure.omega_x_rad_s / figure.omega_y_rad_s:.3f} Lissajous figure of ±{radius * 1e3:.1f} mm"
    else:
        speed = min(search.spiral.speed_m_s, far)
        path = spiral_path_m(radius, pitch_m)
        duration = path / speed
        what = f"a {pitch_m * 1e3:.2f} mm pitch spiral out to {k:g}σ = {radius * 1e3:.1f} mm"
    budget = search.budget_factor * duration + search.budget_extra_s
    if budget > search.max_search_s:
        raise InsertionRefused(
            f"hole {hole!r}: stated uncertainty {sigma_m * 1e3:.1f} mm needs a {budget:.0f} s search "
            f"({what} at {speed * 1e3:.0f} mm/s); max {search.max_search_s:g} s "
            "(skill.search.max_search_s): measure the hole better (a closer view) or raise the maximum")
    return SearchRegion(sigma_m=float(sigma_m), wanted_m=float(wanted), radius_m=float(radius),
                        clamp_m=neighbourhood_m, pitch_m=float(pitch_m), path_m=path,
                        budget_s=float(max(budget, search.timeout_s)), speed_m_s=float(speed), lissajous=figure)


def scaled_lissajous(params, radius_m: float, peak_speed_m_s: float):
    """The configured Lissajous figure (eq. 19) grown to amplitude ``radius_m`` on both axes with
    the same gap between its strands: the frequency ratio p : q (the figure's own, in lowest terms)
    becomes p' : p' + (q - p) with p' = ceil(p R / A), A the configured larger amplitude (the
    strands of an n : n + 1 figure lie ~ pi A / n apart); the base frequency then gives the figure
    the peak path speed ``peak_speed_m_s`` (|v| peaks at R w0 sqrt(p'^2 + q'^2))."""
    from fractions import Fraction
    from math import gcd

    ratio = Fraction(params.omega_x_rad_s / params.omega_y_rad_s).limit_denominator(100)
    p, q = ratio.numerator, ratio.denominator
    a = max(params.a_x_m, params.a_y_m)
    p2 = max(int(np.ceil(p * radius_m / a - 1e-9)), 1)
    while True:  # in lowest terms (a common factor would trace a coarser figure), not both odd where the
        q2 = p2 + (q - p)  # configured one is not (sin/sin with both odd is an open, retraced curve)
        if q2 >= 1 and gcd(p2, q2) == 1 and ((p2 + q2) % 2 == 1 or (p + q) % 2 == 0):
            break
        p2 += 1
    w0 = peak_speed_m_s / (radius_m * np.hypot(p2, q2))
    return params.model_copy(update={"a_x_m": float(radius_m), "a_y_m": float(radius_m),
                                     "omega_x_rad_s": float(p2 * w0), "omega_y_rad_s": float(q2 * w0)})


def lissajous_period_s(params) -> float:
    """One period (s) of a figure whose frequency ratio is rational: 2 pi p / w_x for w_x : w_y = p : q
    in lowest terms (any denominator, unlike ``LissajousParams.period_s``'s search up to 100)."""
    from fractions import Fraction

    ratio = Fraction(params.omega_x_rad_s / params.omega_y_rad_s).limit_denominator(10**6)
    return float(2 * np.pi * ratio.numerator / params.omega_x_rad_s)


def lissajous_path_m(params, samples: int = 20000) -> float:
    """The figure's path length over one period (m), by the trapezoid rule on its speed."""
    T = lissajous_period_s(params)
    t = np.linspace(0.0, T, samples)
    v = np.hypot(params.a_x_m * params.omega_x_rad_s * np.cos(params.omega_x_rad_s * t),
                 params.a_y_m * params.omega_y_rad_s * np.cos(params.omega_y_rad_s * t))
    return float(np.trapezoid(v, t))


def yaw_sweep(amplitude_deg: float, frequency_hz: float, yaw_sigma_deg: float | None, k: float | None,
              symmetry: int) -> tuple[float, float]:
    """(amplitude deg, frequency Hz) of the rotation search for a stated yaw σ: the amplitude
    max(configured, k σ), at most half the opening's symmetry period (45° square, 90° rect), the
    frequency scaled so the peak turn rate stays the configured one's."""
    if yaw_sigma_deg is None or k is None or not symmetry or not np.isfinite(yaw_sigma_deg):
        return amplitude_deg, frequency_hz
    amp = min(max(amplitude_deg, k * yaw_sigma_deg), 180.0 / symmetry)
    if amp <= amplitude_deg or amplitude_deg <= 0.0:
        return amplitude_deg, frequency_hz
    return float(amp), float(frequency_hz * amplitude_deg / amp)


def face_radius_m(mesh, hole, peg_radius_m: float, tol_m: float = 0.003, step_m: float = 0.0005,
                  r_max_m: float = MAX_RADIUS_M, n_angles: int = 72) -> float:
    """How far (m) the peg's centre may go from the hole's centre with its whole tip still on the
    hole's own face: rays down the axis on circles of growing radius (from the hole's rim + 0.5 mm
    out to ``r_max_m`` + the peg's radius) must hit the part within ``tol_m`` of the entry plane;
    the first circle where one misses (the part's edge) or goes deep (another hole, a step) less
    the peg's radius is the answer. ``mesh`` and ``hole`` in the part frame."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    T = hole.frame()
    x, y, n = T[:3, 0], T[:3, 1], T[:3, 2]
    r0 = 0.5 * hole.diameter + 0.0005
    radii = np.arange(r0, r_max_m + peg_radius_m + 1e-12, step_m)
    ang = np.linspace(0.0, 2 * np.pi, n_angles, endpoint=False)
    lift = 0.02  # rays start this far above the entry plane
    pts = (hole.center[None, None] + radii[:, None, None] * (np.cos(ang)[None, :, None] * x
                                                             + np.sin(ang)[None, :, None] * y)
           + lift * n).reshape(-1, 3)
    rays = np.concatenate([pts, np.broadcast_to(-n, pts.shape)], axis=1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(len(radii), n_angles)
    off = ~np.isfinite(t) | (np.abs(t - lift) > tol_m)
    bad = np.flatnonzero(off.any(axis=1))
    if not len(bad):
        return float(r_max_m)
    return float(max(radii[bad[0]] - step_m - peg_radius_m, 0.0))
