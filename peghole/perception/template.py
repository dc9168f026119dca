"""2D template matching by normalized cross-correlation (seed 001 sec. 3.1, 4.1).

NCC (OpenCV's ``TM_CCOEFF_NORMED``) subtracts the local mean and divides by the local energy,
so a global brightness gain and offset leave the score unchanged; plain cross-correlation
(``TM_CCORR``) is kept for the benchmark. The search:

1. *learning* — several views of the object (different brightness) are cropped around the
   object's centre, each normalised to zero mean and unit variance, and averaged: the fused
   template of the seed (Fig. 5). The crop is ``√2`` larger than the template so that every
   rotated template is cut from real pixels (no empty corners); rotated templates are made for
   each coarse and fine angle step over one symmetry period, with their image pyramids;
2. *coarse* — at the top pyramid level the whole image is searched with every coarse angle;
3. *fine* — at each lower level only a window around the candidate is searched, with angles
   around the candidate's; at full resolution the angle step is ``fine_step_deg``;
4. *sub-pixel / sub-degree* — a parabola through the score at the best angle and its two
   neighbours gives the angle; a 2D quadratic through the 3×3 scores around the peak of the
   template rotated to that angle gives the position.

An object whose best score is below ``min_score`` raises ``TemplateNotFound`` with that score.
Angles are in the image (radians, counter-clockwise on the screen, i.e. with v pointing down, the
object's reference direction turns from ``a0`` to ``a0 − angle``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Sequence

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.errors import PerceptionError


class TemplateNotFound(PerceptionError):
    """No match above the score threshold; ``best_score`` says how close it came."""

    def __init__(self, name: str, best_score: float, min_score: float, centre_px=None) -> None:
        self.name, self.best_score, self.min_score = name, float(best_score), float(min_score)
        self.centre_px = centre_px
        super().__init__(f"template {name!r} not found: best score {best_score:.3f} < {min_score:.3f} "
                         f"(at pixel {None if centre_px is None else np.round(centre_px, 1).tolist()}); check that "
                         "the object is in view, or lower min_score if the images are very noisy")


class MatchConfig(BaseModel):
    """Search settings."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: Literal["ncc", "cc"] = Field("ncc", description="ncc: TM_CCOEFF_NORMED; cc: plain TM_CCORR")
    levels: int = Field(2, ge=0, le=4, description="pyramid levels above full resolution")
    coarse_step_deg: float = Field(8.0, gt=0)
    mid_step_deg: float = Field(3.0, gt=0, description="angle step at the levels between")
    fine_step_deg: float = Field(1.0, gt=0)
    window_px: int = Field(3, ge=1, description="search half-window at each finer level (that level's pixels)")
    min_score: float = Field(0.6, description="below this the object is reported not found")


