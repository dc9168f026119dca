"""Measure each hole directly: fit its rim in every view that sees it (DESIGN.md error source 3).

Transfer from the CAD (Algorithm 1) carries the CAD-to-part fabrication deviation. Here, for each
view facing the hole, the full-resolution pixels around the transferred centre are
back-projected, expressed in the hole frame, the local surface plane is fitted outside the rim,
the innermost surface point of each angle bin is taken as a rim point and a circle is fitted to
them. The per-view centres are combined robustly; a hole whose rim is not seen well keeps the
CAD transfer, with a lower confidence.

A square or rectangular hole's rim is a rectangle of its size: the same evidence separated by the
rectangle of the widest margin over its centre and its yaw about the axis (within
``max_yaw_deg`` of the transferred one), so the rim measures the yaw too; the fused estimate
turns the transferred x_axis by the rim's yaw with the centre's weight.

Per hole, rim or CAD by a measured criterion: a view counts only when it resolves the rim — the
hole's radius spans at least ``min_radius_px`` pixels there and the fit's misfit is under
``max_residual_px`` pixel footprints — and the rim's error floor in the fusion is at least
``rim_floor_px`` footprints; fewer than ``min_views`` such views keep the CAD transfer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from peghole import spatial
from peghole.cad.workpiece import Hole
from peghole.config import HoleMeasureConfig
from peghole.sensors.camera import View
from peghole.sensors.camera import points_from_depth

KEY_MARGIN_M = 0.001  # a keyed bore's slot: hole evidence within this of its sides is the slot's, not the circle's


@dataclass
class RimFit:
    view: int
    center_base: np.ndarray  # (3,) metres
    radius: float
    residual: float  # RMS of rim points about the circle (m)
    coverage: float  # share of angle bins with a rim point
    footprint: float = float("nan")  # pixel size on the surface at the hole (m): the view's resolution there
    yaw: float = 0.0  # a square/rect rim's turn about the axis from the transferred hole's x_axis (rad)
    # the unit vector from the hole to the camera, its part in the entry plane (base frame; length sin of the
    # incidence): the direction a view's rim comes out shifted along (``view_bias``)
    view_dir: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def resolves(self, radius: float, cfg: HoleMeasureConfig) -> bool:
        """The view resolves the rim: the hole's radius spans ``min_radius_px`` pixels and the
        fit's misfit stays under ``max_residual_px`` pixel footprints (measured on the zoo: the
        views failing either came out 1.8 mm off on average, those passing 1.1 mm)."""
        return (radius / self.footprint >= cfg.min_radius_px
                and self.residual <= cfg.max_residual_px * self.footprint)


def _pixels_near(view: View, T_cam_base: np.ndarray, center_base: np.ndarray, radius: float) -> np.ndarray:
    """Camera-frame points of the pixels whose rays pass within ``radius`` of the centre."""
    K = view.K
    c_cam = spatial.apply(T_cam_base, center_base[None])[0]
    if c_cam[2] <= 0.05:
        return np.zeros((0, 3))
    uv = K.project(c_cam[None])[0]
    r_px = K.fx * radius / c_cam[2] * 1.6 + 2  # margin for oblique views
    u0, u1 = int(max(0, uv[0] - r_px)), int(min(K.width, uv[0] + r_px + 1))
    v0, v1 = int(max(0, uv[1] - r_px)), int(min(K.height, uv[1] + r_px + 1))
    if u1 <= u0 or v1 <= v0:
        return np.zeros((0, 3))
    return points_from_depth(view.depth, K, window=(u0, u1, v0, v1))[0]


def _separating_circle(q: np.ndarray, is_hole: np.ndarray, radius: float, max_shift: float,
                       margin: float, step: float = 0.00025) -> np.ndarray:
    """Centre (2,) of the circle of the given radius that separates hole evidence (inside) from
    surface evidence (outside) with the widest margin (a squared hinge, as a soft-margin SVM):
    with evidence one pixel apart, the boundary lands midway between the two sets instead of
    anywhere in the gap. Coarse grid over +-max_shift, then Gauss-Newton on the active terms."""
    sign = np.where(is_hole, 1.0, -1.0)  # hole points want d < r - margin, surface d > r + margin

    def cost(C: np.ndarray) -> np.ndarray:
        d = np.linalg.norm(q[None, :, :] - C[:, None, :], axis=2)
        return (np.maximum(0.0, sign * (d - radius) + margin) ** 2).sum(1)

    g = np.arange(-max_shift, max_shift + 1e-12, 4 * step)
    G = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    G = G[np.linalg.norm(G, axis=1) <= max_shift]
    c = G[np.argmin(cost(G))]
    for _ in range(20):  # Gauss-Newton on the points on their wrong side
        d = q - c
        r = np.linalg.norm(d, axis=1)
        viol = sign * (r - radius) + margin > 0
        if viol.sum() < 3:
            break
        J = -sign[viol, None] * d[viol] / np.maximum(r[viol, None], 1e-9)
        e = sign[viol] * (r[viol] - radius) + margin
        dc, *_ = np.linalg.lstsq(J, -e, rcond=None)
        c = c + dc
        if np.linalg.norm(dc) < 1e-6:
            break
    return c


def rect_signed_distance(q: np.ndarray, c: np.ndarray, yaw: float, half: tuple[float, float]) -> np.ndarray:
    """Signed distance (n,) of points ``q`` (n, 2) to the boundary of the rectangle of half sides
    ``half`` centred at ``c`` and turned by ``yaw``: negative inside (the box SDF: Quilez)."""
    cth, sth = np.cos(yaw), np.sin(yaw)
    d = q - c
    u = np.abs(d[:, 0] * cth + d[:, 1] * sth) - half[0]
    v = np.abs(-d[:, 0] * sth + d[:, 1] * cth) - half[1]
    return np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0)) + np.minimum(np.maximum(u, v), 0.0)


def _separating_rect(q: np.ndarray, is_hole: np.ndarray, half: tuple[float, float], max_shift: float,
                     max_yaw: float, margin: float) -> tuple[np.ndarray, float]:
    """(centre (2,), yaw rad) of the rectangle of half sides ``half`` that separates hole evidence
    (inside) from surface evidence (outside) with the widest margin — the squared hinge of
    ``_separating_circle`` on the signed distance: a 1 mm x 1° grid over ±max_shift x ±max_yaw,
    then scipy's least squares on the hinge terms."""
    from scipy.optimize import least_squares

    sign = np.where(is_hole, 1.0, -1.0)

    def hinge(x: np.ndarray) -> np.ndarray:
        return np.maximum(0.0, sign * rect_signed_distance(q, x[:2], x[2], half) + margin)

    g = np.arange(-max_shift, max_shift + 1e-12, 0.001)
    yaws = np.linspace(-max_yaw, max_yaw, 2 * int(np.ceil(np.degrees(max_yaw))) + 1)
    grid = [np.array([x, y, a]) for a in yaws for x in g for y in g if np.hypot(x, y) <= max_shift]
    x0 = min(grid, key=lambda x: float(np.sum(hinge(x) ** 2)))
    sol = least_squares(hinge, x0, x_scale=np.array([1e-3, 1e-3, 1e-2]), method="trf", max_nfev=200,
                        bounds=([-max_shift, -max_shift, -max_yaw], [max_shift, max_shift, max_yaw]))
    return sol.x[:2], float(sol.x[2])


