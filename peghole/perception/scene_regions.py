"""Find a part in a whole recorded scan without a region of interest (issue #16's recorded-scan
path): the part may rest on any surface of the scene, not only on its dominant plane.

``scene_match.find_model`` assumes the part rests on the scan's dominant plane. A real scan (the
SICK scene: a floor, boxes, a housing on top of a box 30 cm above the floor) breaks that: fitted
on the whole scan, the floor wins, the housing merges into one 1.5 m cluster with everything on
it, and the best pose is a wrong one elsewhere. So, without ``roi_m``:

1. Support surfaces: planes peeled off the scan one after another (the deterministic RANSAC of
   ``registration.fit_plane_ransac`` with a tight band), each split into connected patches; a
   patch at least as wide as a fraction of the part is a surface the part may rest on.
2. Each surface's neighbourhood (its bounding box grown by the part's extent) becomes a region of
   interest, and ``find_model`` runs there as it would inside a user's ROI (its own plane, its own
   clusters, the same verification). The whole scan is tried too, as before. Each plausible
   place (a region's winner or verified finalist with support >= ``zoom_min_support``, places
   closer than half the part's extent counted once, at most ``max_close_looks``, best first) is
   then looked at closely: ``find_model`` again in
   a box of +-``zoom`` x the part's extent around it, where the surface under it is the plane and
   its neighbours are cut away (on the SICK scan the housing's own neighbourhood ROI, 46 cm deep,
   still held a wall and gave a pose 9 cm off at overlap 0.41; the close look finds it).
3. The close looks' verified results (and the coarse ones that passed) are pooled: poses whose
   centres lie within half the part's extent are one place (the best kept; its rivals there are
   the runner-up). One verified pose: found, with the runner-up taken over every region.
   Two or more verified poses apart: the scan holds the part twice (or a wrong pose passes the
   checks as well as the right one) - reported as ``found twice`` with where, never one of them
   picked.
"""

from __future__ import annotations

import numpy as np

from peghole import spatial
from peghole.perception.registration import fit_plane_ransac, point_spacing
from peghole.perception.scene_match import (MatchResult, SceneMatchConfig, ambiguity_verdict, euclidean_clusters,
                                            find_model, is_ambiguous, pose_difference)


def support_regions(points: np.ndarray, model_extent: float, cfg: SceneMatchConfig) -> list[tuple[float, ...]]:
    """ROIs (xmin, xmax, ymin, ymax, zmin, zmax, m) around the scan's support surfaces (module
    docstring, step 1), largest surface first, at most ``cfg.max_regions``."""
    P = np.asarray(points, float)
    spacing = point_spacing(P)
    rng = np.random.default_rng(cfg.plane_seed)
    patches: list[np.ndarray] = []
    rest = P
    for _ in range(cfg.max_support_planes):
        if len(rest) < cfg.min_region_points:
            break
        _, on = fit_plane_ransac(rest, cfg.region_plane_threshold_m, cfg.plane_iterations, rng)  # peel one plane
        if on.sum() < cfg.min_region_points:
            break
        for c in euclidean_clusters(rest[on], 2.5 * spacing, cfg.min_region_points)[: cfg.patches_per_plane]:
            Q = rest[on][c]
            if np.sort(Q.max(0) - Q.min(0))[1] >= cfg.min_patch_width * model_extent:  # wide enough to hold it
                patches.append(Q)
        rest = rest[~on]
    patches.sort(key=lambda Q: -len(Q))
    grow = cfg.region_margin * model_extent
    return [tuple(np.column_stack([Q.min(0) - grow, Q.max(0) + grow]).ravel().tolist())
            for Q in patches[: cfg.max_regions]]


def _score(r: MatchResult) -> float:
    return r.support + r.overlap - r.free_space


