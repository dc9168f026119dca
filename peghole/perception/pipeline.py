"""The perception pipeline for n depth views: preprocess -> reconstruct -> localize -> measure."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from peghole import spatial
from peghole.cad.resting import opens_towards_table
from peghole.cad.workpiece import Workpiece
from peghole.config import PerceptionConfig
from peghole.errors import PerceptionError, RegistrationError, SensorError
from peghole.perception import holes as holes_mod
from peghole.perception.uncertainty import state_uncertainty
from peghole.perception.localize import Registration, cached_model_cloud, register_to_cad, transfer_holes
from peghole.perception.localize_anywhere import candidate_rests, register_anywhere
from peghole.perception.preprocess import (
    Region,
    check_view,
    fit_scan_table,
    fit_table_plane,
    level_on_table,
    preprocess_view,
)
from peghole.perception.reconstruct import Reconstruction, reconstruct
from peghole.sensors.camera import View

log = logging.getLogger(__name__)
STAGES = ("preprocess", "reconstruct", "register", "holes")
#: the note of a hole whose axis points down into the table as the part lies
FACES_TABLE = "opens towards the table as the part lies: not measured, not reachable from above"
#: the same for a through hole whose far end, facing up, was measured instead
FACES_TABLE_EXIT = "opens towards the table as the part lies: not reachable from above; measured at its far end"


@dataclass
class LocalizationResult:
    holes: list[holes_mod.HoleEstimate]
    registration: Registration
    reconstruction: Reconstruction
    used_views: list[int]
    timings_s: dict[str, float] = field(default_factory=dict)
    views: list[View] = field(default_factory=list, repr=False)  # the used views as measured (leveled)

    @property
    def T_base_part(self) -> np.ndarray:
        return self.registration.T_base_part

    @property
    def T_base_cam_views(self) -> list[np.ndarray]:
        """The camera pose of each of ``views``: the reconstruction's refined one when it kept
        every view, else each view's own."""
        T = self.reconstruction.T_base_cam
        return T if len(T) == len(self.views) else [v.T_base_cam for v in self.views]

    def failed(self) -> list[holes_mod.HoleEstimate]:
        return [h for h in self.holes if not h.localized]

    def require_all(self) -> "LocalizationResult":
        """Raise PerceptionError when any hole could not be localized."""
        bad = self.failed()
        if bad:
            raise PerceptionError("holes not localized: " + "; ".join(f"{h.name}: {h.note}" for h in bad))
        return self


def part_region(workpiece: Workpiece, T_base_nominal: np.ndarray, max_offset: float, margin: float, table_z: float,
                any_face: bool = False) -> Region:
    """Vertical cylinder (base frame) that holds the part wherever a person may have dropped it:
    its footprint as it rests at the nominal pose (``any_face``: on whichever face, half its
    bounding-box diagonal) plus the offset range and margin."""
    lo, hi = workpiece.mesh.bounds
    center = spatial.apply(T_base_nominal, ((lo + hi) / 2)[None])[0]
    if any_face:
        foot = 0.5 * float(np.linalg.norm(hi - lo))
    else:  # the footprint in the nominal rest frame (the part frame itself for a part upright in its CAD)
        from peghole.cad.resting import footprint_radius

        foot = footprint_radius(workpiece, T_base_nominal)
    radius = foot + np.sqrt(2) * max_offset + margin
    return Region(center, float(radius), table_z - 0.01, table_z + float(np.linalg.norm(hi - lo)) + 0.05)