def fit_rim_in_view(view: View, T_base_cam: np.ndarray, hole: Hole, cfg: HoleMeasureConfig, index: int) -> RimFit | None:
    """The hole's entry circle as seen in one view, or None when the view does not show it well.

    1. Back-project the pixels around the transferred centre into the hole frame.
    2. Fit the local surface (a quadric) on the ring outside the rim (robust, three passes).
    3. Intersect every pixel's ray with that plane: a return deeper than the plane (the ray went
       into the hole and hit its wall or what lies below) is hole evidence at the crossing point;
       a return on the plane is surface evidence where it lies. Dropouts are no evidence.
    4. The circle of the hole's diameter that separates the two sets widest is the rim (a keyed
       bore's slot, where the transferred key points: its hole evidence is left out, the surface
       beyond the slot's end kept).
    """
    r_nom = 0.5 * hole.diameter
    cam = T_base_cam[:3, 3]
    to_cam = cam - hole.center
    if hole.axis @ to_cam / np.linalg.norm(to_cam) < cfg.min_cos_view:
        return None
    outer = r_nom + cfg.max_shift_m + cfg.annulus_m
    p_cam = _pixels_near(view, spatial.invert(T_base_cam), hole.center, outer)
    if len(p_cam) < 50:
        return None
    T_base_hole = hole.frame()
    T_hole_cam = spatial.invert(T_base_hole) @ T_base_cam
    p = spatial.apply(T_hole_cam, p_cam)
    o = T_hole_cam[:3, 3]  # camera centre in the hole frame
    rho = np.linalg.norm(p[:, :2], axis=1)
    ring = (rho > r_nom + cfg.max_shift_m + 0.001) & (rho < outer) & (np.abs(p[:, 2]) < 0.01)
    sel = ring
    x, y = p[:, 0], p[:, 1]
    basis = np.column_stack([x, y, np.ones(len(p)), x * x, x * y, y * y])  # quadric: curved parts
    for _ in range(3):
        if sel.sum() < 30:
            return None
        quad, *_ = np.linalg.lstsq(basis[sel], p[sel, 2], rcond=None)
        dz = p[:, 2] - basis @ quad
        sigma = max(1.4826 * np.median(np.abs(dz[sel])), 2e-4)
        sel = ring & (np.abs(dz) < 3 * sigma)
    coef = quad[:3]  # tangent plane at the transferred centre
    band = max(cfg.plane_band_m, 3 * sigma)
    # Ray-plane crossing: n.x = d with n = (-a, -b, 1), d = c.
    n = np.array([-coef[0], -coef[1], 1.0])
    ray = p - o
    t = (coef[2] - n @ o) / (ray @ n)
    q = o + t[:, None] * ray
    beyond = (1.0 - t) * np.linalg.norm(ray, axis=1) / np.linalg.norm(n)  # depth behind the plane along the ray
    is_hole = beyond > band
    is_surf = np.abs(dz) < band
    # Hole evidence sits where the ray crossed the entry plane; surface evidence where the
    # point is (a return from the top of the wall is surface at the rim, not inside it).
    xy = np.where(is_hole[:, None], q[:, :2], p[:, :2])
    use = (is_hole | is_surf) & (np.linalg.norm(xy, axis=1) < outer)
    # Hole evidence beyond the opening's reach is another drop: a part edge, a step (zoo:bracket:0's
    # h2, 10 mm from the part's front edge, came out 3 mm off towards it in every view).
    if hole.size is not None:
        reach = rect_signed_distance(xy, np.zeros(2), 0.0, (0.5 * hole.size[0], 0.5 * hole.size[1]))
    else:
        reach = np.linalg.norm(xy, axis=1) - r_nom
    use &= ~is_hole | (reach < cfg.max_shift_m + 0.001)
    if hole.key is not None:  # a keyed bore: a drop in its slot (towards the frame's +x) is not the circle's
        use &= ~(is_hole & (xy[:, 0] > 0.0) & (np.abs(xy[:, 1]) < 0.5 * hole.key[0] + KEY_MARGIN_M))
    q2, hole_flag = xy[use], is_hole[use]
    if hole_flag.sum() < 8 or (~hole_flag).sum() < 30:
        return None
    footprint = float(np.median(p_cam[:, 2])) / view.K.fx  # pixel size on the surface (m)
    yaw = 0.0
    if hole.size is None:
        c = _separating_circle(q2, hole_flag, r_nom, cfg.max_shift_m, 0.5 * footprint)
        sd = np.linalg.norm(q2 - c, axis=1) - r_nom  # signed distance to the rim, < 0 inside
    else:  # a square/rect rim: its centre and its yaw (the hole frame's x is the transferred x_axis)
        half = (0.5 * hole.size[0], 0.5 * hole.size[1])
        c, yaw = _separating_rect(q2, hole_flag, half, cfg.max_shift_m, np.radians(cfg.max_yaw_deg), 0.5 * footprint)
        sd = rect_signed_distance(q2, c, yaw, half)
    # Diagnostics: angular coverage of surface evidence near the rim, and misfit.
    d = q2 - c
    r = np.linalg.norm(d, axis=1)
    near = (~hole_flag) & ((r < r_nom + 0.003) if hole.size is None else (sd < 0.003))
    ang = np.floor((np.arctan2(d[near, 1], d[near, 0]) + np.pi) / (2 * np.pi) * cfg.bins).astype(int) % cfg.bins
    coverage = len(np.unique(ang)) / cfg.bins
    wrong = np.where(hole_flag, r - r_nom, r_nom - r) if hole.size is None else np.where(hole_flag, sd, -sd)
    resid = float(np.sqrt(np.mean(np.maximum(wrong, 0.0) ** 2)))
    # Radius estimate (a diagnostic): median distance of the surface evidence within 3 mm of the rim.
    radius = float(np.median(r[near])) if near.any() else float("nan")
    z = np.array([c[0], c[1], 1.0, c[0] ** 2, c[0] * c[1], c[1] ** 2]) @ quad
    center_base = spatial.apply(T_base_hole, np.array([[c[0], c[1], z]]))[0]
    u = to_cam / np.linalg.norm(to_cam)
    return RimFit(index, center_base, radius, resid, coverage, footprint, yaw, u - (u @ hole.axis) * hole.axis)


