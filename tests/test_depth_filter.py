"""Mixed (flying) pixels out of a depth image (perception.depth_filter): the streaks a stereo
camera leaves along the rays at depth edges go, a noisy surface seen face-on or at 60 deg stays,
and a round hole's rim is lost all round, so its centre does not move."""

import numpy as np

from peghole.perception.depth_filter import shadow_pixels, without_shadow_pixels
from peghole.sensors.artifacts import flying_pixels
from peghole.sensors.camera import Intrinsics, View

K = Intrinsics.from_fov(640, 480, 87.0)  # the simulated D435 (CameraConfig)


def _plane(z0: float, tilt_deg: float = 0.0) -> np.ndarray:
    """z-depth of a plane z0 away, turned by tilt_deg about the camera's x axis."""
    v = np.arange(K.height, dtype=float)[:, None] - K.cy
    t = np.tan(np.radians(tilt_deg))
    return np.broadcast_to(z0 / (1.0 - t * v / K.fy), (K.height, K.width)).copy()


def test_a_noisy_surface_stays_face_on_and_at_45_deg():
    """0.5 m away with a D435's noise there (0.5 mm): face-on, and turned 45 deg (the rows near
    the centre, seen at 38-52 deg of incidence)."""
    rng = np.random.default_rng(0)
    rows = slice(int(K.cy) - 40, int(K.cy) + 40)
    for tilt in (0.0, 45.0):
        z = _plane(0.5, tilt) + rng.normal(0.0, 0.0005, (K.height, K.width))
        assert shadow_pixels(z, K, 15.0)[rows].mean() < 0.001, tilt  # measured 0 and 2e-4


def test_flying_pixels_at_a_step_are_removed():
    """A box 30 mm proud of the table; the simulator's mixed pixels along its edges (depth uniform
    between the near and the far side): after the filter, no pixel is left more than 3 mm off
    both surfaces, and the table and the box away from the edge keep their pixels."""
    z = _plane(0.5)
    box = (slice(160, 320), slice(220, 420))
    z[box] = 0.47
    truth = z.copy()
    mixed = flying_pixels(z, 0.01, 2, 1.0, np.random.default_rng(1))
    off = (np.abs(mixed - 0.5) > 0.003) & (np.abs(mixed - 0.47) > 0.003)
    assert off.sum() > 300  # the streaks are there
    kept = without_shadow_pixels(View(mixed, K, np.eye(4)), 15.0).depth
    left = (kept > 0) & (np.abs(kept - 0.5) > 0.003) & (np.abs(kept - 0.47) > 0.003)
    assert left.sum() <= 0.05 * off.sum(), (left.sum(), off.sum())  # measured 14 of 2308
    interior = np.zeros_like(z, bool)
    interior[170:310, 230:410] = True
    assert (kept[interior] == truth[interior]).all() and (kept[:140] > 0).all()


def test_a_hole_rim_is_lost_all_round():
    """A 10 mm hole 20 mm deep in a plate 0.4 m away, seen face-on: the pixels dropped around it
    are centred on it within a quarter of a pixel (the ring's own discretisation)."""
    z = _plane(0.4)
    v, u = np.mgrid[0:K.height, 0:K.width].astype(float)
    c = (K.cx + 7.3, K.cy - 4.6)
    r_px = 0.005 * K.fx / 0.4
    inside = (u - c[0]) ** 2 + (v - c[1]) ** 2 < r_px**2
    z[inside] = 0.42
    m = shadow_pixels(z, K, 15.0)
    assert m.sum() > 20
    uu, vv = u[m].mean(), v[m].mean()
    assert abs(uu - c[0]) < 0.25 and abs(vv - c[1]) < 0.25, (uu, vv, c)


def test_keeping_pixels_with_surface_neighbours_keeps_clean_rims():
    """keep_neighbours: a clean step's straight edges keep every pixel with 2 (the plain test drops
    the rim on both sides); on the simulator's streaks at its hard-world rate (half the band's
    pixels mixed) 3 still removes nine in ten."""
    z = _plane(0.5)
    z[160:320, 220:420] = 0.47
    assert shadow_pixels(z, K, 15.0).sum() > 1000  # the rims: measured 1436
    assert shadow_pixels(z, K, 15.0, keep_neighbours=2).sum() == 0
    mixed = flying_pixels(z, 0.01, 2, 0.5, np.random.default_rng(1))
    off = (np.abs(mixed - 0.5) > 0.003) & (np.abs(mixed - 0.47) > 0.003)
    left = off & ~shadow_pixels(mixed, K, 15.0, keep_neighbours=3)
    assert left.sum() <= 0.1 * off.sum(), (left.sum(), off.sum())  # measured 68 of 1175