def scene_cloud(views: list[View], region: Region, table_z: float | None, cfg: PerceptionConfig, seed: int = 0,
                say: Callable[[str], None] = lambda s: None, t: dict | None = None):
    """Stages 1-2: every view preprocessed inside ``region`` and the views reconstructed. With
    ``table_z`` None (or ``table_plane: view0``) the table height is fitted from view 0 and the
    region's height band (built for ``table_z``, or 0 when None) moved onto it. Returns (Reconstruction, used view indices, the views
    (leveled), the mean camera position: the viewpoint normals are oriented to)."""
    t = {} if t is None else t
    t0 = time.perf_counter()
    say("preprocess")
    pp = cfg.preprocess
    fit = pp.table_plane == "view0" or table_z is None
    # Leveling on a fitted table: only when the table was not known at all (the fitted height is
    # then the reference every view is levelled to); table_plane view0 asks for no leveling.
    level = pp.level_on_table and pp.table_plane != "view0"
    if fit:  # a cell that does not know its table: the dominant plane of view 0
        p0 = check_view(views[0], 0)
        z = fit_table_plane(spatial.apply(views[0].T_base_cam, p0), pp.table_threshold_m, seed)
        plane, p_cams = None, {}
        if level:  # view 0's RANSAC height is +-0.5 mm off (plate, seeds 1000-1004): refined on every view's table
            z, plane, p_cams = _refine_table(views, z, pp, region)
        dz = z - (table_z or 0.0)  # the region's height band follows the fitted table
        region = Region(region.center, region.radius, region.z_min + dz, region.z_max + dz)
        table_z = z
    else:
        plane, p_cams = None, {}
    clouds, used, errors, views = [], [], [], list(views)
    if pp.table_plane == "fitted" and not fit:  # the table's tilt and height estimated from the whole scan
        for i, v in enumerate(views):
            try:
                p_cams[i] = check_view(v, i)
            except SensorError:
                pass  # reported again below
        plane = fit_scan_table([views[i] for i in p_cams], list(p_cams.values()), table_z, pp)
        log.debug("table fitted: tilt %.3f deg, height %.2f mm", np.degrees(np.arctan(np.hypot(*plane[:2]))),
                  plane[2] * 1e3)
    for i, v in enumerate(views):
        try:  # a view that fails is skipped (with a warning), the others go on
            p_cam = p_cams[i] if i in p_cams else check_view(v, i)  # back-projected once, for leveling and preprocessing
            if level:
                T, lev = level_on_table(v, table_z, pp, i, p_cam, plane)
                views[i] = v = View(v.depth, v.K, T)
                if lev is not None:
                    log.debug("view %d leveled: %.3f deg, %.2f mm", i, lev.tilt_deg, lev.height_m * 1e3)
            clouds.append(preprocess_view(v, region, table_z, pp, i, p_cam, plane))
            used.append(i)
        except SensorError as e:
            errors.append(str(e))
    if len(used) < max(1, len(views) // 2):
        raise SensorError(f"only {len(used)} of {len(views)} views show the part: " + "; ".join(errors))
    for e in errors:
        log.warning("view skipped: %s", e)
    t["preprocess"] = time.perf_counter() - t0
    # 2. Reconstruct (multiway ICP + pose graph, re-anchored to the robot poses).
    t0 = time.perf_counter()
    say("reconstruct")
    rec = reconstruct(clouds, [views[i].T_base_cam for i in used], cfg.reconstruct)
    rec.table_z = table_z
    t["reconstruct"] = time.perf_counter() - t0
    viewpoint = np.mean([T[:3, 3] for T in rec.T_base_cam], axis=0)
    return rec, used, views, viewpoint


def _refine_table(views: list[View], z0: float, pp, region: Region) -> tuple[float, np.ndarray | None, dict]:
    """(table height, plane or None, the views' points by index): the table fitted from view 0
    at ``z0`` refined on every view's table points (``fit_scan_table``: Tukey least squares with
    the believed poses); ``table_plane: fitted`` keeps its tilt (the plane), otherwise only its
    height at the work area's centre (a flat table). Unchanged where the views see too little table."""
    p_cams = {}
    for i, v in enumerate(views):
        try:
            p_cams[i] = check_view(v, i)
        except SensorError:
            pass  # reported again when the view is preprocessed
    try:
        coef = fit_scan_table([views[i] for i in p_cams], list(p_cams.values()), z0, pp)
    except SensorError:
        return z0, None, p_cams
    z = float(coef[0] * region.center[0] + coef[1] * region.center[1] + coef[2])
    return z, (coef if pp.table_plane == "fitted" else None), p_cams


def localize(views: list[View], workpiece: Workpiece, T_base_nominal: np.ndarray, table_z: float,
             cfg: PerceptionConfig, seed: int = 0, progress: Callable[[str], None] | None = None) -> LocalizationResult:
    """Holes of ``workpiece`` in the base frame from n views with believed camera poses.

    BLAS runs on one thread meanwhile: its products here are small, and OpenBLAS's extra threads
    doubled the preprocess time on a loaded machine (issue #20), with no numerical change."""
    from peghole.perception.blas import one_blas_thread

    with one_blas_thread():
        return _localize(views, workpiece, T_base_nominal, table_z, cfg, seed, progress)


def _localize(views: list[View], workpiece: Workpiece, T_base_nominal: np.ndarray, table_z: float,
              cfg: PerceptionConfig, seed: int, progress: Callable[[str], None] | None) -> LocalizationResult:
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    if not views:
        raise SensorError("no views given; the scan captured nothing")
    say = progress or (lambda s: None)
    t = {}
    raw_views = views
    if cfg.preprocess.shadow_angle_deg > 0:  # 0. mixed pixels out of the clouds' depth images (depth_filter)
        from peghole.perception.depth_filter import without_shadow_pixels

        pp = cfg.preprocess
        views = [without_shadow_pixels(v, pp.shadow_angle_deg, pp.shadow_jump_m, pp.shadow_keep_neighbours)
                 for v in views]
    # 1-2. Preprocess every view, reconstruct. Without a prior the whole work area is searched and
    #      the table height is fitted from the scan.
    anywhere = cfg.localize.placement_prior == "none"
    any_face = anywhere and cfg.localize.rest_faces == "any_stable"
    if anywhere:
        region = part_region(workpiece, T_base_nominal, cfg.localize.anywhere_half_size_m, cfg.preprocess.crop_margin_m, 0.0,
                             any_face)
        table_z = None
    else:
        region = part_region(workpiece, T_base_nominal, cfg.localize.max_offset_m, cfg.preprocess.crop_margin_m, table_z)
    try:
        rec, used, views, viewpoint = scene_cloud(views, region, table_z, cfg, seed, say, t)
    except SensorError as e:
        if anywhere and "views show the part" in str(e):
            raise RegistrationError(f"not found: nothing stands on the table in the work area ({e})") from e
        raise
    if cfg.preprocess.shadow_angle_deg > 0:  # the filter served the clouds; the rims and the checks on the views
        views = [View(r.depth, v.K, v.T_base_cam) for r, v in zip(raw_views, views)]  # read the raw images
    # 3. Register to the CAD and transfer the holes (Algorithm 1).
    t0 = time.perf_counter()
    say("register")
    model = cached_model_cloud(workpiece, cfg.localize.model_spacing_m)
    if anywhere:  # the nominal pose gives only the resting face (or, with any_stable, not even that)
        rests = candidate_rests(workpiece, T_base_nominal[:3, :3], cfg.localize.model_spacing_m, cfg.localize.rest_faces,
                                cfg.localize.max_rest_tilt_deg)
        registration = register_anywhere(rec.cloud, rests[0].model, workpiece, T_base_nominal[:3, :3], cfg.localize,
                                         seed, viewpoint, rests, np.array([T[:3, 3] for T in rec.T_base_cam]))
    else:
        registration = register_to_cad(rec.cloud, model, T_base_nominal, cfg.localize, seed, viewpoint)
    transferred = transfer_holes(workpiece.holes, registration.T_base_part)
    t["register"] = time.perf_counter() - t0
    # 4. Measure each hole directly; fall back to the transfer; flag holes the scan missed.
    t0 = time.perf_counter()
    say("holes")
    used_views = [views[i] for i in used]
    estimates = measure_holes(transferred, rec, used_views, cfg, registration.rmse, registration.fitness)
    t["holes"] = time.perf_counter() - t0
    t["total"] = sum(t[s] for s in STAGES)
    result = LocalizationResult(estimates, registration, rec, used, t, used_views)
    if registration.ambiguous and registration.competitors and cfg.localize.decide_on_scan:
        t0 = time.perf_counter()
        say("decide on the scan's views")
        result, verdict = decide_on_scan(result, workpiece, cfg)
        on_others = verdict is not None and len(verdict.on_other_objects) == len(verdict.agreement)
        if anywhere and result.registration.ambiguous and on_others:  # the part lies elsewhere, or not at all
            say("look elsewhere")
            result = look_elsewhere(result, workpiece, cfg, T_base_nominal, seed) or result
        result.timings_s["register"] += time.perf_counter() - t0
        result.timings_s["total"] = sum(result.timings_s[s] for s in STAGES)
    return result


def decide_on_scan(loc: LocalizationResult, workpiece: Workpiece, cfg: PerceptionConfig,
                   max_hypotheses: int = 4) -> tuple[LocalizationResult, object]:
    """An ambiguous pose judged on the scan's own depth images before any extra view is asked for:
    the winner and its competitors refitted to the scan on the whole surface (so they differ in
    what they show, not in how well they were fitted), then the expected depth of each, the table
    plane beside it, compared with every view's measured depth (``next_best_view.judge_views``:
    the pixels where the hypotheses disagree — the table seen through a hole one of them closes —
    away from their outlines and not occluded). A clear verdict settles the pose (refined from the
    competitor it came from); else the result stays ambiguous, with the verdict's reason. Returns
    (result, verdict); the verdict is None when the refit alone decided."""
    import dataclasses

    from peghole.perception.next_best_view import distinct_poses, judge_views, refit

    reg = loc.registration
    scan = np.asarray(loc.reconstruction.cloud.points)
    raw = [loc.T_base_part] + [np.asarray(c["T_base_part"], float) for c in reg.competitors]
    raw = raw[: 2 * max_hypotheses]
    fitted = refit(raw, scan, workpiece.mesh)
    keep = distinct_poses(fitted, workpiece, max_hypotheses, cfg.localize.distinct_hole_m)
    hyps = [fitted[i] for i in keep]
    if len(hyps) == 1:  # refitted, the competitors converge onto the winner
        return settle_pose(loc, workpiece, raw[0], cfg, f"{reg.method}+refit"), None
    lc = cfg.localize
    verdict = judge_views([v.depth for v in loc.views], hyps, workpiece.mesh, loc.T_base_cam_views,
                          [v.K for v in loc.views], loc.reconstruction.table_z, lc.verdict_k_sigma, lc.verdict_floor_m,
                          lc.verdict_min_pixels, lc.verdict_min_lead)
    if verdict.winner is None:
        return dataclasses.replace(loc, registration=dataclasses.replace(
            reg, method=f"{reg.method} (scan views: {verdict.reason})")), verdict
    return settle_pose(loc, workpiece, raw[keep[verdict.winner]], cfg, f"{reg.method}+scan_views"), verdict


def look_elsewhere(loc: LocalizationResult, workpiece: Workpiece, cfg: PerceptionConfig, T_base_nominal: np.ndarray,
                   seed: int) -> LocalizationResult | None:
    """A second search when every pose of an ambiguous result sits on a larger object (the
    surround rule of ``next_best_view.judge_views``: the part's model fitted to a box's corner):
    the scan's objects those poses touch (Euclidean clusters, 2.5 voxels) are left out and the
    prior-free search runs on the rest (its faces and rests as the first search's). Its result is
    taken only when its winner lies clear on the scan's views (its surround filled at most
    ``next_best_view.CLEAR``); else None (the result stays as it was). It may be ambiguous in
    turn (among its own competitors: ``decide_on_scan`` is run on it)."""
    import dataclasses

    from scipy.spatial import cKDTree

    from peghole.perception.next_best_view import CLEAR, surround_filled
    from peghole.perception.scene_match import euclidean_clusters

    cloud, lc = loc.reconstruction.cloud, cfg.localize
    if lc.placement_prior != "none":  # a pose prior bounds the search to its place: nowhere else to look
        return None
    P, v = np.asarray(cloud.points), lc.global_voxel_m
    labels = np.full(len(P), -1)
    for c, idx in enumerate(euclidean_clusters(P, 2.5 * v, 10)):
        labels[idx] = c
    firsts = [loc.T_base_part] + [np.asarray(c["T_base_part"], float) for c in loc.registration.competitors]
    M, tree, touched = np.asarray(cached_model_cloud(workpiece, lc.model_spacing_m).points), cKDTree(P), set()
    for T in firsts:  # the objects under the first poses
        d, i = tree.query(spatial.apply(T, M), distance_upper_bound=2 * v)
        touched |= set(labels[i[np.isfinite(d)]].tolist()) - {-1}
    keep = np.nonzero(~np.isin(labels, sorted(touched)))[0]
    if len(keep) < 100:
        return None
    rec = loc.reconstruction
    rests = candidate_rests(workpiece, T_base_nominal[:3, :3], lc.model_spacing_m, lc.rest_faces, lc.max_rest_tilt_deg)
    cams = np.array([T[:3, 3] for T in rec.T_base_cam])
    try:
        reg = register_anywhere(cloud.select_by_index(keep), rests[0].model, workpiece, T_base_nominal[:3, :3], lc,
                                seed, cams.mean(0), rests, cams)
    except RegistrationError:
        return None
    filled = surround_filled([w.depth for w in loc.views], [reg.T_base_part], workpiece.mesh, loc.T_base_cam_views,
                             [w.K for w in loc.views], rec.table_z, lc.verdict_k_sigma, lc.verdict_floor_m,
                             lc.verdict_min_pixels)[0]
    if not filled <= CLEAR:  # it must lie clear (nan: its surround not seen)
        return None
    reg = dataclasses.replace(reg, method=f"{reg.method}+elsewhere (surround filled {filled:.2f})")
    estimates = measure_holes(transfer_holes(workpiece.holes, reg.T_base_part), rec, loc.views, cfg, reg.rmse,
                              reg.fitness)
    other = dataclasses.replace(loc, holes=estimates, registration=reg)
    return decide_on_scan(other, workpiece, cfg)[0] if reg.ambiguous and reg.competitors else other


def measure_holes(transferred: list, rec: Reconstruction, used_views: list[View], cfg: PerceptionConfig,
                  registration_rmse: float = 0.0, registration_fitness: float = 1.0) -> list:
    """Stage 4: each transferred hole measured on the views (its rim), else kept as the CAD
    transfer, or flagged: not covered by the scan, or opening towards the table (a through hole
    then measured at its far end, which faces up: fabrication moves the whole bore, so the far
    rim's shift is the entry's); each with its stated uncertainty (``perception.uncertainty``:
    the hole's own, the registration's ``registration_rmse`` and the camera poses')."""
    merged = np.asarray(rec.cloud.points)
    estimates = []
    hc = cfg.localize.holes
    near = {h.name: np.linalg.norm(merged - h.center, axis=1) < 0.5 * h.diameter + 0.012 for h in transferred}
    measured = [h for h in transferred if hc.enabled and not opens_towards_table(h.axis) and near[h.name].sum() >= 20]
    fits = {h.name: holes_mod.rim_fits(used_views, rec.T_base_cam, h, hc) for h in measured}
    beta = holes_mod.view_bias(list(fits.values()), hc)  # the views' rim bias, shared by every hole of the scan
    for h in transferred:
        if opens_towards_table(h.axis) and h.through and cfg.localize.holes.enabled:
            estimates.append(_measure_far_end(h, merged, used_views, rec, cfg, beta))
        elif opens_towards_table(h.axis):  # the part lies on it: nothing to measure, nothing to reach
            estimates.append(holes_mod.HoleEstimate(h.name, h, "cad", 0.5, 0, float("nan"), FACES_TABLE,
                                                    hc.cad_prior_sigma_m, holes_mod.cad_yaw_sigma(h, hc)))
        elif near[h.name].sum() < 20:
            estimates.append(holes_mod.HoleEstimate(h.name, h, "not_covered", 0.0, 0, float("nan"),
                                                    "the scan has no points around this hole; add a view that sees it"))
        elif h.name in fits:  # measured: seen, facing up, direct measurement on
            estimates.append(holes_mod.fuse_rim(fits[h.name], h, hc, beta))
        else:
            estimates.append(holes_mod.HoleEstimate(h.name, h, "cad", 0.5, 0, float("nan"), "direct measurement off",
                                                    hc.cad_prior_sigma_m, holes_mod.cad_yaw_sigma(h, hc)))
    return state_uncertainty(estimates, registration_rmse, rec.T_base_cam, hc, registration_fitness)


def _measure_far_end(h, merged: np.ndarray, used_views: list[View], rec: Reconstruction,
                     cfg: PerceptionConfig, beta: float | None = None) -> holes_mod.HoleEstimate:
    """A through hole that opens towards the table, measured at its far end (centre ``depth``
    along -axis, opening along -axis): the entry moved by the far rim's shift (fabrication moves
    the bore rigidly, peghole.sim.randomize.fabricate), else the CAD transfer."""
    far = h.moved(h.center - h.axis * h.depth, -h.axis)
    near = np.linalg.norm(merged - far.center, axis=1) < 0.5 * far.diameter + 0.012
    hc = cfg.localize.holes
    cad = (hc.cad_prior_sigma_m, holes_mod.cad_yaw_sigma(h, hc))  # the transfer's own stated sigma
    if near.sum() < 20:
        return holes_mod.HoleEstimate(h.name, h, "cad", 0.5, 0, float("nan"), FACES_TABLE, *cad)
    m = holes_mod.measure_hole(used_views, rec.T_base_cam, far, hc, beta)
    if m.source != "rim":
        return holes_mod.HoleEstimate(h.name, h, "cad", 0.5, 0, float("nan"), f"{FACES_TABLE} ({m.note})", *cad)
    return holes_mod.HoleEstimate(h.name, h.moved(h.center + (m.hole.center - far.center)), "rim", m.confidence,
                                  m.n_views, m.spread, f"{FACES_TABLE_EXIT}: {m.note}", m.sigma_m, m.yaw_sigma_deg)


def refine_pose(loc: LocalizationResult, workpiece: Workpiece, T_base_part: np.ndarray,
                cfg: PerceptionConfig) -> tuple[np.ndarray, float, float]:
    """(T_base_part, fitness, rmse): ``T_base_part`` refined by the fine ICP (the last two
    correspondence distances) of the reconstruction against the side of the model that faces up
    at that pose — what the search gave only its winner, at full resolution."""
    from peghole.perception.registration import icp_point_to_plane_o3d

    lc = cfg.localize
    up = np.asarray(T_base_part)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    model = cached_model_cloud(workpiece, lc.model_spacing_m, up)
    r = icp_point_to_plane_o3d(loc.reconstruction.cloud, model, spatial.invert(T_base_part), lc.icp_max_corr_m[-2:],
                               lc.icp_iterations)
    return spatial.invert(np.asarray(r.transformation)), float(r.fitness), float(r.inlier_rmse)


def settle_pose(loc: LocalizationResult, workpiece: Workpiece, T_base_part: np.ndarray, cfg: PerceptionConfig,
                method: str, refine: bool = True) -> LocalizationResult:
    """``loc`` decided for ``T_base_part`` (one of its competing poses, chosen by other evidence:
    the next-best view): that pose, refined (``refine_pose``) unless ``refine`` is False (it was
    already, on more data), its holes transferred and measured again, the registration no longer
    ambiguous (its ``method`` says what decided)."""
    import dataclasses

    reg = loc.registration
    if refine:
        T, fitness, rmse = refine_pose(loc, workpiece, T_base_part, cfg)
        reg = dataclasses.replace(reg, fitness=fitness, rmse=rmse)
    else:
        T = np.asarray(T_base_part, float)
    from peghole.cad.resting import face_of

    face = face_of(workpiece, T, cfg.localize.max_rest_tilt_deg)  # the face the chosen pose rests on
    reg = dataclasses.replace(reg, T_base_part=T, ambiguous=False, method=method, face=face)
    holes = measure_holes(transfer_holes(workpiece.holes, T), loc.reconstruction, loc.views, cfg, reg.rmse,
                          reg.fitness)
    return dataclasses.replace(loc, holes=holes, registration=reg)
