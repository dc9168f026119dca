"""Next-best view between competing poses of one part (issue #16): where the prior-free search
leaves the part ambiguous (``Registration.ambiguous``, its competitors), one more view is planned
where the hypotheses differ most, and the hypotheses are judged by that view's depth.

Both steps compare *expected* depth images: the part's mesh ray cast at each hypothesis (with the
table plane under it, so a pixel where one hypothesis has material and the other shows the table
counts too) from a candidate camera pose. A pixel *disagrees* between two hypotheses when their
depths differ by more than ``k_sigma`` times the sensor's depth noise there (D435 model,
sigma_z = z^2 sigma_d / (f B), peghole.sensors.noise) and by more than ``floor_m`` (what the
believed camera pose and the poses' own error leave), and lies off the silhouette band of
both (where a pose a few millimetres off moves the outline: the hypotheses must differ in what
they show, not in how well they were fitted). Pure functions over numpy arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from peghole.sensors.camera import Intrinsics
from peghole.sensors.noise import DepthNoise
from peghole.sensors.render import RaycastScene


@dataclass(frozen=True)
class ViewChoice:
    """The chosen candidate: its ``index``, its ``score`` (disagreeing pixels of the pair of
    hypotheses it tells apart least) and that pair's share of the part's visible pixels."""

    index: int
    score: int
    share: float
    scores: list[int]  # every candidate's score


@dataclass(frozen=True)
class Verdict:
    """The hypotheses judged on one measured view: ``agreement[i]`` is the share of the
    disagreeing pixels (with a return, not occluded) whose measured depth lies within the
    tolerance of hypothesis i; ``winner`` is None when the evidence does not decide."""

    winner: int | None
    agreement: list[float]
    pixels: int
    reason: str
    on_other_objects: tuple[int, ...] = ()  # hypotheses whose surround is filled: a larger object's corner


def depth_sigma(z: np.ndarray, K: Intrinsics, noise: DepthNoise | None = None) -> np.ndarray:
    """The stereo depth noise at depth ``z`` (m): sigma_z = z^2 sigma_d / (f B) (Intel D400 model)."""
    n = DepthNoise() if noise is None else noise
    return z**2 * n.sigma_disparity_px / (K.fx * n.baseline_m)


def expected_depths(mesh: trimesh.Trimesh, T_base_parts: list[np.ndarray], T_base_cam: np.ndarray, K: Intrinsics,
                    table_z: float | None = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(depth (n, H, W), on_part (n, H, W)) of the part at each pose seen from ``T_base_cam``:
    the z-depth of the part or, with ``table_z``, the table plane beside it (inf: nothing), and
    where the ray meets the part."""
    depths, parts = [], []
    for T in T_base_parts:
        rs = RaycastScene()
        gid = rs.add(np.asarray(mesh.vertices), np.asarray(mesh.faces), T, "part")
        if table_z is not None:  # a 4 x 4 m slab whose top is the table
            slab = trimesh.creation.box((4.0, 4.0, 0.05))
            rs.add(slab.vertices, slab.faces, np.array([[1, 0, 0, T[0, 3]], [0, 1, 0, T[1, 3]],
                                                        [0, 0, 1, table_z - 0.025], [0, 0, 0, 1.0]]), "table")
        d, _, g = rs.render(T_base_cam, K)
        depths.append(d)
        parts.append(g == gid)
    return np.stack(depths), np.stack(parts)


#: half-width (pixels) of the silhouette band left out of the evidence
OUTLINE_PX = 2


def _outline(on_part: np.ndarray) -> np.ndarray:
    """The band of pixels along the part's silhouette (``OUTLINE_PX`` either side): where a pose
    a few millimetres off moves the outline, so they say little about which pose is right."""
    from scipy import ndimage

    return (ndimage.binary_dilation(on_part, iterations=OUTLINE_PX)
            & ~ndimage.binary_erosion(on_part, iterations=OUTLINE_PX))


