"""The depth camera's tare: its absolute depth offset measured on the calibration board.

An active-stereo camera (the D435) computes depth from disparity, z = f B / d. A unit whose
imagers have shifted since the factory calibration reads every disparity off by one constant
d0, so its depth is biased by a share that grows with z (3 mm at 1 m is 0.75 mm at 0.5 m). Intel
corrects it with the *tare*: the camera looks at a flat target whose distance is known, and the
one parameter that shifts the disparity is set so that the depth reads that distance (Intel
RealSense "Self-Calibration for D400 Series Depth Cameras", white paper, 2021, sec. "Tare
calibration": the ground-truth distance from a target of known size).

Here the known distance comes from the hand-eye session itself: every calibration view sees the
chessboard, whose pose PnP gives to a few hundredths of a millimetre from its corners; the board
plane then predicts each pixel's depth, and the measured disparity minus the predicted one is d0
(one trimmed mean per view, the median over views). ``untare`` takes d0 out of every later frame.
Pure functions over numpy arrays; the cell (``cell.cycle``) feeds them its views.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import trim_mean

from peghole.errors import CalibrationError
from peghole.sensors import optics
from peghole.sensors.artifacts import disparity_offset
from peghole.sensors.camera import Intrinsics

#: a view counts only with this many board pixels that returned depth
MIN_PIXELS = 500
#: and the tare needs this many such views
MIN_VIEWS = 3
#: an offset beyond this is no unit's drift (a D400 within its datasheet's 2 % at 2 m stays under
#: 0.2 px at f B = 16.9 px m) but a wrong board size or a misread frame: refused
MAX_OFFSET_PX = 0.5
#: the share of a view's pixel differences cut from each tail before their mean
TRIM = 0.1
#: the share of the board's size kept clear of its edges (the depth's flying pixels live there)
EDGE_MARGIN = 0.08


@dataclass(frozen=True)
class Tare:
    """The measured disparity offset (px, + = the unit reads disparities too large, depth too
    near) and how well it is known."""

    offset_px: float
    per_view_px: tuple[float, ...]
    spread_px: float  # the views' median absolute deviation x 1.4826 / sqrt(n): the offset's std

    def depth_offset_m(self, z_m: float, focal_px: float, baseline_m: float) -> float:
        """What the offset does to a depth of ``z_m`` (m; + = reads farther)."""
        fB = focal_px * baseline_m
        return float(fB / (fB / z_m + self.offset_px) - z_m)


def pixel_rays(K: Intrinsics) -> np.ndarray:
    """(H, W, 3) rays K^-1 [u, v, 1] through every pixel centre (``sensors.optics.pixel_rays``'
    cached grid, no lens)."""
    xy = optics.pixel_rays(K.width, K.height, tuple(K.K.ravel()), (0.0,) * 5, 1)
    return np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], axis=-1)


def plane_depth(T_cam_plane: np.ndarray, K: Intrinsics, size_m: tuple[float, float] | None = None,
                margin: float = EDGE_MARGIN) -> np.ndarray:
    """The z-depth image (H, W) of the plane z = 0 of ``T_cam_plane`` (0 where a ray misses it or
    hits it behind the camera); with ``size_m`` only the board's rectangle [0, w] x [0, h] of its
    own frame, less ``margin`` of its size on each side, is kept. Ray r = K^-1 [u, v, 1]:
    z = (n . p0) / (n . r)."""
    rays = pixel_rays(K)
    n, p0 = T_cam_plane[:3, 2], T_cam_plane[:3, 3]
    denom = rays @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(np.abs(denom) > 1e-9, (n @ p0) / denom, 0.0)
    z = np.where(z > 0, z, 0.0)
    if size_m is not None:
        q = (rays * z[..., None] - p0) @ T_cam_plane[:3, :3]  # the ray's hit in the board's frame
        w, h = size_m
        inside = ((q[..., 0] > margin * w) & (q[..., 0] < (1 - margin) * w)
                  & (q[..., 1] > margin * h) & (q[..., 1] < (1 - margin) * h))
        z = np.where(inside, z, 0.0)
    return z


def view_offset_px(z_measured: np.ndarray, z_predicted: np.ndarray, focal_px: float, baseline_m: float) -> float | None:
    """One view's disparity offset: the mean, less its ``TRIM`` tails on each side, over the pixels
    where both images have depth of f B / z_measured - f B / z_predicted; None with fewer than
    ``MIN_PIXELS`` such pixels. Not the median: the camera quantises its disparity (1/32 px for a
    D400), and over a plane the median snaps to a step, up to half of one off."""
    ok = (z_measured > 0) & (z_predicted > 0) & np.isfinite(z_measured)
    if int(ok.sum()) < MIN_PIXELS:
        return None
    fB = focal_px * baseline_m
    return float(trim_mean(fB / z_measured[ok] - fB / z_predicted[ok], TRIM))


def tare_from_views(offsets_px: list[float | None]) -> Tare:
    """The tare over the views that counted: the median of their offsets. Raises when fewer than
    ``MIN_VIEWS`` did, or when the offset is beyond ``MAX_OFFSET_PX``."""
    d = np.array([o for o in offsets_px if o is not None], float)
    if d.size < MIN_VIEWS:
        raise CalibrationError(f"depth tare: {d.size} view(s) showed the board with depth "
                               f"(>= {MIN_PIXELS} pixels each); at least {MIN_VIEWS} are needed")
    med = float(np.median(d))
    if abs(med) > MAX_OFFSET_PX:
        raise CalibrationError(f"depth tare: the board reads {med:+.3f} px of disparity off its PnP plane, beyond "
                               f"{MAX_OFFSET_PX} px: check the board's size and the depth frames' units")
    mad = 1.4826 * float(np.median(np.abs(d - med)))
    return Tare(med, tuple(float(x) for x in d), mad / np.sqrt(d.size))


def tare_from_board(depths: list[np.ndarray], T_cam_board: list[np.ndarray], K: Intrinsics,
                    size_m: tuple[float, float], baseline_m: float) -> Tare:
    """The tare from depth frames of a board and the board's poses by PnP (one pair per view):
    each view's plane predicts its depth (``plane_depth``, the board's inner part), the measured
    disparity minus the predicted one is its offset (``view_offset_px``), their median the tare."""
    return tare_from_views([view_offset_px(z, plane_depth(T, K, size_m), K.fx, baseline_m)
                            for z, T in zip(depths, T_cam_board)])


def untare(z: np.ndarray, offset_px: float, focal_px: float, baseline_m: float) -> np.ndarray:
    """The depth image with the offset taken out of its disparity: z' = f B / (f B / z - d0)
    (``sensors.artifacts.disparity_offset`` by -d0); 0 (no return) stays 0, and a pixel whose
    corrected disparity is not positive becomes 0."""
    if offset_px == 0.0:
        return z
    return disparity_offset(z, focal_px, baseline_m, -offset_px)
