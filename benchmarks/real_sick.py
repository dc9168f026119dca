"""The SICK real scan (issue #9): find the V2D63x housing in a cluttered ToF table scan.

Prints what the scan is like (spacing, noise, how flat the table is, missing pixels, where the
sensor was - recovered from the file's row order by a DLT), then for peghole's matcher and, in
the same run, a baseline (FPFH + RANSAC candidates only, the same ICP and verification): pose,
support, inlier RMS, overlap, free-space share, runner-up, the spread over seeds, the verdicts
for wrong models, time per match and peak memory.

    python benchmarks/real_sick.py [--seeds 5] [--data ../shared/data/real/sick_pointcloud_matching]
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peghole import spatial  # noqa: E402
from peghole.perception.cloud_io import load_mesh_file, read_scan  # noqa: E402
from peghole.perception.scene_match import SceneMatchConfig, find_model, pose_difference, prepare_scene  # noqa: E402

VENDOR_ROI_M = (-0.13, 0.13, -0.06, 0.30, 0.30, 0.50)  # 260 x 360 x 200 mm at (0, 120, 400) mm


def sensor_from_row_order(P: np.ndarray, width: int = 176) -> tuple[np.ndarray, float, int, int]:
    """The file is a row-major image with invalid pixels dropped: rows end where x jumps back.
    A DLT on the complete rows gives the projection matrix, hence the sensor centre.
    Returns (centre, reprojection RMS px, rows, complete rows)."""
    rows = np.split(np.arange(len(P)), np.flatnonzero(np.diff(P[:, 0]) > 0.5) + 1)
    uv, X = [], []
    for v, r in enumerate(rows):
        if len(r) == width:
            uv += [(u, v) for u in range(width)]
            X.append(P[r])
    uv, X = np.array(uv, float), np.vstack(X)
    Xh = np.c_[X, np.ones(len(X))]
    A = np.zeros((2 * len(X), 12))
    A[0::2, 0:4], A[0::2, 8:12] = Xh, -uv[:, :1] * Xh
    A[1::2, 4:8], A[1::2, 8:12] = Xh, -uv[:, 1:] * Xh
    M = np.linalg.svd(A, full_matrices=False)[2][-1].reshape(3, 4)
    C = np.linalg.svd(M)[2][-1]
    pr = Xh @ M.T
    rms = float(np.sqrt(np.mean(np.sum((pr[:, :2] / pr[:, 2:] - uv) ** 2, axis=1))))
    return C[:3] / C[3], rms, len(rows), int(sum(len(r) == width for r in rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
                    / "sick_pointcloud_matching")
    a = ap.parse_args()
    P = read_scan(a.data / "data.ply", "mm").points
    V, F, _ = load_mesh_file(a.data / "V2D63xModel.ply")
    centre = 0.5 * (V.min(0) + V.max(0))
    cfg = SceneMatchConfig(roi_m=VENDOR_ROI_M)

    # What the scan is like.
    sc = prepare_scene(P, cfg)
    h = sc.points @ sc.plane[:3] + sc.plane[3]
    table = np.abs(h) < cfg.plane_threshold_m
    cells = np.floor(sc.points[table, :2] / 0.04).astype(int)
    _, inv = np.unique(cells, axis=0, return_inverse=True)
    local = np.array([np.median(h[table][inv.ravel() == k]) for k in range(inv.max() + 1) if np.sum(inv.ravel() == k) >= 10])
    C, rms_px, n_rows, full_rows = sensor_from_row_order(P)
    print(f"scan: {len(P)} points, {n_rows} rows x 176 = {n_rows * 176} pixels -> {1 - len(P) / (n_rows * 176):.1%} "
          f"missing; in the vendor's crop {len(sc.points)} points, {len(sc.objects)} off the table plane")
    print(f"      point spacing {sc.spacing * 1e3:.1f} mm (median nearest neighbour), local surface noise "
          f"{sc.noise * 1e3:.2f} mm (PCA of 16 neighbours)")
    print(f"      table: plane tilted {np.degrees(np.arccos(abs(sc.plane[2]))):.1f} deg from the scan's z; 4 cm cells' "
          f"median height off the plane {local.min() * 1e3:+.1f} .. {local.max() * 1e3:+.1f} mm (std {local.std() * 1e3:.1f})")
    print(f"      sensor centre from the row order (DLT on {full_rows} complete rows, {rms_px:.1f} px RMS): "
          f"({C[0] * 1e3:.0f}, {C[1] * 1e3:.0f}, {C[2] * 1e3:.0f}) mm, {(C @ sc.plane[:3] + sc.plane[3]) * 1e3:.0f} mm "
          "above the table plane")

    rows = []
    variants = (("peghole (resting grid, deterministic ICP)", cfg),
                ("peghole + FPFH-RANSAC candidates (ransac_with_plane)", cfg.model_copy(update={"ransac_with_plane": True})),
                ("baseline: FPFH+RANSAC candidates only", cfg.model_copy(update={"resting_hypotheses": False,
                                                                                 "ransac_runs": 8})))
    for name, c in variants:
        res, times = [], []
        for seed in range(a.seeds):
            t0 = time.perf_counter()
            res.append(find_model(P, V, F, c, np.random.default_rng(seed)))
            times.append(time.perf_counter() - t0)
        r0 = res[0]
        spread = [pose_difference(r0.T_scene_model, r.T_scene_model, centre) for r in res[1:]]
        found = sum(r.found for r in res)
        amb = sum(r.ambiguous for r in res)
        cen = spatial.apply(r0.T_scene_model, centre[None])[0] * 1e3
        ru = r0.runner_up or {}
        print(f"\n{name}: found in {found}/{a.seeds} seeds, every check passed but ambiguous (a rival within "
              f"min_margin {c.min_margin}) in {amb}/{a.seeds}; seed 0: {r0.verdict}")
        print(f"  housing centre ({cen[0]:.1f}, {cen[1]:.1f}, {cen[2]:.1f}) mm, support {r0.support:.3f} of "
              f"{r0.region_points} region points within {r0.scene['verify_mm']:.1f} mm, RMS {r0.rmse * 1e3:.2f} mm, "
              f"overlap {r0.overlap:.3f}, free space {r0.free_space:.3f}, consensus {r0.consensus}/{r0.finalists}")
        if ru:
            print(f"  runner-up (another pose, {ru['distance_mm']:.0f} mm / {ru['angle_deg']:.0f} deg away): support "
                  f"{ru['support']:.3f}, overlap {ru['overlap']:.3f}; score margin {ru['score_margin']:.3f}")
        if spread:
            dt, dr = np.array(spread).T
            print(f"  seeds 1..{a.seeds - 1} vs seed 0: max {dt.max() * 1e3:.3f} mm / {dr.max():.3f} deg "
                  f"(median {np.median(dt) * 1e3:.3f} mm / {np.median(dr):.3f} deg)")
        print(f"  time per match: median {np.median(times):.2f} s (first, with the model's preparation, {times[0]:.2f} s)")
        rows.append((name, found, r0, times))

    # The whole scan, no crop (issue #16): the support surfaces searched (perception.scene_regions).
    from peghole.perception.scene_regions import find_model_anywhere

    t0 = time.perf_counter()
    r = find_model_anywhere(P, V, F, SceneMatchConfig(), 0)
    dt, dr = pose_difference(rows[0][2].T_scene_model, r.T_scene_model, centre)
    cen = spatial.apply(r.T_scene_model, centre[None])[0] * 1e3
    inside = bool(np.all((cen > np.array(VENDOR_ROI_M[0::2]) * 1e3) & (cen < np.array(VENDOR_ROI_M[1::2]) * 1e3)))
    print(f"\nno ROI (whole scan, {len(P)} points; {r.scene['regions_tried']} regions, {r.scene['candidates_examined']} "
          f"close looks, {r.scene['candidates_found']} passing): {r.verdict}")
    print(f"  centre ({cen[0]:.1f}, {cen[1]:.1f}, {cen[2]:.1f}) mm ({'inside' if inside else 'OUTSIDE'} the vendor's "
          f"crop), {dt * 1e3:.0f} mm / {dr:.0f} deg from the cropped seed-0 pose; support {r.support:.3f}, overlap "
          f"{r.overlap:.3f}, free space {r.free_space:.3f}; {time.perf_counter() - t0:.1f} s")

    print("\nwrong models (seed 0, the same crop):")
    from peghole.cad import load_workpiece

    wrong = {"housing x1.5": (V * 1.5, F), "housing x0.8": (V * 0.8, F)}
    for n in ("plate", "panel"):
        w = load_workpiece(n)
        wrong[n] = (np.asarray(w.mesh.vertices), np.asarray(w.mesh.faces))
    print(f"  {'model':<14} {'peghole':<70} baseline")
    for n, (Vw, Fw) in wrong.items():
        out = []
        for c in (cfg, cfg.model_copy(update={"resting_hypotheses": False, "ransac_runs": 8})):
            t0 = time.perf_counter()
            r = find_model(P, Vw, Fw, c, np.random.default_rng(0))
            out.append(f"{'FOUND' if r.found else 'not found'} (sup {r.support:.2f}, ov {r.overlap:.2f}, "
                       f"free {r.free_space:.2f}; {time.perf_counter() - t0:.1f} s)")
        print(f"  {n:<14} {out[0]:<70} {out[1]}")
    print(f"\npeak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    main()