@dataclass
class HoleEstimate:
    name: str
    hole: Hole  # best estimate in the base frame
    source: str  # "rim" (measured) or "cad" (transferred only) or "not_covered"
    confidence: float  # 0..1
    n_views: int
    spread: float  # std of per-view centres (m)
    note: str = ""
    # the stated uncertainty (peghole.perception.uncertainty): sigma per axis in the entry plane (m) and a
    # square/rect hole's yaw sigma (deg); measure_hole states the hole's own part, the pipeline adds the
    # registration's and the camera poses'
    sigma_m: float = float("nan")
    yaw_sigma_deg: float | None = None

    @property
    def localized(self) -> bool:
        return self.source != "not_covered"


def rim_fits(views: list[View], T_base_cam: list[np.ndarray], hole_cad: Hole, cfg: HoleMeasureConfig) -> list[RimFit]:
    """The views' rim fits of one (transferred) hole that count: seen well (coverage, misfit),
    resolved (``RimFit.resolves``) and within ``max_shift_m`` of the transfer."""
    fits = []
    for i, (v, T) in enumerate(zip(views, T_base_cam)):
        f = fit_rim_in_view(v, T, hole_cad, cfg, i)
        if f is None or f.coverage < cfg.min_coverage or f.residual > cfg.max_residual_m:
            continue
        if not f.resolves(0.5 * hole_cad.min_width, cfg):
            continue
        if np.linalg.norm(f.center_base - hole_cad.center) > cfg.max_shift_m:
            continue
        fits.append(f)
    return fits