@dataclass
class Template:
    """A fused template: ``master`` (S, S) float32, zero mean / unit variance, centred on the
    object's centre; ``half`` the half size of the matched (rotated) template; ``period_deg``
    the symmetry period (360 keyed, 90 square, 60 hex; 0 round); ``a0`` the image angle of the
    object's reference (+x) direction when learned."""

    name: str
    master: np.ndarray
    half: int
    period_deg: float
    a0: float = 0.0
    _cache: dict = field(default_factory=dict, repr=False)

    def rotated(self, angle_deg: float) -> np.ndarray:
        """(2 half + 1)² template turned by ``angle_deg`` (cv2 convention: CCW on screen)."""
        key = round(float(angle_deg), 6)
        t = self._cache.get(key)
        if t is None:
            S = self.master.shape[0]
            c = (S - 1) / 2.0
            M = cv2.getRotationMatrix2D((c, c), float(angle_deg), 1.0)
            M[:, 2] += self.half - c  # centre of the master -> centre of the output
            n = 2 * self.half + 1
            t = cv2.warpAffine(self.master, M, (n, n), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
            self._cache[key] = t
        return t

    def pyramid(self, angle_deg: float, level: int) -> np.ndarray:
        key = (round(float(angle_deg), 6), level)
        t = self._cache.get(key)
        if t is None:
            t = self.rotated(angle_deg)
            for _ in range(level):
                t = cv2.pyrDown(t)
            self._cache[key] = t
        return t

    def angles(self, step_deg: float) -> np.ndarray:
        if self.period_deg <= 0:
            return np.array([0.0])
        n = max(1, int(round(self.period_deg / step_deg)))
        return np.arange(n) * (self.period_deg / n)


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


@dataclass
class Match:
    """One match: ``centre_px`` (2,) sub-pixel (u, v) of the object's centre, ``angle_deg`` of
    the template rotation, ``score`` in [-1, 1] (NCC) or raw (cc)."""

    name: str
    centre_px: np.ndarray
    angle_deg: float
    score: float

    def direction_img(self, template: Template) -> float:
        """Image angle (radians, atan2(dv, du)) of the object's reference direction."""
        return template.a0 - np.radians(self.angle_deg)


def _score_map(image: np.ndarray, tmpl: np.ndarray, method: str) -> np.ndarray:
    return cv2.matchTemplate(image, tmpl, cv2.TM_CCOEFF_NORMED if method == "ncc" else cv2.TM_CCORR)


def _window(image: np.ndarray, centre: np.ndarray, half_t: int, w: int) -> tuple[np.ndarray, int, int]:
    """Image window around ``centre`` where a template of half size ``half_t`` can be placed at
    ±w pixels; returns (window, u0, v0) with u0, v0 the window's top-left."""
    H, W = image.shape
    u, v = int(round(centre[0])), int(round(centre[1]))
    u0, v0 = max(0, u - half_t - w), max(0, v - half_t - w)
    u1, v1 = min(W, u + half_t + w + 1), min(H, v + half_t + w + 1)
    return image[v0:v1, u0:u1], u0, v0


def _quad_peak(s: np.ndarray, i: int, j: int) -> tuple[float, float]:
    """Sub-pixel offset (dx, dy) of the maximum of a 3×3 neighbourhood by a 2D quadratic fit."""
    if not (0 < i < s.shape[0] - 1 and 0 < j < s.shape[1] - 1):
        return 0.0, 0.0
    z = s[i - 1:i + 2, j - 1:j + 2].astype(np.float64)
    dx = 0.5 * (z[1, 2] - z[1, 0])
    dy = 0.5 * (z[2, 1] - z[0, 1])
    dxx = z[1, 2] - 2 * z[1, 1] + z[1, 0]
    dyy = z[2, 1] - 2 * z[1, 1] + z[0, 1]
    dxy = 0.25 * (z[2, 2] - z[2, 0] - z[0, 2] + z[0, 0])
    Hm = np.array([[dxx, dxy], [dxy, dyy]])
    if np.linalg.det(Hm) <= 0 or dxx >= 0:
        return 0.0, 0.0
    off = -np.linalg.solve(Hm, [dx, dy])
    return tuple(np.clip(off, -1.0, 1.0))


def match_template(image: np.ndarray, template: Template, cfg: MatchConfig = MatchConfig(),
                   pyramid: list[np.ndarray] | None = None,
                   exclude: Sequence[tuple[float, float, float]] = ()) -> Match:
    """Find ``template`` in a grayscale ``image`` (any dtype): coarse-to-fine over the pyramid and
    the template's angles; raises ``TemplateNotFound`` below ``cfg.min_score``. ``exclude``:
    (u, v, radius) full-resolution discs where the object's centre may not be (claimed by others)."""
    if pyramid is None:
        pyramid = build_pyramid(image, cfg.levels)
    L = len(pyramid) - 1
    # coarse: whole image, every coarse angle
    best = (-np.inf, None, 0.0)
    for a in template.angles(cfg.coarse_step_deg):
        t = template.pyramid(a, L)
        if t.shape[0] >= pyramid[L].shape[0] or t.shape[1] >= pyramid[L].shape[1]:
            raise PerceptionError(f"template {template.name!r} is larger than the image at pyramid level {L}")
        s = _score_map(pyramid[L], t, cfg.method)
        h = t.shape[0] // 2
        for (eu, ev, er) in exclude:
            cv2.circle(s, (int(round(eu / 2**L)) - h, int(round(ev / 2**L)) - h), int(np.ceil(er / 2**L)), -1e30, -1)
        _, mx, _, loc = cv2.minMaxLoc(s)
        if mx > best[0]:
            best = (mx, np.array(loc, np.float64) + t.shape[0] // 2, a)
    score, centre, angle = best
    step_prev = cfg.coarse_step_deg
    for level in range(L - 1, -1, -1):
        centre = centre * 2.0
        step = cfg.fine_step_deg if level == 0 else cfg.mid_step_deg
        if template.period_deg <= 0:
            cands = np.array([0.0])
        elif level == L - 1 and template.period_deg >= 360:
            # a one-fold part's angle rests on a small feature the coarsest level blurs away
            cands = np.arange(0.0, 360.0, step)
        else:
            cands = angle + np.arange(-step_prev, step_prev + 1e-9, step)
        best = (-np.inf, centre, angle, None, 0, 0)
        for a in cands:
            t = template.pyramid(a, level)
            h = t.shape[0] // 2
            win, u0, v0 = _window(pyramid[level], centre, h, cfg.window_px + (2 if level == L - 1 else 0))
            if win.shape[0] < t.shape[0] or win.shape[1] < t.shape[1]:
                continue
            s = _score_map(win, t, cfg.method)
            _, mx, _, loc = cv2.minMaxLoc(s)
            if mx > best[0]:
                best = (mx, np.array([u0 + loc[0] + h, v0 + loc[1] + h], np.float64), a, s, loc, (u0, v0, h))
        score, centre, angle = best[0], best[1], best[2]
        step_prev = step
    # sub-degree: parabolas through the interpolated peak scores at angle ± step, halving the step
    if template.period_deg > 0:
        step = cfg.fine_step_deg
        for _ in range(3):
            sc = [_peak(pyramid[0], template, a, centre, cfg.method)[0] for a in (angle - step, angle, angle + step)]
            denom = sc[0] - 2 * sc[1] + sc[2]
            if np.all(np.isfinite(sc)) and denom < 0:
                angle = angle + step * float(np.clip(0.5 * (sc[0] - sc[2]) / denom, -1, 1))
            step *= 0.5
    # sub-pixel at the refined angle
    mx, centre = _peak(pyramid[0], template, angle, centre, cfg.method)
    if cfg.method == "ncc" and mx < cfg.min_score:
        raise TemplateNotFound(template.name, mx, cfg.min_score, centre)
    if template.period_deg > 0:
        angle = float(angle % template.period_deg)
    return Match(template.name, centre, float(angle), float(mx))


def _peak(image: np.ndarray, template: Template, angle: float, centre: np.ndarray, method: str) -> tuple[float, np.ndarray]:
    """Sub-pixel peak (interpolated score, centre (2,)) of the template turned by ``angle`` near ``centre``."""
    t = template.rotated(angle)
    h = t.shape[0] // 2
    win, u0, v0 = _window(image, centre, h, 2)
    if win.shape[0] < t.shape[0] or win.shape[1] < t.shape[1]:
        return -np.inf, centre
    s = _score_map(win, t, method)
    _, mx, _, loc = cv2.minMaxLoc(s)
    dx, dy = _quad_peak(s, loc[1], loc[0])
    i, j = loc[1], loc[0]
    if 0 < i < s.shape[0] - 1 and 0 < j < s.shape[1] - 1:  # value of the fitted quadratic at its peak
        gx, gy = 0.5 * (s[i, j + 1] - s[i, j - 1]), 0.5 * (s[i + 1, j] - s[i - 1, j])
        mx = mx + 0.5 * (gx * dx + gy * dy)
    return float(mx), np.array([u0 + j + h + dx, v0 + i + h + dy])


def build_pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    pyr = [np.asarray(image, np.float32)]
    for _ in range(levels):
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


def match_all(image: np.ndarray, templates: Sequence[Template], cfg: MatchConfig = MatchConfig()) -> dict[str, Match | TemplateNotFound]:
    """Match every template in one image (one shared pyramid); a missing object maps to its
    ``TemplateNotFound`` instead of raising."""
    pyr = build_pyramid(image, cfg.levels)
    out: dict[str, Match | TemplateNotFound] = {}
    excl: dict[str, list] = {t.name: [] for t in templates}
    by_name = {t.name: t for t in templates}
    todo = list(by_name)
    for _round in range(4):
        for n in todo:
            try:
                out[n] = match_template(image, by_name[n], cfg, pyr, excl[n])
            except TemplateNotFound as e:
                out[n] = e
        # two templates claiming one object: the higher score keeps it, the other searches again
        todo = []
        found = [n for n in out if isinstance(out[n], Match)]
        for i, a in enumerate(found):
            for b in found[i + 1:]:
                ma, mb = out[a], out[b]
                r = 0.5 * min(by_name[a].half, by_name[b].half)
                if np.linalg.norm(ma.centre_px - mb.centre_px) < r:
                    lose, win = (a, ma) if ma.score < mb.score else (b, mb)
                    excl[lose].append((win.centre_px[0], win.centre_px[1], r))
                    todo.append(lose)
        todo = list(dict.fromkeys(todo))
        if not todo:
            break
    # two similar objects (round vs keyed) may each take the other: keep the better assignment
    names = [n for n in out if isinstance(out[n], Match)]
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if a.split("_")[0] != b.split("_")[0]:
                continue
            ma, mb = out[a], out[b]
            ab = _match_near(image, by_name[a], mb.centre_px, cfg)
            ba = _match_near(image, by_name[b], ma.centre_px, cfg)
            if ab is not None and ba is not None and ab.score + ba.score > ma.score + mb.score + 1e-4:
                out[a], out[b] = ab, ba
    return out


def _match_near(image: np.ndarray, template: Template, centre: np.ndarray, cfg: MatchConfig) -> Match | None:
    """The template's best match with its centre near ``centre`` (a crop of the image)."""
    m = 8 * 2**cfg.levels
    H, W = image.shape[:2]
    u0, v0 = max(0, int(centre[0]) - template.half - m), max(0, int(centre[1]) - template.half - m)
    u1, v1 = min(W, int(centre[0]) + template.half + m + 1), min(H, int(centre[1]) + template.half + m + 1)
    try:
        r = match_template(image[v0:v1, u0:u1], template, cfg.model_copy(update={"min_score": -1.0}))
    except PerceptionError:
        return None
    r.centre_px = r.centre_px + [u0, v0]
    return r


def pair_pegs_holes(matches: dict[str, Match | TemplateNotFound], shapes: Sequence[str]) -> list[tuple[str, Match | None, Match | None]]:
    """Pair each peg with the hole of its shape: (shape, peg match or None, hole match or None)."""
    out = []
    for s in shapes:
        p, h = matches.get(f"peg_{s}"), matches.get(f"hole_{s}")
        out.append((s, p if isinstance(p, Match) else None, h if isinstance(h, Match) else None))
    return out