def _telling(depths: np.ndarray, on_part: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """(n, n, H, W): pixels where hypotheses i and j disagree, off either's silhouette band."""
    n = len(depths)
    edge = [_outline(m) for m in on_part]
    out = np.zeros((n, n) + depths.shape[1:], bool)
    for i in range(n):
        for j in range(i + 1, n):
            out[i, j] = out[j, i] = _differ(depths[i], depths[j], tol) & ~edge[i] & ~edge[j]
    return out


def _differ(a: np.ndarray, b: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """Pixels whose two depths differ by more than ``tol`` (one finite and the other not counts)."""
    fa, fb = np.isfinite(a), np.isfinite(b)
    return np.where(fa & fb, np.abs(np.where(fa, a, 0.0) - np.where(fb, b, 0.0)) > tol, fa ^ fb)


def _tolerance(depths: np.ndarray, K: Intrinsics, k_sigma: float, floor_m: float, noise: DepthNoise | None) -> np.ndarray:
    z = np.min(np.where(np.isfinite(depths), depths, np.inf), axis=0)  # the nearest surface of any hypothesis
    z = np.where(np.isfinite(z), z, 0.0)
    return np.maximum(k_sigma * depth_sigma(z, K, noise), floor_m)


def disagreement(depths: np.ndarray, on_part: np.ndarray, K: Intrinsics, k_sigma: float = 3.0, floor_m: float = 0.003,
                 noise: DepthNoise | None = None) -> tuple[int, float]:
    """(pixels, share) of the pair of hypotheses that differ least in this view: the pixels
    where the part is seen under either of the pair and their depths disagree (away from depth
    edges), and that count over the part's visible pixels under either."""
    tol = _tolerance(depths, K, k_sigma, floor_m, noise)
    telling = _telling(depths, on_part, tol)
    worst = (np.iinfo(np.int64).max, 0.0)
    n = len(depths)
    for i in range(n):
        for j in range(i + 1, n):
            seen = on_part[i] | on_part[j]
            d = int((telling[i, j] & seen).sum())
            if d < worst[0]:
                worst = (d, d / max(int(seen.sum()), 1))
    return worst if n > 1 else (0, 0.0)


def choose_view(T_base_parts: list[np.ndarray], mesh: trimesh.Trimesh, T_base_cams: list[np.ndarray], K: Intrinsics,
                table_z: float | None = 0.0, k_sigma: float = 3.0, floor_m: float = 0.003,
                noise: DepthNoise | None = None) -> ViewChoice:
    """The candidate camera pose (``T_base_cams``, already reachable) where the competing poses
    ``T_base_parts`` of ``mesh`` differ most: the largest count of disagreeing pixels of the pair
    it separates least (every pair must be told apart), over the part's visible area."""
    if len(T_base_parts) < 2 or not T_base_cams:
        raise ValueError(f"choose_view needs two or more hypotheses and a candidate view "
                         f"(got {len(T_base_parts)} and {len(T_base_cams)})")
    scores, shares = [], []
    for T_cam in T_base_cams:
        s, f = disagreement(*expected_depths(mesh, T_base_parts, T_cam, K, table_z), K, k_sigma, floor_m, noise)
        scores.append(s)
        shares.append(f)
    k = int(np.argmax(scores))
    return ViewChoice(k, int(scores[k]), float(shares[k]), [int(s) for s in scores])


#: the band beside a hypothesis's silhouette (beyond its outline band) where the table it predicts
#: is checked for other material (m, in the world: about 10-15 px at the scan's distance)
SURROUND_M = 0.01
#: a hypothesis with more than this share of its surround filled sits on a larger object: another
#: object's look-alike (a box the part's model fits a corner of), not the part lying clear
#: (measured on zoo:insert:0's scans, benchmark seeds 1001-1032: look-alikes 0.20-0.73, the part 0.00)
CROWDED = 0.15
#: ... dropped only when another hypothesis's surround is at most this (the part lies clear)
CLEAR = 0.05


def _surround(D: np.ndarray, depth: np.ndarray, on_part: np.ndarray, K: Intrinsics, tol: np.ndarray) -> tuple[int, int]:
    """(pixels, filled) of one hypothesis's surround in one view: the band ``SURROUND_M`` wide
    beside its silhouette (outside its outline band) where it predicts the table, with a return;
    ``filled``: those where the measured depth ``D`` is nearer than that table by more than the
    tolerance (material beside the part where the hypothesis has none)."""
    from scipy import ndimage

    if not on_part.any():
        return 0, 0
    ys, xs = np.nonzero(on_part)
    w = max(OUTLINE_PX + 2, int(round(SURROUND_M * K.fx / float(np.median(depth[on_part])))))
    y0, y1 = max(ys.min() - w - 1, 0), min(ys.max() + w + 2, on_part.shape[0])  # the part's box, grown
    x0, x1 = max(xs.min() - w - 1, 0), min(xs.max() + w + 2, on_part.shape[1])
    m = on_part[y0:y1, x0:x1]
    ring = ndimage.binary_dilation(m, iterations=w) & ~ndimage.binary_dilation(m, iterations=OUTLINE_PX + 1)
    d, Dm, t = depth[y0:y1, x0:x1], D[y0:y1, x0:x1], tol[y0:y1, x0:x1]
    ring &= np.isfinite(d) & np.isfinite(Dm)
    return int(ring.sum()), int((ring & (Dm < d - t)).sum())


def _evidence(measured: np.ndarray, T_base_parts: list[np.ndarray], mesh: trimesh.Trimesh, T_base_cam: np.ndarray,
              K: Intrinsics, table_z: float | None, k_sigma: float, floor_m: float,
              noise: DepthNoise | None) -> tuple[int, np.ndarray, np.ndarray]:
    """(telling pixels, (n,) how many of them agree with each hypothesis, (n, 2) each
    hypothesis's surround pixels and how many are filled) of one measured view: pixels where any
    two hypotheses disagree, with a return, not nearer than every hypothesis by more than the
    tolerance (something else in front: a distractor)."""
    depths, on_part = expected_depths(mesh, T_base_parts, T_base_cam, K, table_z)
    tol = _tolerance(depths, K, k_sigma, floor_m, noise)
    D = np.where(np.isfinite(measured) & (measured > 0), measured, np.nan)
    differ = _telling(depths, on_part, tol).any(axis=(0, 1))
    nearest = np.min(np.where(np.isfinite(depths), depths, np.inf), axis=0)
    occluded = np.isfinite(nearest) & (D < nearest - tol)
    m = differ & np.isfinite(D) & ~occluded
    agree = np.array([int((np.abs(D[m] - np.where(np.isfinite(d[m]), d[m], np.inf)) <= tol[m]).sum()) for d in depths])
    surround = np.array([_surround(D, d, p, K, tol) for d, p in zip(depths, on_part)]) if table_z is not None \
        else np.zeros((len(depths), 2), int)
    return int(m.sum()), agree, surround


def judge(measured: np.ndarray, T_base_parts: list[np.ndarray], mesh: trimesh.Trimesh, T_base_cam: np.ndarray,
          K: Intrinsics, table_z: float | None = 0.0, k_sigma: float = 3.0, floor_m: float = 0.003,
          min_pixels: int = 30, min_lead: float = 0.25, noise: DepthNoise | None = None) -> Verdict:
    """Which hypothesis the measured depth image (``measured``: z-depth, 0 or nan = no return)
    from ``T_base_cam`` supports. Counted: pixels where any two hypotheses disagree, with a return,
    not nearer than every hypothesis by more than the tolerance (something else in front: a
    distractor). The winner needs at least ``min_pixels`` such pixels and an agreement
    ``min_lead`` above every other hypothesis's; else no winner (still ambiguous). Before that, a
    hypothesis whose surround (the table it predicts within ``SURROUND_M`` of its silhouette) is
    more than ``CROWDED`` filled with other material, where another's is at most ``CLEAR``, is
    out: the part's model fitted to a corner of a larger object; when every hypothesis is crowded,
    none wins (the part is not among them)."""
    return judge_views([measured], T_base_parts, mesh, [T_base_cam], K, table_z, k_sigma, floor_m, min_pixels,
                       min_lead, noise, "the new view")


def _pooled(measured: list[np.ndarray], T_base_parts: list[np.ndarray], mesh: trimesh.Trimesh,
            T_base_cams: list[np.ndarray], K, table_z: float | None, k_sigma: float, floor_m: float,
            noise: DepthNoise | None) -> tuple[int, np.ndarray, np.ndarray]:
    """``_evidence`` summed over the views (``K``: one ``Intrinsics`` or one per view)."""
    n = len(T_base_parts)
    Ks = K if isinstance(K, (list, tuple)) else [K] * len(measured)
    pixels, counts, surround = 0, np.zeros(n, int), np.zeros((n, 2), int)
    for D, T_cam, K_i in zip(measured, T_base_cams, Ks):
        p, c, r = _evidence(D, T_base_parts, mesh, T_cam, K_i, table_z, k_sigma, floor_m, noise)
        pixels, counts, surround = pixels + p, counts + c, surround + r
    return pixels, counts, surround


def surround_filled(measured: list[np.ndarray], T_base_parts: list[np.ndarray], mesh: trimesh.Trimesh,
                    T_base_cams: list[np.ndarray], K, table_z: float, k_sigma: float = 3.0, floor_m: float = 0.003,
                    min_pixels: int = 30, noise: DepthNoise | None = None) -> np.ndarray:
    """(n,) the share of each pose's surround (the table it predicts within ``SURROUND_M`` of its
    silhouette) that the measured views show filled with other material; nan where fewer than
    ``min_pixels`` of it are seen. The part lying clear: ~0; its model on a larger object: more
    than ``CROWDED``."""
    _, _, surround = _pooled(measured, T_base_parts, mesh, T_base_cams, K, table_z, k_sigma, floor_m, noise)
    return np.where(surround[:, 0] >= min_pixels, surround[:, 1] / np.maximum(surround[:, 0], 1), np.nan)


def judge_views(measured: list[np.ndarray], T_base_parts: list[np.ndarray], mesh: trimesh.Trimesh,
                T_base_cams: list[np.ndarray], K: Intrinsics | list[Intrinsics], table_z: float | None = 0.0,
                k_sigma: float = 3.0, floor_m: float = 0.003, min_pixels: int = 30, min_lead: float = 0.25,
                noise: DepthNoise | None = None, what: str = "the views") -> Verdict:
    """``judge`` over several measured views (``measured[i]`` from ``T_base_cams[i]`` with
    intrinsics ``K[i]``, or one ``K`` for all), their telling pixels pooled: the scan's own views,
    before an extra one is taken."""
    n = len(T_base_parts)
    pixels, counts, surround = _pooled(measured, T_base_parts, mesh, T_base_cams, K, table_z, k_sigma, floor_m, noise)
    # a hypothesis whose table is filled with other material, where another lies clear, is a
    # look-alike on another object: out of the competition
    filled = surround[:, 1] / np.maximum(surround[:, 0], 1)
    seen = surround[:, 0] >= min_pixels
    crowded = seen & (filled > CROWDED)
    out = crowded if (crowded.any() and np.any(seen & (filled <= CLEAR))) else np.zeros(n, bool)
    note = "" if not out.any() else (f"; surround filled {', '.join(f'{f:.2f}' for f in filled)}: "
                                     f"{', '.join(str(i) for i in np.nonzero(out)[0])} on another object")
    if seen.all() and crowded.all():  # no hypothesis lies clear: the part is not among them
        return Verdict(None, [0.0] * n, pixels, f"every hypothesis sits on a larger object (surround filled "
                                                f"{', '.join(f'{f:.2f}' for f in filled)}): the part is not among them",
                       tuple(range(n)))
    if out.any() and (~out).sum() == 1:
        w = int(np.nonzero(~out)[0][0])
        agree = [float(c / pixels) if pixels else 0.0 for c in counts]
        return Verdict(w, agree, pixels, f"the only hypothesis with the table clear around it{note}",
                       tuple(int(i) for i in np.nonzero(out)[0]))
    if pixels == 0:
        return Verdict(None, [0.0] * n, 0, f"no pixel of {what} tells the hypotheses apart{note}")
    agree = [0.0 if out[i] else float(counts[i] / pixels) for i in range(n)]
    order = np.argsort(agree)[::-1]
    lead = agree[order[0]] - (agree[order[1]] if n > 1 else 0.0)
    if pixels < min_pixels:
        return Verdict(None, agree, pixels, f"only {pixels} telling pixels (need {min_pixels}){note}")
    if lead < min_lead:
        return Verdict(None, agree, pixels,
                       f"agreement {agree[order[0]]:.2f} leads by {lead:.2f} (need {min_lead}){note}")
    return Verdict(int(order[0]), agree, pixels,
                   f"agreement {agree[order[0]]:.2f}, lead {lead:.2f} on {pixels} pixels{note}")


def distinct_poses(T_base_parts: list[np.ndarray], workpiece, limit: int, distinct_m: float) -> list[int]:
    """Indices of the poses in order, at most ``limit``, each moving a hole (or, without holes, a
    bounding-box corner) more than ``distinct_m`` from every one kept before it (two competitors
    that are the same half turn are one hypothesis)."""
    from peghole import spatial
    from peghole.perception.localize_anywhere import _landmarks

    L = _landmarks(workpiece)
    kept: list[int] = []
    for i, T in enumerate(T_base_parts):
        if len(kept) < limit and all(np.max(np.linalg.norm(spatial.apply(T, L) - spatial.apply(T_base_parts[k], L),
                                                           axis=1)) > distinct_m for k in kept):
            kept.append(i)
    return kept


def refit(T_base_parts: list[np.ndarray], points_base: np.ndarray, mesh: trimesh.Trimesh,
          max_corr_m: tuple[float, ...] = (0.004, 0.002), iterations: int = 30, n_model: int = 30000) -> list[np.ndarray]:
    """Each hypothesis refitted to ``points_base`` (the scan and the new view, base frame): Open3D
    point-to-plane ICP (Tukey) against the whole surface of ``mesh`` (end faces included, which
    the scan's visible-side model leaves out), so the hypotheses compared are each as well placed
    as the data allow and differ in what they show."""
    import open3d as o3d

    from peghole import spatial
    from peghole.perception.registration import icp_point_to_plane_o3d

    P, idx = trimesh.sample.sample_surface_even(mesh, n_model, seed=0)
    model = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(P, float)))
    model.normals = o3d.utility.Vector3dVector(np.asarray(mesh.face_normals[idx], float))
    scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points_base, float)))
    return [spatial.invert(np.asarray(icp_point_to_plane_o3d(scene, model, spatial.invert(T), max_corr_m,
                                                             iterations).transformation)) for T in T_base_parts]