GATE_M = 0.0015  # a view's rim centre further than this from the views' median is an outlier


def _gated(C: np.ndarray) -> np.ndarray:
    """The views whose centres lie within ``GATE_M`` of their median (a boolean mask)."""
    return np.linalg.norm(C - np.median(C, axis=0), axis=1) < GATE_M


def view_bias(fit_sets: list[list[RimFit]], cfg: HoleMeasureConfig) -> float:
    """β of the views' shared rim bias: a view's rim centre comes out shifted towards the camera
    by β · footprint · sin(incidence), along the view direction in the entry plane
    (``RimFit.view_dir``). Fitted jointly over every hole of the scan (``fit_sets``, a list of
    fits per hole): centre_ih = c_h + β g_ih, g = footprint · view_dir, least squares with a free
    c_h per hole on the gated views, with a normal prior β ~ N(``view_bias_prior``,
    ``view_bias_prior_sd``²) weighed against the residual variance; gated again after the
    correction and refitted once. Clipped to [0, ``view_bias_max``]: the bias is towards the camera.

    Why: the separating circle's evidence is one-sided in an oblique view — the far wall's top
    returns lie within the surface band and count as surface at the rim; mixed pixels (a D435's
    flying pixels) sit only at the near rim's depth edge — so every view's circle leans towards
    its camera. Measured on simulated D435 scans of the panel (the views' centres against the
    truth, 8 seeds): β = 1.02 ± 0.30 nominal, 1.36 ± 0.44 with flying pixels, 0.79 ± 0.26 in the
    hard world; the prior is the nominal figure, the method's own. Views from several sides tell
    β from the centres; views from one side leave it near the prior."""
    if cfg.view_bias != "fitted":
        return 0.0
    beta0, var0 = cfg.view_bias_prior, cfg.view_bias_prior_sd**2
    beta = 0.0
    for _ in range(2):  # gated on the raw centres, then on the corrected ones
        num = den = 0.0
        res, n_obs, n_par = [], 0, 1
        for fits in fit_sets:
            if len(fits) < 2:
                continue
            C = np.array([f.center_base for f in fits])
            G = np.array([f.footprint * f.view_dir for f in fits])
            inl = _gated(C - beta * G)
            if inl.sum() < 2:
                continue
            dC, dG = C[inl] - C[inl].mean(0), G[inl] - G[inl].mean(0)  # c_h eliminated
            num, den = num + float(np.sum(dC * dG)), den + float(np.sum(dG * dG))
            res.append((dC, dG))
            n_obs, n_par = n_obs + 3 * int(inl.sum()), n_par + 3
        if den <= 0.0 or n_obs <= n_par:  # nothing tells β: the prior's
            return float(np.clip(beta0, 0.0, cfg.view_bias_max))
        b_ls = num / den
        s2 = sum(float(np.sum((dC - b_ls * dG) ** 2)) for dC, dG in res) / (n_obs - n_par)  # residual variance
        lam = s2 / var0  # the prior's weight in the normal equations
        beta = float(np.clip((num + lam * beta0) / (den + lam), 0.0, cfg.view_bias_max))
    return beta


