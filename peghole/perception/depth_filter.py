"""Mixed ("flying") pixels out of a depth image: the shadow-point test on the image grid.

At a depth edge a stereo camera's matching window straddles the near and the far surface, and
the pixel returns a depth somewhere between them (Giancola et al. 2018, sec. 5.3): a streak of
points along the viewing rays. Seen from the camera, such a point and its image neighbours form
a segment almost parallel to its ray — no real surface the camera can measure looks like that.
The test (the "shadow" or "veil" point filter of laser scanners, here over the image's four
neighbours): a pixel is dropped when the segment to a valid neighbour lies within
``min_angle_deg`` of its ray and is longer along the ray than ``min_jump_m`` (so a noisy surface,
whose neighbours differ by the noise, is not taken for a streak). A surface seen at more than
about 90° − ``min_angle_deg`` of incidence goes with it where its neighbours differ by more
than the jump (the camera's grazing returns, which the dropouts already thin), and so does the
one-pixel rim on either side of every real depth edge: the rim of a round hole is lost all round,
so its centre does not move. ``keep_neighbours`` > 0 keeps a pixel that has at least that many
neighbours on its own surface (segments that are no streak): a real edge's pixels have two or
three, a mixed pixel in a streak mostly none or one — the rims stay, some streak pixels too.
"""

from __future__ import annotations

import numpy as np

from peghole.sensors.camera import Intrinsics, View, points_from_depth


def shadow_pixels(depth: np.ndarray, K: Intrinsics, min_angle_deg: float, min_jump_m: float = 0.003,
                  keep_neighbours: int = 0) -> np.ndarray:
    """(H, W) bool: valid pixels (as ``points_from_depth`` counts them) with a valid 4-neighbour whose segment from
    the pixel's point makes an angle below ``min_angle_deg`` with the pixel's viewing ray and
    reaches more than ``min_jump_m`` along it (a streak), unless ``keep_neighbours`` > 0 of its
    valid neighbours are no streak."""
    h, w = K.height, K.width
    pts, idx = points_from_depth(depth, K)  # the camera's back-projection, laid back on the image grid
    P = np.zeros((h * w, 3))
    P[idx] = pts
    P = P.reshape(h, w, 3)
    valid = np.zeros(h * w, bool)
    valid[idx] = True
    valid = valid.reshape(h, w)
    ray = P / np.maximum(np.linalg.norm(P, axis=-1, keepdims=True), 1e-12)
    cos_min = np.cos(np.radians(min_angle_deg))
    streaks = np.zeros((h, w), np.int8)  # per pixel: neighbours along a streak, and on its surface
    surface = np.zeros((h, w), np.int8)
    for dv, du in ((0, 1), (1, 0), (0, -1), (-1, 0)):
        # neighbour (v + dv, u + du) of every pixel; pixels on the border have none that way
        src = (slice(max(0, -dv), h - max(0, dv)), slice(max(0, -du), w - max(0, du)))
        dst = (slice(max(0, dv), h - max(0, -dv)), slice(max(0, du), w - max(0, -du)))
        d = P[dst] - P[src]
        n = np.linalg.norm(d, axis=-1)
        along = np.abs(np.sum(d * ray[src], axis=-1))
        both = valid[src] & valid[dst]
        streak = both & (along > cos_min * n) & (along > min_jump_m)
        streaks[src] += streak
        surface[src] += both & ~streak
    return valid & (streaks > 0) & ((keep_neighbours == 0) | (surface < keep_neighbours))


def without_shadow_pixels(view: View, min_angle_deg: float, min_jump_m: float = 0.003,
                          keep_neighbours: int = 0) -> View:
    """The view with its shadow pixels (``shadow_pixels``) set to no return (0)."""
    mask = shadow_pixels(view.depth, view.K, min_angle_deg, min_jump_m, keep_neighbours)
    if not mask.any():
        return view
    depth = np.array(view.depth, dtype=np.float64, copy=True)
    depth[mask] = 0.0
    return View(depth, view.K, view.T_base_cam)