def view_distance(extent_m: float, camera, scan_distance_m: float) -> float:
    """Camera to part centre for the extra view: the part's largest side ``extent_m`` across the
    vertical field of view of ``camera`` (a ``CameraConfig``; close: the telling feature gets
    pixels), but its near end 5 cm beyond the sensor's near range (a D435 returns nothing closer
    than 0.2 m), and no farther than the scan."""
    vfov_half = np.arctan(np.tan(np.radians(0.5 * camera.hfov_deg)) * camera.height / camera.width)
    near = (camera.depth_noise().min_range_m if camera.tof is None else 0.2) + 0.5 * extent_m + 0.05
    return float(min(max(extent_m / np.tan(vfov_half), near), max(scan_distance_m, near)))


def view_terms(nb, camera, workpiece, scan_distance_m: float) -> tuple[float, DepthNoise | None]:
    """(camera to part centre, depth noise model) of the extra view for ``camera`` (a
    ``CameraConfig``): ``nb.distance_m`` or ``view_distance``; the D435 model, None for a ToF."""
    distance = nb.distance_m or view_distance(float(np.max(workpiece.mesh.extents)), camera, scan_distance_m)
    return distance, (camera.depth_noise() if camera.tof is None else None)


def view_points(view, centre: np.ndarray, workpiece, table_z: float) -> np.ndarray:
    """The new view's points (base frame) within the part's bounding sphere (+1 cm) around
    ``centre`` and 3 mm above the table."""
    from peghole import spatial
    from peghole.sensors.camera import points_from_depth

    P = spatial.apply(view.T_base_cam, points_from_depth(view.depth, view.K)[0])
    r = 0.5 * float(np.linalg.norm(workpiece.mesh.extents)) + 0.01
    return P[(np.linalg.norm(P - centre, axis=1) < r) & (P[:, 2] > table_z + 0.003)]


