"""Bounded memory and sanity checks for recorded scans (issues #19, #24).

A user's scan can hold anything: NaN rows, a few stray points metres away, coordinates of 1e12,
millimetres read as metres, millions of points. Every step after loading allocates in
proportion to the point count (KD-trees, the plane RANSAC's 64-plane chunks) or to the scan's
bounding box over a cell size (the distance field of scene_match). So, on load and before
matching:

1. ``sanitize_points``  - drop non-finite rows (a warning above ``nan_warn_share``) and points
   farther than ``max_abs_coordinate_m`` from the origin (no workcell is a kilometre wide);
2. ``drop_stray_points`` - points far outside the bulk of the scan (beyond the box of its
   ``stray_quantile`` .. 1 - ``stray_quantile`` quantiles by a margin) are dropped with a warning;
3. ``cap_points``       - a voxel grid just coarse enough to keep at most ``max_points`` (a
   warning names the numbers);
4. ``check_against_part`` - the scan's size against the part's (units hints);
5. ``check_grid_budget`` - called right before a voxel grid is allocated: refuses, with the
   figures, a grid over ``max_grid_cells``.

Warnings are ``ScanWarning`` (Python ``warnings``), which the CLI prints as one line each;
refusals are ``ScanCheckError`` (a ``SensorError``: exit 2 on the command line).
"""

from __future__ import annotations

import os
import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.errors import SensorError

BYTES_PER_GRID_CELL = 50  # scipy's distance_transform_edt peak (feature transform + distances), measured
MAX_GRID_CELLS = 40_000_000  # ~2 GB at the peak: keeps any command under 4 GB


class ScanWarning(UserWarning):
    """A scan was usable after a repair (named in the message): NaN rows, stray points, a cap."""


class ScanCheckError(SensorError):
    """A scan cannot be used as given (units, size, budget); the message says what to change."""


class ScanBudget(BaseModel):
    """Memory budgets and sanity bounds applied to a recorded scan (metres)."""

    model_config = ConfigDict(extra="forbid")

    max_points: int = Field(600_000, ge=1000, description="more points are voxel-downsampled to this (a warning)")
    max_abs_coordinate_m: float = Field(1.0e4, gt=0, description="points farther from the origin are not data")
    nan_warn_share: float = Field(0.05, ge=0, le=1, description="warn when more than this share is NaN/inf")
    stray_quantile: float = Field(0.001, ge=0, lt=0.5, description="the scan's bulk: inside these quantiles per axis")
    stray_margin: float = Field(0.5, ge=0, description="points beyond the bulk's box by more than this x its "
                                                       "diagonal (and 2 part sizes) are stray")
    max_grid_cells: int = Field(MAX_GRID_CELLS, ge=1000, description="largest voxel grid (distance field) allowed")
    max_part_ratio: float = Field(200.0, gt=1, description="a scan more than this x the part's size is refused")
    min_part_ratio: float = Field(0.25, gt=0, lt=1, description="a scan less than this x the part's size is refused")


def warn(message: str) -> None:
    warnings.warn(message, ScanWarning, stacklevel=3)


def _extent(P: np.ndarray) -> np.ndarray:
    return P.max(0) - P.min(0) if len(P) else np.zeros(3)