def measure_hole(views: list[View], T_base_cam: list[np.ndarray], hole_cad: Hole, cfg: HoleMeasureConfig,
                 beta: float | None = None) -> HoleEstimate:
    """Combine per-view rim fits of one (transferred) hole into the final estimate; ``beta``: the
    views' rim bias (``view_bias``; None: fitted on this hole's own views)."""
    fits = rim_fits(views, T_base_cam, hole_cad, cfg)
    return fuse_rim(fits, hole_cad, cfg, view_bias([fits], cfg) if beta is None else beta)


def fuse_rim(fits: list[RimFit], hole_cad: Hole, cfg: HoleMeasureConfig, beta: float = 0.0) -> HoleEstimate:
    """One hole's estimate from its views' rim fits (``rim_fits``), each centre corrected by the
    views' rim bias ``beta`` (``view_bias``), fused with the CAD transfer."""
    if len(fits) < cfg.min_views:
        return HoleEstimate(hole_cad.name, hole_cad, "cad", 0.5, len(fits), float("nan"),
                            f"rim resolved in {len(fits)} view(s) (need {cfg.min_views}); CAD transfer kept",
                            cfg.cad_prior_sigma_m, cad_yaw_sigma(hole_cad, cfg))
    C = np.array([f.center_base - beta * f.footprint * f.view_dir for f in fits])
    inl = _gated(C)
    C = C[inl]
    if len(C) < cfg.min_views:
        return HoleEstimate(hole_cad.name, hole_cad, "cad", 0.5, len(C), float("nan"),
                            f"rim fits of {len(fits)} views disagree; CAD transfer kept",
                            cfg.cad_prior_sigma_m, cad_yaw_sigma(hole_cad, cfg))
    rim = C.mean(0)
    yaws = np.array([f.yaw for f in fits])[inl]
    spread = float(np.sqrt(np.mean(np.sum((C - rim) ** 2, axis=1))))
    # Fuse the measurement with the CAD transfer, each weighted by its variance: the rim's from
    # the scatter of its views (plus a floor for the error they share), the transfer's from the
    # part's fabrication tolerance. A rim seen in few, scattered views moves the estimate less.
    footprint = float(np.median([f.footprint for f in fits]))
    floor = max(cfg.rim_floor_sigma_m, cfg.rim_floor_px * footprint)
    var_rim = spread**2 / len(C) + floor**2
    var_cad = cfg.cad_prior_sigma_m**2
    w = var_cad / (var_cad + var_rim)
    center = w * rim + (1.0 - w) * hole_cad.center
    hole = hole_cad.moved(center)
    note = f"rim fitted in {len(C)} view(s), weight {w:.2f} against the CAD transfer"
    if beta > 0.0:
        note += f", view bias {beta:.2f} footprints corrected"
    sigma = float(np.sqrt(var_rim * var_cad / (var_rim + var_cad)))  # the fused estimate's own (inverse-variance)
    yaw_sigma = None
    if hole_cad.size is not None:  # the yaw fused with the same weight: the rim's turn, scaled
        yaw = float(w * np.median(yaws))
        hole = hole.turned(yaw)
        note += f"; yaw from the rim {np.degrees(yaw):+.2f}° (views {np.degrees(yaws.min()):+.1f}..{np.degrees(yaws.max()):+.1f}°)"
        # its sigma as the fused estimate's: the views' scatter / sqrt(n) and a floor, against the transfer's
        v_rim = float(np.degrees(np.std(yaws)) ** 2 / len(yaws) + cfg.rim_yaw_floor_deg**2)
        v_cad = cfg.cad_prior_yaw_sigma_deg**2
        yaw_sigma = float(np.sqrt(w**2 * v_rim + (1.0 - w) ** 2 * v_cad))
    return HoleEstimate(hole_cad.name, hole, "rim", float(w), int(len(C)), spread, note, sigma, yaw_sigma)


def cad_yaw_sigma(hole: Hole, cfg: HoleMeasureConfig) -> float | None:
    """A square/rect hole's yaw sigma from the CAD transfer alone (deg); None for a round hole,
    keyed or not. A keyed bore's yaw is the CAD's through the registered pose (0.01-0.2 deg off in
    the arm cycle); stating the square transfer's 2 deg widened its rotation sweep to ±6 deg and
    cost more than it found: benchmarks/shapes.py keyed, 59/60 inserted at 1.3-1.5 s mean without
    it, 55/60 at 5.6-7.4 s with it (commit 666db86)."""
    return None if hole.size is None else float(cfg.cad_prior_yaw_sigma_deg)