def look_again(loc, workpiece, nb, K: Intrinsics, table_z: float, distance_m: float, distinct_m: float, pc,
               reach, take, noise: DepthNoise | None = None, say=lambda s: None,
               elsewhere=None) -> tuple[object, dict]:
    """(localization, record) of one more view for an ambiguous ``loc`` (issue #16): every
    competitor refitted like the winner, the view among the candidates ``reach`` keeps where
    they differ most taken by ``take``, the hypotheses judged on it. ``nb``: the
    ``NextBestViewConfig``; ``reach(T_base_cams) -> [(T_base_cam, token)]``: the candidates the
    camera can take (the arm's IK in the cycle, every one for a free camera); ``take(T_base_cam,
    token) -> View | str``: the view, or why it could not be taken. The localization is decided
    (``pipeline.settle_pose``) when the evidence picks one hypothesis, else returned as it was;
    the record's ``outcome`` says which. ``elsewhere(loc) -> loc | None``: when the new view says
    every hypothesis sits on a larger object, the search again without those objects
    (``pipeline.look_elsewhere``); its result, if ambiguous, gets one more view in turn."""
    from peghole import spatial
    from peghole.perception.pipeline import settle_pose
    from peghole.perception.scan_plan import candidate_views

    def kept(T_list: list[np.ndarray]) -> list[np.ndarray]:
        return [np.asarray(T_list[i], float) for i in distinct_poses(T_list, workpiece, nb.max_hypotheses, distinct_m)]

    def settled(T: np.ndarray, by: str) -> object:
        return settle_pose(loc, workpiece, T, pc, f"{loc.registration.method}+{by}", refine=False)

    # every competitor refitted like the winner (the whole surface on the scan), so they differ in
    # what they show, not in how well they were fitted; those that converge onto one are one
    scan = np.asarray(loc.reconstruction.cloud.points)
    raw = [loc.T_base_part] + [np.asarray(c["T_base_part"], float) for c in loc.registration.competitors]
    hyps = kept(refit(raw[: 2 * nb.max_hypotheses], scan, workpiece.mesh))
    margin = loc.registration.margin
    record = {"hypotheses": len(hyps), "competitors": len(loc.registration.competitors),
              "margin": round(float(margin), 4) if margin is not None and np.isfinite(margin) else None}
    rec = loc.reconstruction
    if len(hyps) > 1 and loc.views:  # hypotheses on a larger object (the scan's views) are out where one lies clear
        filled = surround_filled([w.depth for w in loc.views], hyps, workpiece.mesh, loc.T_base_cam_views,
                                 [w.K for w in loc.views], table_z if rec.table_z is None else rec.table_z,
                                 nb.k_sigma, nb.floor_m, nb.min_pixels, noise)
        crowded = filled > CROWDED
        if np.any(filled <= CLEAR) and crowded.any():
            record["surround_filled"] = [round(float(f), 3) for f in filled]
            hyps = [T for T, out in zip(hyps, crowded) if not out]
    record["T_base_part"] = [np.round(T, 6).tolist() for T in hyps]
    c_part = workpiece.mesh.bounds.mean(0)  # the rings are centred between the hypotheses' part centres
    centre = np.mean([spatial.apply(T, c_part[None])[0] for T in hyps], axis=0)
    if len(hyps) == 1:  # no view needed: the refit takes every competitor onto the winner, or the surround
        by, how = (("surround", "the others sit on a larger object") if "surround_filled" in record else
                   ("refit", "the competing poses converge onto the first when refitted"))
        return settled(hyps[0], by), record | {"winner": 0, "outcome": f"decided: {how}"}
    cands = candidate_views(centre, distance_m, nb.elevations_deg, nb.n_azimuth)
    reachable = reach(cands)
    record["candidates"], record["reachable"] = len(cands), len(reachable)
    if not reachable:
        return loc, record | {"outcome": "undecided: no candidate view is reachable"}
    choice = choose_view(hyps, workpiece.mesh, [T for T, _ in reachable], K, table_z, nb.k_sigma, nb.floor_m, noise)
    T_cam, token = reachable[choice.index]
    record |= {"T_base_cam": np.round(T_cam, 6).tolist(), "disagreement_px": choice.score,
               "disagreement_share": round(choice.share, 4)}
    if choice.score < nb.min_pixels:
        return loc, record | {"outcome": f"undecided: the best reachable view tells the poses apart on only "
                                         f"{choice.score} pixels (need {nb.min_pixels})"}
    say("next-best view")
    view = take(T_cam, token)
    if isinstance(view, str):  # no evidence, nothing decided
        return loc, record | {"outcome": f"undecided: {view}"}
    # every hypothesis refitted to the scan and the new view (the whole surface), then judged
    hyps = kept(refit(hyps, np.vstack([scan, view_points(view, centre, workpiece, table_z)]), workpiece.mesh))
    record["T_base_part"] = [np.round(T, 6).tolist() for T in hyps]
    if len(hyps) == 1:  # with the new view's points the rivals converge onto one pose
        return settled(hyps[0], "next_best_view"), record | {
            "winner": 0, "outcome": "decided: refitted with the new view, the poses converge onto one"}
    verdict = judge(view.depth, hyps, workpiece.mesh, view.T_base_cam, K, table_z, nb.k_sigma, nb.floor_m,
                    nb.min_pixels, nb.min_lead, noise)
    record |= {"agreement": [round(a, 4) for a in verdict.agreement], "telling_px": verdict.pixels}
    if verdict.winner is None and elsewhere is not None and len(verdict.on_other_objects) == len(hyps):
        say("look elsewhere")
        other = elsewhere(loc)  # every pose on a larger object: the part lies elsewhere, or not at all
        if other is not None and not other.registration.ambiguous:
            return other, record | {"outcome": f"decided: looked elsewhere ({verdict.reason}; "
                                               f"found {other.registration.method})"}
        if other is not None:
            other, again = look_again(other, workpiece, nb, K, table_z, distance_m, distinct_m, pc, reach, take,
                                      noise, say)
            return other, record | {"elsewhere": again, "outcome": f"{again['outcome'].split(':')[0]}: looked "
                                                                    f"elsewhere, then {again['outcome']}"}
    if verdict.winner is None:
        return loc, record | {"outcome": f"undecided: {verdict.reason}"}
    kept_pose = "the first pose kept" if verdict.winner == 0 else f"competitor {verdict.winner} chosen"
    return settled(hyps[verdict.winner], "next_best_view"), record | {
        "winner": verdict.winner, "outcome": f"decided: {kept_pose} ({verdict.reason})"}
