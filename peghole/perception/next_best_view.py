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


def _evidence(measured: np.ndarray, T_base_parts: list[np.ndarray], mesh: trimesh.Trimesh, T_base_cam: np.ndarray,
              K: Intrinsics, table_z: float | None, k_sigma: float, floor_m: float,
              noise: DepthNoise | None) -> tuple[int, np.ndarray]:
    """(telling pixels, (n,) how many of them agree with each hypothesis) of one measured view:
    pixels where any two hypotheses disagree, with a return, not nearer than every hypothesis by
    more than the tolerance (something else in front: a distractor)."""
    depths, on_part = expected_depths(mesh, T_base_parts, T_base_cam, K, table_z)
    tol = _tolerance(depths, K, k_sigma, floor_m, noise)
    D = np.where(np.isfinite(measured) & (measured > 0), measured, np.nan)
    differ = _telling(depths, on_part, tol).any(axis=(0, 1))
    nearest = np.min(np.where(np.isfinite(depths), depths, np.inf), axis=0)
    occluded = np.isfinite(nearest) & (D < nearest - tol)
    m = differ & np.isfinite(D) & ~occluded
    agree = np.array([int((np.abs(D[m] - np.where(np.isfinite(d[m]), d[m], np.inf)) <= tol[m]).sum()) for d in depths])
    return int(m.sum()), agree


def judge(measured: np.ndarray, T_base_parts: list[np.ndarray], mesh: trimesh.Trimesh, T_base_cam: np.ndarray,
          K: Intrinsics, table_z: float | None = 0.0, k_sigma: float = 3.0, floor_m: float = 0.003,
          min_pixels: int = 30, min_lead: float = 0.25, noise: DepthNoise | None = None) -> Verdict:
    """Which hypothesis the measured depth image (``measured``: z-depth, 0 or nan = no return)
    from ``T_base_cam`` supports. Counted: pixels where any two hypotheses disagree, with a return,
    not nearer than every hypothesis by more than the tolerance (something else in front: a
    distractor). The winner needs at least ``min_pixels`` such pixels and an agreement
    ``min_lead`` above every other hypothesis's; else no winner (still ambiguous)."""
    return judge_views([measured], T_base_parts, mesh, [T_base_cam], K, table_z, k_sigma, floor_m, min_pixels,
                       min_lead, noise, "the new view")


def judge_views(measured: list[np.ndarray], T_base_parts: list[np.ndarray], mesh: trimesh.Trimesh,
                T_base_cams: list[np.ndarray], K: Intrinsics | list[Intrinsics], table_z: float | None = 0.0,
                k_sigma: float = 3.0, floor_m: float = 0.003, min_pixels: int = 30, min_lead: float = 0.25,
                noise: DepthNoise | None = None, what: str = "the views") -> Verdict:
    """``judge`` over several measured views (``measured[i]`` from ``T_base_cams[i]`` with
    intrinsics ``K[i]``, or one ``K`` for all), their telling pixels pooled: the scan's own views,
    before an extra one is taken."""
    n = len(T_base_parts)
    Ks = K if isinstance(K, (list, tuple)) else [K] * len(measured)
    pixels, counts = 0, np.zeros(n, int)
    for D, T_cam, K_i in zip(measured, T_base_cams, Ks):
        p, c = _evidence(D, T_base_parts, mesh, T_cam, K_i, table_z, k_sigma, floor_m, noise)
        pixels, counts = pixels + p, counts + c
    if pixels == 0:
        return Verdict(None, [0.0] * n, 0, f"no pixel of {what} tells the hypotheses apart")
    agree = [float(c / pixels) for c in counts]
    order = np.argsort(agree)[::-1]
    lead = agree[order[0]] - (agree[order[1]] if n > 1 else 0.0)
    if pixels < min_pixels:
        return Verdict(None, agree, pixels, f"only {pixels} telling pixels (need {min_pixels})")
    if lead < min_lead:
        return Verdict(None, agree, pixels, f"agreement {agree[order[0]]:.2f} leads by {lead:.2f} (need {min_lead})")
    return Verdict(int(order[0]), agree, pixels, f"agreement {agree[order[0]]:.2f}, lead {lead:.2f} on {pixels} pixels")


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
