"""Square and rectangular holes from a triangle mesh (the prismatic counterpart of detect.py).

Method (part frame, metres):

1. The planar regions of the surface: trimesh's facets (adjacent coplanar faces), each with
   its normal, vertices and area.
2. Wall pairs: two facets of opposite normals that face each other (each normal points
   towards the other plane: material outside, a void between) — a slot's two sides. The outer
   faces of a block point away from each other and are no pair.
3. Rectangles: two wall pairs at right angles whose walls meet at the corners (each pair's
   walls span the whole gap of the other pair, within ``tol``) and overlap along the axis
   (their common normal, n₁ × n₂).
4. The entry: of the two ends of the walls along the axis, the open one (no material just
   beyond it on the axis) facing ``approach``; through when the other end is open too. Centre on
   the axis at the entry, depth between the ends, ``x_axis`` along the longer side (w ≥ h).
"""

from __future__ import annotations

import numpy as np
import trimesh

from peghole.cad.workpiece import Hole


def _facets(mesh: trimesh.Trimesh) -> list[dict]:
    """Step 1: {normal (3,), verts (k, 3), area} of each planar region."""
    out = []
    for idx, n, area in zip(mesh.facets, mesh.facets_normal, mesh.facets_area):
        out.append({"n": np.asarray(n, float), "v": mesh.vertices[np.unique(mesh.faces[idx])], "area": float(area)})
    return out


def _wall_pairs(facets: list[dict], min_w: float, max_w: float) -> list[tuple[int, int, float]]:
    """Step 2: (i, j, gap) of facets facing each other across a void of width ``gap``."""
    pairs = []
    for i in range(len(facets)):
        for j in range(i + 1, len(facets)):
            a, b = facets[i], facets[j]
            if a["n"] @ b["n"] > -1 + 1e-6:
                continue
            gap = float((b["v"][0] - a["v"][0]) @ a["n"])  # a's normal points across to b: the void
            if min_w <= gap <= max_w:
                pairs.append((i, j, gap))
    return pairs


def _span(v: np.ndarray, d: np.ndarray) -> tuple[float, float]:
    t = v @ d
    return float(t.min()), float(t.max())


def detect_prismatic_holes(mesh: trimesh.Trimesh, approach=(0.0, 0.0, 1.0), min_width: float = 0.002,
                           max_width: float = 0.05, tol: float = 1e-5) -> list[tuple]:
    """Square/rect holes of a mesh: a list of (centre (3,), axis (3,), (w, h), depth, through,
    x_axis (3,)) in the part frame, metres (``detect.detect_holes`` names them with the round ones)."""
    return [h for h, _ in prismatic_holes_of(mesh, _facets(mesh), approach, min_width, max_width, tol)]


def prismatic_holes_of(mesh: trimesh.Trimesh, facets: list[dict], approach=(0.0, 0.0, 1.0),
                       min_width: float = 0.002, max_width: float = 0.05,
                       tol: float = 1e-5) -> list[tuple[tuple, tuple[int, ...]]]:
    """Steps 2-4 over given planar regions ``facets`` ({n: outward normal, v: (k, 3) points, area},
    metres; a mesh's own facets, or a B-rep's planar faces as cad/step.py gives them): a list of
    (hole tuple as :func:`detect_prismatic_holes`, the indices of its four walls in ``facets``).
    ``mesh`` (watertight) decides which ends are open."""
    approach = np.asarray(approach, float) / np.linalg.norm(approach)
    pairs = _wall_pairs(facets, min_width, max_width)
    found = []
    for k in range(len(pairs)):
        for m in range(k + 1, len(pairs)):
            (i1, j1, w1), (i2, j2, w2) = pairs[k], pairs[m]
            n1, n2 = facets[i1]["n"], facets[i2]["n"]
            if abs(n1 @ n2) > 1e-6:
                continue
            axis = np.cross(n1, n2)
            axis /= np.linalg.norm(axis)
            walls = [facets[x]["v"] for x in (i1, j1, i2, j2)]
            # step 3: each pair spans the other's gap (the walls meet at the corners)
            o1, o2 = float(walls[0][0] @ n1), float(walls[2][0] @ n2)
            if not all(_covers(_span(v, n2), o2, o2 + w2, tol) for v in walls[:2]):
                continue
            if not all(_covers(_span(v, n1), o1, o1 + w1, tol) for v in walls[2:]):
                continue
            lo = max(_span(v, axis)[0] for v in walls)
            hi = min(_span(v, axis)[1] for v in walls)
            if hi - lo <= tol:
                continue
            mid = (o1 + 0.5 * w1) * n1 + (o2 + 0.5 * w2) * n2  # the axis line's offset (part frame)
            hole = _entry(mesh, mid, axis, lo, hi, approach)
            if hole is None:
                continue
            centre, a, depth, through = hole
            (w, x), (h, _) = sorted([(w1, n1), (w2, n2)], key=lambda p: -p[0])
            found.append(((centre, a, (w, h), depth, through, x - (x @ a) * a), (i1, j1, i2, j2)))
    return found


def _covers(span: tuple[float, float], lo: float, hi: float, tol: float) -> bool:
    return span[0] <= lo + tol and span[1] >= hi - tol


def _entry(mesh: trimesh.Trimesh, mid: np.ndarray, axis: np.ndarray, lo: float, hi: float,
           approach: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, bool] | None:
    """Step 4: (centre, axis out of the material, depth, through) or None when neither end is
    open (a closed cavity)."""
    ends = [(hi, axis), (lo, -axis)]
    base = mid - (mid @ axis) * axis
    eps = 1e-3
    is_open = [not bool(mesh.contains((base + t * axis + eps * d)[None])[0]) if mesh.is_watertight else True
               for t, d in ends]
    candidates = [e for e, o in zip(ends, is_open) if o]
    if not candidates:
        return None
    t, d = max(candidates, key=lambda e: float(e[1] @ approach))
    through = all(is_open)
    return base + t * axis, d.copy(), hi - lo, through


def as_holes(found: list[tuple], names: list[str]) -> list[Hole]:
    """The detections as square/rect ``Hole``s."""
    return [Hole.prismatic(name, c, a, size, depth, x_axis=x, through=through)
            for name, (c, a, size, depth, through, x) in zip(names, found)]