def find_model_anywhere(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, cfg: SceneMatchConfig,
                        rng_seed: int, origin: np.ndarray | None = None) -> MatchResult:
    """``find_model`` over the whole scan and every support surface's neighbourhood (module
    docstring); with ``cfg.roi_m`` or ``search_regions`` off, ``find_model`` alone."""
    if cfg.roi_m is not None or not cfg.search_regions:
        return find_model(points, vertices, faces, cfg, np.random.default_rng(rng_seed), origin)
    V = np.asarray(vertices, float)
    extent = float(np.linalg.norm(V.max(0) - V.min(0)))
    centre = 0.5 * (V.min(0) + V.max(0))
    P = np.asarray(points, float)
    memo: dict = {}  # a crop searched before (a surface's box holding the whole scan): its refined starts again

    def run(roi: tuple[float, ...] | None) -> MatchResult | None:
        inside = P if roi is None else P[np.all((P >= roi[0::2]) & (P <= roi[1::2]), axis=1)]
        if len(inside) < cfg.min_cluster_points:
            return None
        return find_model(P, V, faces, cfg.model_copy(update={"roi_m": roi}), np.random.default_rng(rng_seed), origin,
                          memo)

    # 2. Every surface's neighbourhood (and the whole scan): a candidate pose each ...
    coarse = [(roi, r) for roi in [None, *support_regions(P, extent, cfg)] if (r := run(roi)) is not None]
    # ... then a close look at each plausible candidate: a ROI of the part's own size around it,
    # where its support surface is the plane and its neighbours are cut away.
    places = []  # (score, centre) of every region's winner and verified finalists
    for _, r in coarse:
        places.append((_score(r), r.support, spatial.apply(r.T_scene_model, centre[None])[0]))
        places += [(f["support"] + f["overlap"] - f["free_space"], f["support"],
                    spatial.apply(np.asarray(f["T_scene_model"]), centre[None])[0]) for f in r.candidates]
    centres: list[np.ndarray] = []
    results: list[tuple[tuple[float, ...] | None, MatchResult]] = []
    for _, support, c in sorted(places, key=lambda x: -x[0]):
        if support < cfg.zoom_min_support or any(np.linalg.norm(c - q) < 0.5 * extent for q in centres):
            continue  # implausible, or a place already looked at (a close look spans +-zoom x extent)
        if len(centres) == cfg.max_close_looks:
            break
        centres.append(c)
        roi = tuple(np.column_stack([c - cfg.zoom * extent, c + cfg.zoom * extent]).ravel().tolist())
        z = run(roi)
        if z is not None:
            results.append((roi, z))
    # The coarse results that passed count too (a close look can cut a large part's edge away).
    results += [(roi, r) for roi, r in coarse if r.found or r.ambiguous]
    if not results:
        results = sorted(coarse, key=lambda x: -_score(x[1]))[:1]
    if not results:
        return find_model(P, V, faces, cfg, np.random.default_rng(rng_seed), origin)
    # 3. One passing pose per place (centres half the part's extent apart are one place; rival
    #    poses at one place are the runner-up's business).
    found: list[tuple[tuple[float, ...] | None, MatchResult]] = []
    where = lambda r: spatial.apply(r.T_scene_model, centre[None])[0]  # noqa: E731
    for roi, r in sorted((x for x in results if x[1].found or x[1].ambiguous), key=lambda x: -_score(x[1])):
        if all(np.linalg.norm(where(r) - where(f)) > 0.5 * extent for _, f in found):
            found.append((roi, r))
    ranked = sorted(results, key=lambda x: (-x[1].found, -_score(x[1])))
    roi, best = (found or ranked)[0]
    # The runner-up over every region: the best result at a clearly different pose.
    for _, r in ranked:
        dt, dr = pose_difference(best.T_scene_model, r.T_scene_model, centre)
        if (dt > cfg.distinct_m or dr > cfg.distinct_deg) and r.support > 0:
            if best.runner_up is None or _score(r) > _score(best) - best.runner_up["score_margin"]:
                best.runner_up = {"support": r.support, "overlap": r.overlap, "free_space": r.free_space,
                                  "score_margin": _score(best) - _score(r), "distance_mm": dt * 1e3, "angle_deg": dr}
            break
    best.scene = best.scene | {"search": "whole scan" if roi is None else "around a support-surface candidate",
                               "region_m": None if roi is None else [round(v, 4) for v in roi],
                               "regions_tried": len(coarse), "candidates_examined": len(results),
                               "candidates_found": len(found)}
    if best.found or best.ambiguous:
        best.ambiguous = is_ambiguous(best.runner_up, cfg)
        best.found = not best.ambiguous
        best.verdict = ambiguity_verdict(best.runner_up, cfg) if best.ambiguous else "found"
    if len(found) > 1:
        places_mm = "; ".join(f"({', '.join(f'{v * 1e3:.0f}' for v in where(f))}) mm" for _, f in found)
        best.found = False
        best.verdict = (f"found twice: {len(found)} poses pass every check, centred at {places_mm}; the scan holds "
                        "the part more than once (or a look-alike) - give --roi to choose one")
    return best