def sanitize_points(points: np.ndarray, source: str, budget: ScanBudget = ScanBudget()) -> np.ndarray:
    """(N, 3) metres -> the finite points within ``max_abs_coordinate_m`` of the origin (float64).
    Warns about a large NaN share; refuses when nothing is left, saying what the values were."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(P)
    if n == 0:
        raise ScanCheckError(f"{source}: the scan has no points")
    finite = np.all(np.isfinite(P), axis=1)
    n_bad = n - int(finite.sum())
    if n_bad == n:
        raise ScanCheckError(f"{source}: every one of its {n} points is NaN or infinite")
    if n_bad > budget.nan_warn_share * n:
        warn(f"{source}: {n_bad} of {n} points ({n_bad / n:.0%}) are NaN or infinite and were dropped")
    P = P[finite]
    far = np.max(np.abs(P), axis=1) > budget.max_abs_coordinate_m
    if far.all():
        raise ScanCheckError(f"{source}: every point lies more than {budget.max_abs_coordinate_m:g} m from the origin "
                             f"(up to {np.max(np.abs(P)):.3g} m): not a scan in metres or millimetres; "
                             "check the file and --units")
    if far.sum() > 0.5 * len(P):
        raise ScanCheckError(f"{source}: {int(far.sum())} of {len(P)} points lie more than {budget.max_abs_coordinate_m:g} m "
                             f"from the origin (up to {np.max(np.abs(P)):.3g} m): not a scan in metres or millimetres; "
                             "check the file and --units")
    if far.any():
        warn(f"{source}: {int(far.sum())} points more than {budget.max_abs_coordinate_m:g} m from the origin "
             f"(up to {np.max(np.abs(P[far])):.3g} m) were dropped as invalid")
        P = P[~far]
    return P


def drop_stray_points(points: np.ndarray, source: str, part_extent_m: float = 0.0,
                      budget: ScanBudget = ScanBudget()) -> np.ndarray:
    """The points without the strays: those farther outside the box of the per-axis
    ``stray_quantile`` quantiles than ``stray_margin`` x the box's diagonal (and 2 part sizes).
    A few stray points would otherwise blow up the scan's bounding box (and every grid over it)."""
    P = np.asarray(points, dtype=np.float64)
    if len(P) < 100:
        return P
    q = budget.stray_quantile
    lo, hi = np.quantile(P, q, axis=0), np.quantile(P, 1.0 - q, axis=0)
    margin = max(budget.stray_margin * float(np.linalg.norm(hi - lo)), 2.0 * part_extent_m, 1e-3)
    keep = np.all((P >= lo - margin) & (P <= hi + margin), axis=1)
    n_out = len(P) - int(keep.sum())
    if n_out:
        far = float(np.max(np.maximum(lo - P[~keep], P[~keep] - hi)))
        warn(f"{source}: {n_out} stray points (up to {far:.3g} m outside the bulk of the scan, "
             f"{np.array2string(hi - lo, precision=3)} m) were dropped")
        P = P[keep]
    return P


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N,) int64 voxel index of each point (a single key per cell; the scan's extent has been
    bounded by sanitize_points, so the cells fit; else (N, 3) rows)."""
    q = np.floor((points - (points.min(0) - 0.5 * voxel)) / voxel).astype(np.int64)  # Open3D's grid
    n = q.max(0) + 1
    if float(n[0]) * float(n[1]) * float(n[2]) < 2**62:
        return (q[:, 0] * n[1] + q[:, 1]) * n[2] + q[:, 2]
    return q


def voxel_downsample(points: np.ndarray, voxel: float, labels: np.ndarray | None = None):
    """The centroid of the points in each ``voxel`` cell (numpy: one sort; faster than Open3D's
    hash map on a 640x480 view). With ``labels`` (N,) also returns each cell's label (that of its
    first point in sorted order)."""
    P = np.asarray(points, dtype=np.float64)
    if len(P) == 0:
        return (P, np.zeros(0, int)) if labels is not None else P
    keys = voxel_keys(P, voxel)
    if keys.ndim == 2:  # a huge extent: rows (rare; the slow path)
        _, first, inv, cnt = np.unique(keys, axis=0, return_index=True, return_inverse=True, return_counts=True)
        inv = inv.ravel()
        out = np.column_stack([np.bincount(inv, P[:, k], len(cnt)) for k in range(3)]) / cnt[:, None]
        return (out, np.asarray(labels)[first]) if labels is not None else out
    if len(P) >= PARALLEL_VOXEL_POINTS and (os.cpu_count() or 1) > 1:
        # two halves of the key range, each a whole set of cells, sorted and summed in two threads
        # (numpy's sort and reduceat let go of the GIL): the same cells in the same order with the
        # same sums, bit for bit, as the one sort below
        split = np.partition(keys, len(keys) // 2)[len(keys) // 2]
        low = keys < split
        halves = [np.flatnonzero(low), np.flatnonzero(~low)]
        with ThreadPoolExecutor(2) as pool:
            parts = list(pool.map(lambda idx: _cells(P[idx], keys[idx], idx), halves))
        out = np.vstack([o for o, _ in parts])
        first = np.concatenate([f for _, f in parts])
        return (out, np.asarray(labels)[first]) if labels is not None else out
    out, first = _cells(P, keys, None)
    return (out, np.asarray(labels)[first]) if labels is not None else out


#: from this many points voxel_downsample sorts two halves of the grid in two threads
PARALLEL_VOXEL_POINTS = 1_000_000


def _cells(P: np.ndarray, keys: np.ndarray, index: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Per cell (sorted by key): the centroid of its points, and the index (into ``index``, or
    into P) of its first point in the stable order."""
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    cnt = np.diff(np.r_[start, len(k)])
    out = np.add.reduceat(P[order], start, axis=0) / cnt[:, None]
    first = order[start]
    return out, (first if index is None else index[first])


