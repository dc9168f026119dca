"""2D template matching by normalized cross-correlation (seed 001 sec. 3.1, 4.1).

NCC (OpenCV's ``TM_CCOEFF_NORMED``) subtracts the local mean and divides by the local energy,
so a global brightness gain and offset leave the score unchanged; plain cross-correlation
(``TM_CCORR``, method ``"cc"``) is kept as the seed's baseline. The search, full 360°:

1. *learning* — several views of the object (brightness, noise and sub-pixel position drawn per
   view) are cropped around the object's centre, each normalised to zero mean and unit
   variance, and averaged: the seed's fused template (Fig. 5). The crop is ``√2`` larger than
   the matched window so that every rotated template is cut from real pixels. Rotated templates
   (and their pyramid levels) are cached per object on the angle grid.
2. *candidates* — at the top pyramid level (``levels`` halvings) the whole image is correlated
   once with the template averaged over its rotations (a rotation-invariant proxy); the
   ``top_k`` best peaks, kept apart by non-maximum suppression, are the candidates.
3. *angle sweep* — at each candidate every coarse angle (``coarse_step_deg`` over one symmetry
   period: 90° square, 60° hex, 360° keyed, none for round) is tried in a small window at the
   top level; a one-fold part (keyed) keeps the two best local maxima of that angular profile,
   since its key is only a few pixels there, and the finer level decides between them.
   Candidates more than ``prune`` below the template's best are dropped.
4. *refinement* — the angle at ``mid_step_deg`` around the sweep's, one level finer; candidates
   more than ``prune / 3`` below the best are dropped, at most ``keep`` go on to full
   resolution, where the angle is searched at ``fine_step_deg`` (± ``mid_step_deg`` for a
   keyed part, whose angle rests on the key).
5. *sub-degree / sub-pixel* — a parabola through the score at the best angle and its two
   neighbours, twice (``fine_step_deg``, then a quarter of it), gives the angle; a 2D quadratic
   through the 3×3 scores around the peak gives the position. With ``subpixel="gradient"`` these last scores are NCC of
   the (x, y) gradient images (``TM_CCORR_NORMED`` over two channels): an edge of lower contrast
   on one side (a peg's lit side wall, a hole's inner wall) does not pull the peak the way it
   pulls an intensity NCC, whose zero-mean template is not zero at the edges. The reported
   score is always the intensity NCC at the final pose.

``match_all`` matches every template in one image and assigns templates to locations jointly
(``scipy.optimize.linear_sum_assignment`` on the refined scores), so that two look-alike objects
(round and keyed) cannot both take one object, nor swap: an assignment whose score margin over
the swapped or displaced alternative is below ``min_margin`` is rejected as ambiguous. A template
whose best score is below ``min_score`` is "not found" with that score.

Speed: the rotated templates of every level's angle step are cached as stacks of unit rows, so
each sweep (all angles at all ±w placements) is one matrix product (``_batch_scores``, equal to
``TM_CCOEFF_NORMED`` to 1e-6) instead of one ``matchTemplate`` call per angle; BLAS is held to one
thread while matching. ``subpixel="clipped"`` (refine on the image clipped to the band between
the dark surroundings and the face, so side walls drop out) is kept as an option: measured worse
than the gradient NCC (docs/architecture.md).

Angles are in the image (degrees, counter-clockwise on the screen, i.e. with v pointing down,
the object's reference direction turns from ``a0`` to ``a0 − angle``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal, Sequence

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.optimize import linear_sum_assignment  # at import, not in the first match (~0.1 s)

from peghole.errors import PerceptionError


def _one_blas_thread():
    """BLAS limited to one thread while matching: the products here are small, and OpenBLAS's
    threads cost more than they give on a loaded machine (measured 0.4 ms vs 0.03 ms)."""
    from peghole.perception.blas import one_blas_thread

    return one_blas_thread("template")


class TemplateNotFound(PerceptionError):
    """No match above the score threshold; ``best_score`` says how close it came."""

    def __init__(self, name: str, best_score: float, min_score: float, centre_px=None, reason: str | None = None) -> None:
        self.name, self.best_score, self.min_score = name, float(best_score), float(min_score)
        self.centre_px = centre_px
        where = None if centre_px is None else np.round(np.asarray(centre_px, float), 1).tolist()
        super().__init__(reason or (
            f"template {name!r} not found: best score {best_score:.3f} < {min_score:.3f} (at pixel {where}); "
            "check that the object is in view, or lower min_score if the images are very noisy"))


class TemplateAmbiguous(TemplateNotFound):
    """The best location is not clearly better than another one (look-alike objects)."""

    def __init__(self, name: str, best_score: float, other_score: float, min_margin: float, centre_px, other: str) -> None:
        self.other_score = float(other_score)
        where = np.round(np.asarray(centre_px, float), 1).tolist()
        super().__init__(name, best_score, min_margin, centre_px, reason=(
            f"template {name!r} ambiguous: best score {best_score:.3f} at pixel {where}, but {other} scores "
            f"{other_score:.3f} (margin < {min_margin:.3f}); the objects look too much alike at this resolution"))


class MatchConfig(BaseModel):
    """Search settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: Literal["ncc", "cc"] = Field("ncc", description="ncc: TM_CCOEFF_NORMED; cc: plain TM_CCORR")
    levels: int = Field(2, ge=0, le=4, description="pyramid levels above full resolution (top = candidates)")
    top_k: int = Field(4, ge=1, description="candidate peaks per template at the top level")
    coarse_step_deg: float = Field(10.0, gt=0, description="angle sweep step at the candidates")
    mid_step_deg: float = Field(2.5, gt=0)
    fine_step_deg: float = Field(1.0, gt=0)
    window_px: int = Field(2, ge=1, description="search half-window at each finer level (that level's pixels)")
    prune: float = Field(0.15, ge=0, description="drop candidates whose sweep score is this far below the best")
    keep: int = Field(2, ge=1, description="candidates per template refined at full resolution")
    quarter_step: bool = Field(False, description="a second sub-degree parabola at fine_step / 4 (rotations "
                               "at new angles at match time; measured no better over 20 images: p95 0.355° vs 0.329°)")
    prune_full: float = Field(0.03, ge=0, description="sub-degree/sub-pixel only within this of the template's "
                              "best full-resolution score (keep it above min_margin)")
    subpixel: Literal["gradient", "clipped", "intensity"] = "gradient"
    clip_band: tuple[float, float] = Field((0.55, 0.9), description="clipped: the band of the dark-to-face range kept")
    min_score: float = Field(0.6, description="below this the object is reported not found (ncc)")
    min_margin: float = Field(0.02, ge=0, description="score margin below which a match is ambiguous (ncc)")