def voxel_for_budget(points: np.ndarray, max_points: int) -> float:
    """A voxel (m) whose grid keeps at most ``max_points`` (the smallest within ~10 %)."""
    P = np.asarray(points, dtype=np.float64)
    ext = _extent(P)
    # Start from the surface estimate: N points over an area ~ (the two largest sides)^2, then
    # correct by the measured count (a surface's cells grow as 1 / voxel^2).
    v = max(np.sqrt(max(float(np.sort(ext)[1:].prod()), 1e-12) / max_points), float(ext.max()) / 2e6, 1e-6)
    for _ in range(20):
        n = len(voxel_downsample(P, v))
        if n <= max_points:
            return v
        v *= max(1.1, np.sqrt(n / max_points))
    return v


def cap_points(points: np.ndarray, source: str, max_points: int) -> np.ndarray:
    """At most ``max_points``: voxel-downsampled when there are more, with a warning naming the numbers."""
    P = np.asarray(points, dtype=np.float64)
    if len(P) <= max_points:
        return P
    v = voxel_for_budget(P, max_points)
    out = voxel_downsample(P, v)
    warn(f"{source}: {len(P)} points are more than the cap of {max_points}: voxel-downsampled at {v * 1e3:.2f} mm "
         f"to {len(out)} points (raise the cap with budget.max_points)")
    return out


def check_against_part(points: np.ndarray, part_extent_m: float, units: str, source: str,
                       budget: ScanBudget = ScanBudget()) -> None:
    """Refuse a scan whose size cannot hold the part (or would hold it a thousand times), with a
    hint about the units: a millimetre scan read as metres is 1000 x too large, a metre scan read as
    millimetres 1000 x too small. ``part_extent_m``: the part's bounding-box diagonal."""
    d_scan = float(np.linalg.norm(_extent(points)))
    ratio = d_scan / part_extent_m
    what = f"{source}: the scan is {d_scan:.4g} m across ({len(points)} points, read as {units})"
    part = f"the part is {part_extent_m * 1e3:.0f} mm across"
    lo, hi = budget.min_part_ratio, budget.max_part_ratio
    if ratio < lo:
        hint = ("its values look like metres: give --units m" if units == "mm" and lo <= ratio * 1e3 <= hi
                else "check --units, --roi and the workpiece")
        raise ScanCheckError(f"{what}, but {part}: it is too small to hold the part; {hint}")
    if ratio > hi:
        hint = ("its values look like millimetres: give --units mm" if units == "m" and lo <= ratio * 1e-3 <= hi
                else "crop it with --roi xmin,xmax,ymin,ymax,zmin,zmax (the scan's units) or check --units")
        raise ScanCheckError(f"{what}, {ratio:.0f} x the part ({part}); {hint}")


def check_grid_budget(points: np.ndarray, cell_m: float, margin_m: float, what: str,
                      max_cells: int = MAX_GRID_CELLS) -> None:
    """Refuse, before allocating it, a voxel grid of ``cell_m`` over the points' bounding box plus
    ``margin_m`` that has more than ``max_cells`` cells."""
    ext = _extent(np.asarray(points)) + 2 * margin_m + 3 * cell_m
    cells = float(np.prod(np.ceil(ext / cell_m)))
    if cells > max_cells:
        raise ScanCheckError(
            f"{what}: the scan spans {ext[0]:.2f} x {ext[1]:.2f} x {ext[2]:.2f} m; its {cell_m * 1e3:.1f} mm grid would "
            f"have {cells:.3g} cells (~{cells * BYTES_PER_GRID_CELL / 2**30:.1f} GB), over the budget of {max_cells:.3g}; "
            "crop it to the part's surroundings with --roi xmin,xmax,ymin,ymax,zmin,zmax (the scan's units)")


def guard_scan(points: np.ndarray, source: str, budget: ScanBudget = ScanBudget(),
               part_extent_m: float | None = None, units: str = "m") -> np.ndarray:
    """The whole guard for one scan before matching: sanitize, drop strays, cap, check the size
    against the part (when given). Returns the points to use (metres)."""
    P = sanitize_points(points, source, budget)
    P = drop_stray_points(P, source, part_extent_m or 0.0, budget)
    P = cap_points(P, source, budget.max_points)
    if part_extent_m is not None:
        check_against_part(P, part_extent_m, units, source, budget)
    return P