_GRID = 0.25  # rotated templates on multiples of this angle (deg) are cached


def _unit_rows(ts: Sequence[np.ndarray], method: str) -> np.ndarray:
    """(A, n²) float32 rows of the templates: zero mean and unit norm (ncc), raw (cc)."""
    F = np.stack([np.asarray(t, np.float32).ravel() for t in ts])
    if method == "ncc":
        F = F - F.mean(axis=1, keepdims=True)
        F /= np.maximum(np.linalg.norm(F, axis=1, keepdims=True), 1e-12)
    return np.ascontiguousarray(F, np.float32)


@dataclass
class Template:
    """A fused template: ``master`` (S, S) float32, zero mean / unit variance, centred on the
    object's centre; ``half`` the half size of the matched (rotated) window; ``period_deg``
    the symmetry period (360 keyed, 90 square, 60 hex; 0 round); ``a0`` the image angle
    (radians, atan2(dv, du)) of the object's reference (+x) direction when learned."""

    name: str
    master: np.ndarray
    half: int
    period_deg: float
    a0: float = 0.0
    _cache: dict = field(default_factory=dict, repr=False)

    def _rotate(self, angle_deg: float) -> np.ndarray:
        S = self.master.shape[0]
        c = (S - 1) / 2.0
        M = cv2.getRotationMatrix2D((c, c), float(angle_deg), 1.0)
        M[:, 2] += self.half - c  # centre of the master -> centre of the output
        n = 2 * self.half + 1
        # sampled on a grid twice as fine, then pyrDown: the interpolation's smoothing depends on
        # the angle (none at 0° and 90°, most at 45°); the pyramid's own filter, the same at every
        # angle, dominates it (keyed peg p95 0.56° -> 0.52°, square 0.075° -> 0.064°)
        return cv2.pyrDown(cv2.warpAffine(self.master, 2.0 * M, (2 * n, 2 * n), flags=cv2.INTER_CUBIC,
                                          borderMode=cv2.BORDER_REFLECT), dstsize=(n, n))

    def rotated(self, angle_deg: float, level: int = 0) -> np.ndarray:
        """(2 half + 1)² template turned by ``angle_deg`` (cv2 convention: CCW on screen), at a
        pyramid level; cached on the angle grid."""
        a = float(angle_deg) % 360.0
        on_grid = abs(a / _GRID - round(a / _GRID)) < 1e-9
        key = ("r", round(a, 6), level)
        t = self._cache.get(key) if on_grid else None
        if t is None:
            t = self._rotate(a) if level == 0 else cv2.pyrDown(self.rotated(a, level - 1))
            if on_grid:
                self._cache[key] = t
        return t

    def gradient(self, angle_deg: float) -> np.ndarray:
        """(n, n, 2) Sobel gradient of the full-resolution rotated template (cached on the grid)."""
        a = float(angle_deg) % 360.0
        key = ("g", round(a, 6))
        g = self._cache.get(key)
        if g is None:
            g = _gradient(self.rotated(a))
            if abs(a / _GRID - round(a / _GRID)) < 1e-9:
                self._cache[key] = g
        return g

    def levels(self) -> tuple[float, float]:
        """(dark, bright) levels of the master: its 10th and 90th percentiles (object or plate
        face vs what lies around or inside it)."""
        key = ("levels",)
        if key not in self._cache:
            lo, hi = np.percentile(self.master, [10, 90])
            self._cache[key] = (float(lo), float(hi))
        return self._cache[key]

    def clipped(self, angle_deg: float, band: tuple[float, float]) -> np.ndarray:
        """The rotated template clipped to the fraction ``band`` of its dark-to-bright range."""
        lo, hi = self.levels()
        key = ("c", round(float(angle_deg) % 360.0, 6), band)
        t = self._cache.get(key)
        if t is None:
            t = np.clip(self.rotated(angle_deg), lo + band[0] * (hi - lo), lo + band[1] * (hi - lo))
            a = float(angle_deg) % 360.0
            if abs(a / _GRID - round(a / _GRID)) < 1e-9:
                self._cache[key] = t
        return t

    def mean_over_rotations(self, level: int) -> np.ndarray:
        """The template averaged over its rotations (one period), at a level: rotation invariant."""
        key = ("mean", level)
        t = self._cache.get(key)
        if t is None:
            angs = self.angles(self.period_deg / 36.0 if self.period_deg > 0 else 1.0)
            t = np.mean([self.rotated(a) for a in angs], axis=0).astype(np.float32)
            for _ in range(level):
                t = cv2.pyrDown(t)
            self._cache[key] = t
        return t

    def stack(self, step_deg: float, level: int, method: str) -> tuple[np.ndarray, np.ndarray]:
        """(angles (A,), rows (A, n²)) of the template turned over one period at ``step_deg``
        (a single angle 0 for a round part), at a pyramid level, as ``_unit_rows``: every angle
        of a sweep is then one matrix product (cached)."""
        key = ("stack", float(step_deg), level, method)
        if key not in self._cache:
            angs = self.angles(step_deg)
            self._cache[key] = (angs, _unit_rows([self.rotated(a, level) for a in angs], method))
        return self._cache[key]

    def angles(self, step_deg: float) -> np.ndarray:
        """Angles (deg) over one symmetry period at about ``step_deg``."""
        if self.period_deg <= 0:
            return np.array([0.0])
        n = max(1, int(round(self.period_deg / step_deg)))
        return np.arange(n) * (self.period_deg / n)

    def warm(self, cfg: "MatchConfig") -> None:
        """Fill the caches the search uses (learning time, not search time): the rotation
        averages and the stacks of rotated templates at every level's angle step."""
        _one_blas_thread()  # the thread-pool controller inspects the loaded libraries once
        for L in range(cfg.levels + 1):
            self.mean_over_rotations(L)
        self.stack(cfg.coarse_step_deg, cfg.levels, cfg.method)
        self.stack(cfg.mid_step_deg, max(cfg.levels - 1, 0), cfg.method)
        self.stack(cfg.fine_step_deg, 0, cfg.method)


def learn_template(name: str, images: Sequence[np.ndarray], centres_px: Sequence[Sequence[float]], half_px: int,
                   period_deg: float, a0: float = 0.0) -> Template:
    """Fuse crops of ``images`` (grayscale) around ``centres_px`` (sub-pixel) into one template of
    half size ``half_px``; the crops are √2 larger to allow rotation."""
    if len(images) == 0 or len(images) != len(centres_px):
        raise PerceptionError(f"learn_template {name!r}: give one centre per image (got {len(images)} images, "
                              f"{len(centres_px)} centres)")
    big = int(np.ceil(half_px * np.sqrt(2.0))) + 2
    S = 2 * big + 1
    acc = np.zeros((S, S), np.float64)
    for img, c in zip(images, centres_px):
        crop = cv2.getRectSubPix(np.asarray(img, np.float32), (S, S), (float(c[0]), float(c[1])))
        sd = crop.std()
        if sd < 1e-6:
            raise PerceptionError(f"learn_template {name!r}: the crop at {c} is uniform; the object is not there")
        acc += (crop - crop.mean()) / sd
    master = (acc / len(images)).astype(np.float32)
    return Template(name, master, int(half_px), float(period_deg), float(a0))


def recentre(template: Template, turned_offset_px: Sequence[float], angle_deg: float) -> Template:
    """The template with its centre moved onto the object's centre of rotation.

    ``turned_offset_px`` is where the template, turned by ``angle_deg`` (what ``match_template``
    returned), found the object in a view turned by that angle, minus where the object's centre
    was expected: a template whose centre sits ``d`` off the object's centre (e.g. the expected
    centre came through a camera model that is off by a tenth of a pixel at that height) is found
    ``R d - d`` off, and once turned its error would turn with it (up to ``2 |d|`` at half a turn,
    and a keyed part pays it in angle as well). Solves for ``d`` and shifts the master by it."""
    a = np.radians(angle_deg)
    R = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])  # cv2's turn of an image vector
    A = R - np.eye(2)
    if abs(np.linalg.det(A)) < 0.1:
        raise PerceptionError(f"recentre {template.name!r}: turn by {angle_deg:.1f}° is too close to none")
    d = np.linalg.solve(A, np.asarray(turned_offset_px, np.float64))
    M = np.float32([[1, 0, d[0]], [0, 1, d[1]]])  # content moves by d: the rotation centre to the middle
    S = template.master.shape[0]
    master = cv2.warpAffine(template.master, M, (S, S), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    return Template(template.name, master, template.half, template.period_deg, template.a0)


@dataclass
class Match:
    """One match: ``centre_px`` (2,) sub-pixel (u, v) of the object's centre, ``angle_deg`` of
    the template rotation (modulo the symmetry period), ``score`` in [-1, 1] (NCC) or raw (cc)."""

    name: str
    centre_px: np.ndarray
    angle_deg: float
    score: float

    def direction_img(self, template: Template) -> float:
        """Image angle (radians, atan2(dv, du)) of the object's reference direction."""
        return template.a0 - np.radians(self.angle_deg)


def build_pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    pyr = [np.asarray(image, np.float32)]
    for _ in range(levels):
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def _gradient(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float32)
    return cv2.merge([cv2.Sobel(a, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(a, cv2.CV_32F, 0, 1, ksize=3)])


def _score_map(image: np.ndarray, tmpl: np.ndarray, method: str) -> np.ndarray:
    return cv2.matchTemplate(image, tmpl, cv2.TM_CCOEFF_NORMED if method == "ncc" else cv2.TM_CCORR)


def _window(image: np.ndarray, centre: np.ndarray, half_t: int, w: int) -> tuple[np.ndarray, int, int]:
    """Image window around ``centre`` where a template of half size ``half_t`` can be placed at
    ±w pixels; returns (window, u0, v0) with u0, v0 the window's top-left."""
    H, W = image.shape[:2]
    u, v = int(round(centre[0])), int(round(centre[1]))
    u0, v0 = max(0, u - half_t - w), max(0, v - half_t - w)
    u1, v1 = min(W, u + half_t + w + 1), min(H, v + half_t + w + 1)
    return image[v0:v1, u0:u1], u0, v0


def _quad_peak(s: np.ndarray, i: int, j: int) -> tuple[float, float, float]:
    """Sub-pixel offset (dx, dy) and value of the maximum of a 2D quadratic through the 3×3
    scores around (row i, column j); no offset at the border or for a non-peak."""
    if not (0 < i < s.shape[0] - 1 and 0 < j < s.shape[1] - 1):
        return 0.0, 0.0, float(s[i, j])
    z = s[i - 1:i + 2, j - 1:j + 2].astype(np.float64)
    gx, gy = 0.5 * (z[1, 2] - z[1, 0]), 0.5 * (z[2, 1] - z[0, 1])
    dxx = z[1, 2] - 2 * z[1, 1] + z[1, 0]
    dyy = z[2, 1] - 2 * z[1, 1] + z[0, 1]
    dxy = 0.25 * (z[2, 2] - z[2, 0] - z[0, 2] + z[0, 0])
    det = dxx * dyy - dxy * dxy
    if det <= 0 or dxx >= 0:
        return 0.0, 0.0, float(z[1, 1])
    dx = float(np.clip(-(dyy * gx - dxy * gy) / det, -1.0, 1.0))
    dy = float(np.clip(-(dxx * gy - dxy * gx) / det, -1.0, 1.0))
    return dx, dy, float(z[1, 1] + 0.5 * (gx * dx + gy * dy))


def _best_in_window(img: np.ndarray, t: np.ndarray, centre: np.ndarray, w: int, method: str):
    """(score, integer centre (2,)) of the best placement of ``t`` within ±w of ``centre``."""
    h = t.shape[0] // 2
    win, u0, v0 = _window(img, centre, h, w)
    if win.shape[0] < t.shape[0] or win.shape[1] < t.shape[1]:
        return -np.inf, centre
    _, mx, _, loc = cv2.minMaxLoc(_score_map(win, t, method))
    return mx, np.array([u0 + loc[0] + h, v0 + loc[1] + h], np.float64)


def _batch_scores(win: np.ndarray, F: np.ndarray, n: int, method: str) -> np.ndarray | None:
    """(A, ph, pw) scores of every placement of the A templates ``F`` (rows, ``_unit_rows``) of
    size n × n in ``win``: TM_CCOEFF_NORMED (ncc) or TM_CCORR (cc), as one matrix product."""
    if win.shape[0] < n or win.shape[1] < n:
        return None
    w = np.asarray(win, np.float32)
    if method == "ncc":
        w = w - np.float32(w.mean())
    V = np.lib.stride_tricks.sliding_window_view(w, (n, n))
    ph, pw = V.shape[:2]
    P = V.reshape(ph * pw, n * n)
    num = P @ F.T
    if method == "ncc":  # the patches' sums and sums of squares from the integral images
        S, Q = cv2.integral2(w, sdepth=cv2.CV_64F)
        box = lambda I: (I[n:, n:] - I[:-n, n:] - I[n:, :-n] + I[:-n, :-n]).ravel()  # noqa: E731
        s1, s2 = box(S), box(Q)
        num = num / np.sqrt(np.maximum(s2 - s1 * s1 / (n * n), 1e-6))[:, None].astype(np.float32)
    return num.T.reshape(-1, ph, pw)


def _grid_index(grid: np.ndarray, angles, period: float) -> np.ndarray:
    """Indices of the grid angles (one period) nearest to ``angles`` (deg), unique, in order."""
    if len(grid) <= 1:
        return np.zeros(1, int)
    step = period / len(grid)
    k = np.rint(np.asarray(angles, np.float64) % period / step).astype(int) % len(grid)
    return np.array(list(dict.fromkeys(k.tolist())), int)


def _best_of_stack(img: np.ndarray, F: np.ndarray, centre: np.ndarray, w: int, method: str):
    """(scores (A,), integer centres (A, 2)) of the best placement of each template row within
    ±w of ``centre`` (one matrix product for all rows)."""
    n = int(round(np.sqrt(F.shape[1])))
    h = n // 2
    win, u0, v0 = _window(img, centre, h, w)
    s = _batch_scores(win, F, n, method)
    if s is None:
        return np.full(len(F), -np.inf), np.tile(np.asarray(centre, np.float64), (len(F), 1))
    flat = s.reshape(len(F), -1)
    pos = flat.argmax(axis=1)
    pw = s.shape[2]
    cent = np.column_stack([u0 + pos % pw + h, v0 + pos // pw + h]).astype(np.float64)
    return flat[np.arange(len(F)), pos].astype(np.float64), cent


class _Image:
    """One image prepared for matching: its pyramid and (once, lazily) its gradient image and a
    border-padded copy of full resolution."""

    PAD = 2

    def __init__(self, image: np.ndarray, cfg: MatchConfig) -> None:
        self.pyr = build_pyramid(image, cfg.levels)
        self.cfg = cfg
        self._grad: np.ndarray | None = None
        self._padded: dict[int, np.ndarray] = {}

    GPAD = 48  # the gradient image is padded (replicated border) so that an object near the
    # image border still gets its sub-pixel / sub-degree refinement

    @property
    def grad(self) -> np.ndarray:
        if self._grad is None:
            self._grad = _gradient(self.padded(self.GPAD))
        return self._grad

    def padded(self, pad: int) -> np.ndarray:
        if pad not in self._padded:
            self._padded[pad] = cv2.copyMakeBorder(self.pyr[0], pad, pad, pad, pad, cv2.BORDER_REPLICATE)
        return self._padded[pad]

    def scores3(self, template: Template, angle: float, c: np.ndarray) -> np.ndarray | None:
        """3×3 scores of the template turned by ``angle`` placed at the integer centre ``c`` ± 1 px
        (full resolution): gradient NCC (``subpixel="gradient"``, ncc) or the method's score."""
        cfg, h = self.cfg, template.half
        u, v = int(c[0]), int(c[1])
        H, W = self.pyr[0].shape
        if cfg.subpixel == "gradient" and cfg.method == "ncc":
            g = self.GPAD
            if min(u, v) + g - h - 1 < 0 or u + h + 2 > W + g or v + h + 2 > H + g:
                return None
            win = self.grad[v + g - h - 1:v + g + h + 2, u + g - h - 1:u + g + h + 2]
            t = template.gradient(angle)
            V = np.lib.stride_tricks.sliding_window_view(win, t.shape)[:, :, 0].reshape(9, -1)
            den = np.sqrt(np.einsum("ij,ij->i", V, V)) * np.linalg.norm(t)
            return (V @ t.ravel() / np.maximum(den, 1e-12)).reshape(3, 3)
        if u - h - 1 < 0 or v - h - 1 < 0 or u + h + 2 > W or v + h + 2 > H:
            return None
        win = self.pyr[0][v - h - 1:v + h + 2, u - h - 1:u + h + 2]
        return _score_map(win, template.rotated(angle), cfg.method)

    def subpixel(self, template: Template, angle: float, centre: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """(interpolated peak score, sub-pixel centre, integer centre) near the integer ``centre``;
        the 3×3 neighbourhood follows the peak (at most two steps)."""
        c = np.rint(centre).astype(int)
        for _ in range(3):
            s = self.scores3(template, angle, c)
            if s is None:
                return -np.inf, centre, c
            i, j = np.unravel_index(int(np.argmax(s)), s.shape)
            if (i, j) == (1, 1):
                break
            c = c + [j - 1, i - 1]
        dx, dy, mx = _quad_peak(s, 1, 1)
        return mx, np.array([c[0] + dx, c[1] + dy], np.float64), c

    def clipped_window(self, template: Template, angle: float, c: np.ndarray) -> np.ndarray:
        """The image around the integer centre ``c`` (room for ± PAD px placements), clipped to
        the fraction ``clip_band`` of the range from the dark level around the object to its
        bright face level, both measured under the template turned by ``angle``: a side wall or an
        inner wall, darker than a face seen head-on, drops to the floor of the band with the
        background, so only the face's outline is left (it is a similarity of the object's
        shape wherever it stands; the walls change with perspective)."""
        h, p = template.half, self.PAD
        u, v = int(c[0]) + p, int(c[1]) + p
        img = self.padded(p)
        win = img[v - h - p:v + h + p + 1, u - h - p:u + h + p + 1]
        if win.shape != (2 * (h + p) + 1,) * 2:
            return None
        core = win[p:-p, p:-p]
        t = template.rotated(angle)
        lo_t, hi_t = template.levels()
        inner = t > lo_t + 0.8 * (hi_t - lo_t)
        outer = t < lo_t + 0.2 * (hi_t - lo_t)
        if inner.sum() < 4 or outer.sum() < 4:
            return None
        top = float(np.median(core[inner]))
        dark = float(np.percentile(core[outer], 25))
        b0, b1 = self.cfg.clip_band
        return np.clip(win, dark + b0 * (top - dark), dark + b1 * (top - dark))

    def clipped_peaks(self, template: Template, angles: Sequence[float], win: np.ndarray, c: np.ndarray):
        """For each angle: (interpolated peak score, sub-pixel centre) of the clipped template
        in the clipped window around the integer centre ``c`` (peak within ± PAD - 1 px)."""
        p = self.PAD
        F = _unit_rows([template.clipped(a, self.cfg.clip_band) for a in angles], "ncc")
        s = _batch_scores(win, F, 2 * template.half + 1, "ncc")
        out = []
        for k in range(len(angles)):
            sk = s[k][1:-1, 1:-1]
            i, j = np.unravel_index(int(np.argmax(sk)), sk.shape)
            dx, dy, mx = _quad_peak(s[k], i + 1, j + 1)
            out.append((mx, np.array([c[0] + j + 1 - p + dx, c[1] + i + 1 - p + dy], np.float64)))
        return out


def _sweep(im: _Image, template: Template, centre_top: np.ndarray) -> tuple[float, list[float], np.ndarray, int]:
    """Every coarse angle at a candidate at the top level, one matrix product: (best score, the
    angles to refine, centre, level). A one-fold part (keyed) keeps the two best local maxima of
    its angular profile, for its key is blurred at the top level."""
    cfg, L = im.cfg, len(im.pyr) - 1
    angs, F = template.stack(cfg.coarse_step_deg, L, cfg.method)
    prof, cents = _best_of_stack(im.pyr[L], F, centre_top, cfg.window_px, cfg.method)
    k = int(np.argmax(prof))
    if template.period_deg >= 360 and len(angs) > 2:
        peaks = [i for i in range(len(angs)) if prof[i] >= prof[i - 1] and prof[i] >= prof[(i + 1) % len(angs)]]
        peaks = sorted(peaks, key=lambda i: -prof[i])[:2]
        return float(prof[k]), [float(angs[i]) for i in peaks], cents[k], L
    return float(prof[k]), [float(angs[k])], cents[k], L


def _refine_mid(im: _Image, template: Template, angles: list[float], centre: np.ndarray, level: int):
    """The angle at ``mid_step_deg`` within ± ``coarse_step_deg`` of each sweep angle, one level
    finer than the sweep (one matrix product): (score, angle, centre, level)."""
    cfg = im.cfg
    lv = max(level - 1, 0)
    centre = centre * 2.0 ** (level - lv)
    w = cfg.window_px + (level - lv)
    grid, F = template.stack(cfg.mid_step_deg, lv, cfg.method)
    want = np.concatenate([a0 + np.arange(-cfg.coarse_step_deg, cfg.coarse_step_deg + 1e-9, cfg.mid_step_deg)
                           for a0 in angles])
    idx = _grid_index(grid, want, template.period_deg)
    s, c = _best_of_stack(im.pyr[lv], F[idx], centre, w, cfg.method)
    k = int(np.argmax(s))
    return float(s[k]), float(grid[idx[k]]), c[k], lv


def _sub_degree(peaks, angle: float, step: float, quarter: bool = True) -> tuple[float, float, np.ndarray | None]:
    """Sub-degree angle: the peak score at angle ± ``step`` (climbing while the best is at an
    end, at most 3 steps), a parabola through the three, then (``quarter``) the same at a quarter
    step on the ``_GRID``. ``peaks(angles)`` gives (score, centre) per angle. Returns the
    angle, the grid angle nearest to it and the centre interpolated between the last three
    (no rotation off the grid is needed)."""
    seen: dict[float, tuple] = {}

    def look(angles):
        need = [a for a in angles if round(a, 6) not in seen]
        for a, r in zip(need, peaks(need) if need else []):
            seen[round(a, 6)] = r
        return [seen[round(a, 6)] for a in angles]

    centre = None
    for h in (step, 0.25 * step) if quarter else (step,):
        if h < step:
            angle = round(angle / _GRID) * _GRID
        for _ in range(3):
            r = look([angle - h, angle, angle + h])
            sc = [x[0] for x in r]
            if not np.all(np.isfinite(sc)):
                return angle, angle, None
            k = int(np.argmax(sc))
            if k == 1:
                break
            angle += h * (k - 1)
        denom = sc[0] - 2 * sc[1] + sc[2]
        x = float(np.clip(0.5 * (sc[0] - sc[2]) / denom, -1.0, 1.0)) if denom < 0 else 0.0
        c3 = np.array([r[0][1], r[1][1], r[2][1]])
        centre = c3[1] + 0.5 * x * (c3[2] - c3[0]) + 0.5 * x * x * (c3[2] - 2 * c3[1] + c3[0])
        grid_angle = angle
        angle += h * x
    return angle, grid_angle, centre


def _refine_full(im: _Image, template: Template, angle: float, centre: np.ndarray, level: int):
    """Down to full resolution (there the angle ± ``fine_step_deg``, ± ``mid_step_deg`` for a
    keyed part), then sub-degree (parabolas through the peak scores at angle ± ``fine_step_deg``,
    then ± a quarter of it) and sub-pixel, on the clipped images (``subpixel="clipped"``) or the
    gradient images; the score is the intensity NCC (or cc) at the final pose."""
    cfg, P = im.cfg, template.period_deg
    s = -np.inf
    for lv in range(level - 1, -1, -1):
        centre = centre * 2.0
        if P <= 0 or lv > 0:
            s, centre = _best_in_window(im.pyr[lv], template.rotated(angle, lv), centre, cfg.window_px, cfg.method)
            continue
        # a one-fold part's angle rests on its key, which the mid level resolves poorly
        span = cfg.mid_step_deg if P >= 360 else cfg.fine_step_deg
        grid, F = template.stack(cfg.fine_step_deg, 0, cfg.method)
        k0 = angle / cfg.fine_step_deg
        idx = _grid_index(grid, np.arange(np.ceil(k0 - span / cfg.fine_step_deg - 1e-9), np.floor(k0 + span / cfg.fine_step_deg + 1e-9) + 1) * cfg.fine_step_deg, P)
        s, c = _best_of_stack(im.pyr[0], F[idx], centre, cfg.window_px, cfg.method)
        k = int(np.argmax(s))
        angle, centre = float(grid[idx[k]]), c[k]
    return float(np.max(s)), angle, centre


def _refine_sub(im: _Image, template: Template, angle: float, centre: np.ndarray) -> Match:
    """Sub-degree and sub-pixel at full resolution from the grid angle and integer centre."""
    cfg, P = im.cfg, template.period_deg
    clip = cfg.subpixel == "clipped" and cfg.method == "ncc"
    win = im.clipped_window(template, angle, centre) if clip else None
    if win is not None:
        c_int = np.rint(centre).astype(int)

        def peaks(angles):
            return im.clipped_peaks(template, angles, win, c_int)
    else:
        def peaks(angles):
            return [im.subpixel(template, a, centre)[:2] for a in angles]
    a_grid, c = angle, None
    if P > 0:
        angle, a_grid, c = _sub_degree(peaks, angle, cfg.fine_step_deg, cfg.quarter_step)
    centre = peaks([angle])[0][1] if c is None else c
    score, _ = _best_in_window(im.pyr[0], template.rotated(a_grid), centre, 1, cfg.method)
    if P > 0:
        angle = float(angle % P)
    return Match(template.name, centre, float(angle), float(score))


def _candidates(im: _Image, template: Template, exclude: Sequence[tuple[float, float, float]] = (),
                sub: bool = True) -> list[Match]:
    """Refined matches at the template's top-k candidate peaks, best first. Candidates are
    dropped after the sweep and again after the mid-level refinement when they score more than
    ``prune`` (then ``prune / 3``) below the template's best."""
    cfg, L = im.cfg, len(im.pyr) - 1
    top = im.pyr[L]
    t = template.mean_over_rotations(L)
    if t.shape[0] >= top.shape[0] or t.shape[1] >= top.shape[1]:
        raise PerceptionError(f"template {template.name!r} is larger than the image at pyramid level {L}; "
                              "use fewer pyramid levels or a smaller template")
    s = _score_map(top, t, cfg.method)
    h = t.shape[0] // 2
    f = 2.0 ** -L
    for (eu, ev, er) in exclude:  # full-resolution discs (u, v, radius) where the centre may not be
        cv2.circle(s, (int(round(eu * f)) - h, int(round(ev * f)) - h), int(np.ceil(er * f)), -1e30, -1)
    r = max(2, int(round(0.75 * h)))
    peaks = []
    for _ in range(cfg.top_k):
        _, mx, _, loc = cv2.minMaxLoc(s)
        if not np.isfinite(mx) or mx <= -1e29:
            break
        peaks.append(np.array(loc, np.float64) + h)
        cv2.circle(s, loc, r, -1e30, -1)

    def prune(c: list, margin: float) -> list:
        if not c or cfg.method != "ncc":
            return c
        best = max(x[0] for x in c)
        return [x for x in c if x[0] >= best - margin]

    swept = prune([_sweep(im, template, p) for p in peaks], cfg.prune)
    mid = prune([_refine_mid(im, template, a, c, lv) for (_, a, c, lv) in swept], cfg.prune / 3.0)
    mid = sorted(mid, key=lambda x: -x[0])[:cfg.keep]
    full = prune([_refine_full(im, template, a, c, lv) for (_, a, c, lv) in mid], cfg.prune_full)
    if sub:
        out = [_refine_sub(im, template, a, c) for (_, a, c) in full]
    else:  # the full-resolution grid (1 px, fine_step_deg): a later stage refines it
        P = template.period_deg
        out = [Match(template.name, np.asarray(c, np.float64), float(a % P) if P > 0 else float(a), sc)
               for (sc, a, c) in full]
    return sorted(out, key=lambda m: -m.score)


def match_template(image: np.ndarray, template: Template, cfg: MatchConfig = MatchConfig()) -> Match:
    """Find ``template`` in a grayscale ``image`` (any dtype) over 360°; raises
    ``TemplateNotFound`` (with the best score) below ``cfg.min_score``."""
    with _one_blas_thread():
        cands = _candidates(_Image(image, cfg), template)
    if not cands:
        raise TemplateNotFound(template.name, -1.0, cfg.min_score)
    m = cands[0]
    if cfg.method == "ncc" and m.score < cfg.min_score:
        raise TemplateNotFound(template.name, m.score, cfg.min_score, m.centre_px)
    return m


def match_all(image: np.ndarray, templates: Sequence[Template], cfg: MatchConfig = MatchConfig(),
              coarse: Sequence[str] = ()) -> dict[str, Match | TemplateNotFound]:
    """Match every template in one image (one shared pyramid) and assign templates to distinct
    locations by the best total score; a missing object maps to its ``TemplateNotFound`` (best
    score), an ambiguous one to ``TemplateAmbiguous``, instead of raising. The templates named
    in ``coarse`` skip the sub-degree / sub-pixel stage (their match is the full-resolution grid
    pose, for a later refinement such as ``refine_ecc``)."""
    with _one_blas_thread():
        return _match_all(image, templates, cfg, frozenset(coarse))


def _match_all(image: np.ndarray, templates: Sequence[Template], cfg: MatchConfig,
               coarse: frozenset = frozenset()) -> dict[str, Match | TemplateNotFound]:
    im = _Image(image, cfg)
    cands = {t.name: _candidates(im, t, sub=t.name not in coarse) for t in templates}
    names = [t.name for t in templates]
    r_same = 0.5 * min(t.half for t in templates)
    locs: list[np.ndarray] = []  # distinct locations over all candidates
    S = {}  # (template, location) -> Match
    for n in names:
        for m in cands[n]:
            d = [np.linalg.norm(m.centre_px - p) for p in locs]
            j = int(np.argmin(d)) if d and min(d) < r_same else -1
            if j < 0:
                locs.append(m.centre_px)
                j = len(locs) - 1
            if (n, j) not in S or S[(n, j)].score < m.score:
                S[(n, j)] = m
    ncc = cfg.method == "ncc"
    out: dict[str, Match | TemplateNotFound] = {}
    if locs:
        big = 1e6
        C = np.full((len(names), len(locs)), big)
        for (n, j), m in S.items():
            if not ncc or m.score >= cfg.min_score:
                C[names.index(n), j] = -m.score
        rows, cols = linear_sum_assignment(C)
        owner = {j: i for i, j in zip(rows, cols) if C[i, j] < big}
        for j, i in owner.items():
            out[names[i]] = S[(names[i], j)]
    else:
        owner = {}
    # a template left out may have its object beyond its top-k peaks: search again where no
    # other object is; what it finds there is its match (above min_score) or its best score
    taken = [(locs[j][0], locs[j][1], r_same) for j in owner]
    for n in names:
        if n in out:
            continue
        t = next(t for t in templates if t.name == n)
        again = [m for m in _candidates(im, t, taken, sub=n not in coarse) if min((np.linalg.norm(m.centre_px - np.array(e[:2])) for e in taken),
                                                              default=np.inf) >= r_same]
        if again and (not ncc or again[0].score >= cfg.min_score):
            out[n] = again[0]
            locs.append(again[0].centre_px)
            S[(n, len(locs) - 1)] = again[0]
            owner[len(locs) - 1] = names.index(n)
            taken.append((again[0].centre_px[0], again[0].centre_px[1], r_same))
        else:
            best = again[0] if again else None
            cl = max(cands[n], key=lambda m: m.score, default=None)
            note = ""
            if cl is not None:
                j = min(range(len(locs)), key=lambda j: np.linalg.norm(locs[j] - cl.centre_px))
                if j in owner:
                    note = (f"; it scores {cl.score:.3f} at pixel {np.round(cl.centre_px, 1).tolist()}, which "
                            f"{names[owner[j]]!r} fits better")
            bs = best.score if best else -1.0
            out[n] = TemplateNotFound(n, bs, cfg.min_score, best.centre_px if best else None, reason=(
                f"template {n!r} not found: best score {bs:.3f} < {cfg.min_score:.3f} where no other object is"
                f"{note}; check that the object is in view, or lower min_score if the images are very noisy"))
    score = lambda n, j: S[(n, j)].score if (n, j) in S else -np.inf  # noqa: E731
    if ncc:
        assigned = {names[i]: j for j, i in owner.items()}
        ambiguous: dict[str, TemplateAmbiguous] = {}
        for n, j in assigned.items():
            s = score(n, j)
            for (n2, j2), m2 in S.items():
                if n2 != n or j2 == j:
                    continue
                if j2 not in owner:  # the same template fits elsewhere almost as well
                    alt, other = m2.score, f"another location {np.round(m2.centre_px, 1).tolist()}"
                else:  # swapping with the owner of that location
                    o = names[owner[j2]]
                    alt = m2.score + score(o, j) - score(o, j2) if np.isfinite(score(o, j)) else -np.inf
                    other = f"the swap with {o!r}"
                if alt > s - cfg.min_margin and alt > -np.inf:
                    ambiguous[n] = TemplateAmbiguous(n, s, alt, cfg.min_margin, out[n].centre_px, other)
        out.update(ambiguous)
    return {n: out[n] for n in names}


@lru_cache(maxsize=4)
def _disc(n: int) -> np.ndarray:
    r = (n - 1) / 2.0
    yy, xx = np.mgrid[0:n, 0:n]
    return (((xx - r) ** 2 + (yy - r) ** 2 <= (r + 0.5) ** 2) * 255).astype(np.uint8)


@lru_cache(maxsize=16)
def _all_valid(shape: tuple[int, int]) -> np.ndarray:
    return np.full(shape, 255, np.uint8)


def refine_ecc(image: np.ndarray, view: np.ndarray, centre_px: Sequence[float], max_shift_px: float = 2.0,
               max_turn_deg: float = 2.0, iterations: int = 50, eps: float = 1e-6,
               rotate: bool = True) -> tuple[float, np.ndarray, float] | None:
    """Continuous sub-pixel / sub-degree alignment of a template drawn at a match's pose.

    ``view`` (n × n, n odd) shows the object as the match believes it lies — its centre on the
    window's middle pixel, turned as matched (e.g. rendered there from the object's model). The
    rotation and translation that maximise the enhanced correlation coefficient between ``view``
    and ``image`` (OpenCV's ``findTransformECC``, ``MOTION_EUCLIDEAN``: zero-mean normalised like
    NCC, so invariant to brightness gain and offset; Gauss-Newton on exact warps, no grid, no
    parabola) say how far the match is off. Starts from no rotation: OpenCV reads the angle of a
    Euclidean warp with ``asin``, so a start beyond ±90° is folded. Returns (correlation, centre
    (2,) in ``image`` pixels, turn in degrees, cv2's sense as ``Match.angle_deg``), or None when
    it does not converge or leaves ``max_shift_px`` / ``max_turn_deg``. Only the disc inscribed in
    the window counts (``findTransformECCWithMask``): its corners reach what lies around the part
    (a hole's square plate), which need not share the part's symmetry — a hex bore matched
    modulo 60° in a plate that repeats every 90° put the plate's corners in the wrong place,
    0.3° of error at the image corners. ``rotate=False``: translation only (a round part)."""
    n = view.shape[0]
    if view.ndim != 2 or view.shape[1] != n or n % 2 == 0:
        raise PerceptionError(f"refine_ecc: the view must be square with an odd side, got {view.shape}")
    h = (n - 1) / 2.0
    c = np.asarray(centre_px, np.float64)
    # the image around the window only (room for the shift and the turned corners): ECC takes
    # the gradient of its whole input image at every call
    r = int(np.ceil(h * np.sqrt(2.0) + max_shift_px)) + 3
    u0, v0 = max(0, int(c[0]) - r), max(0, int(c[1]) - r)
    crop = np.ascontiguousarray(image[v0:int(c[1]) + r + 1, u0:int(c[0]) + r + 1], np.float32)
    W = np.float32([[1, 0, c[0] - h - u0], [0, 1, c[1] - h - v0]])
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, int(iterations), float(eps))
    try:
        rho, W = cv2.findTransformECCWithMask(np.ascontiguousarray(view, np.float32), crop, _disc(n),
                                              _all_valid(crop.shape[:2]), W,
                                              cv2.MOTION_EUCLIDEAN if rotate else cv2.MOTION_TRANSLATION, crit, 1)
    except cv2.error:
        return None
    turn = float(np.degrees(np.arctan2(W[0, 1], W[0, 0])))
    centre = W[:, :2].astype(np.float64) @ [h, h] + W[:, 2] + [u0, v0]
    if np.linalg.norm(centre - c) > max_shift_px or abs(turn) > max_turn_deg:
        return None
    return float(rho), centre, turn


def pair_pegs_holes(matches: dict[str, Match | TemplateNotFound], shapes: Sequence[str]) -> list[tuple[str, Match | None, Match | None]]:
    """Pair each peg with the hole of its shape: (shape, peg match or None, hole match or None)."""
    out = []
    for s in shapes:
        p, h = matches.get(f"peg_{s}"), matches.get(f"hole_{s}")
        out.append((s, p if isinstance(p, Match) else None, h if isinstance(h, Match) else None))
    return out
