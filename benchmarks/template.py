"""Template matching and calibration of the gantry cell (issue 7): NCC vs plain cross-correlation,
position / angle error and time per image; calibration error; insertion success over trials.

    .venv/bin/python benchmarks/template.py [--trials N]

Errors are measured on the cell's ray-cast top images (undistorted with the calibrated model):
pixel error against the true camera's ideal projection, world error against the scene's truth.
The seed's figures: template matching 10 % (CC) vs 5 % (NCC) error; calibration ±4.5 mm (point
coordinates) vs ±2.5 mm (grid model). Targets: ≤ 0.3 px, ≤ 0.2 mm, ≤ 0.3°, ≤ 50 ms per image,
insertions ≥ 99 % over ≥ 50 trials.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from peghole.cell.gantry_job import (GantryCellConfig, _calibrated_cell, _templates, _undistort, cfg_true_uv,
                                     run_gantry)
from peghole.perception.template import Match, MatchConfig, match_all
from peghole.sensors.shaded import render_shaded
from peghole.sim.gantry import SYMMETRY, GantryScene, GantrySim


def matching(n_images: int) -> None:
    cfg = GantryCellConfig()
    key = cfg.model_dump_json()
    top_cal, _, _ = _calibrated_cell(key)
    tmpl = _templates(key)
    rows = {m: {"px": [], "deg": [], "wrong": 0, "t": []} for m in ("ncc", "cc")}
    for seed in range(n_images):
        rng = np.random.default_rng(1000 + seed)
        scene = GantryScene.random(cfg.scene, rng)
        sim = GantrySim(scene, settle_s=0.01)
        img = _undistort(render_shaded(sim.geoms_for_render(), cfg.top.camera(), cfg.shading, rng), top_cal)
        truth = {o.name: o for o in scene.pegs + scene.holes}
        for method in ("ncc", "cc"):
            t0 = time.perf_counter()
            res = match_all(img, list(tmpl.values()), MatchConfig(method=method))
            rows[method]["t"].append(time.perf_counter() - t0)
            for name, m in res.items():
                o = truth[name]
                if not isinstance(m, Match):
                    rows[method]["wrong"] += 1
                    continue
                e = float(np.linalg.norm(m.centre_px - cfg_true_uv(cfg, o, cfg.scene)))
                if e > 3.0:
                    rows[method]["wrong"] += 1
                    continue
                rows[method]["px"].append(e)
                if SYMMETRY[o.shape]:
                    p = 360.0 / SYMMETRY[o.shape]
                    d = np.degrees(tmpl[name].a0 - np.radians(m.angle_deg))  # image angle of +x
                    rows[method].setdefault("dirs", []).append((name, d, o))
    n = n_images * len(tmpl)
    print(f"\n## Template matching, {n_images} top images x {len(tmpl)} objects (640x480, full 360° search)")
    print("| method | wrong / missed | px error mean | px error p95 | px max | time/image ms (median) |")
    print("|---|---|---|---|---|---|")
    for m, r in rows.items():
        px = np.array(r["px"]) if r["px"] else np.array([np.nan])
        print(f"| {m} | {r['wrong']}/{n} ({100 * r['wrong'] / n:.1f} %) | {px.mean():.3f} | {np.percentile(px, 95):.3f} | "
              f"{px.max():.3f} | {1e3 * np.median(r['t']):.0f} |")


def trials(n: int) -> None:
    pos, ang, ins, tmatch, wall = [], [], [], [], []
    for seed in range(n):
        rep = run_gantry(GantryCellConfig(seed=seed))
        for o in rep["objects"]:
            if o["found"]:
                pos.append(o["position_error_mm"])
                if o["angle_defined"]:
                    ang.append(o["angle_error_deg"])
        ins += [p["inserted"] for p in rep["pegs"]]
        tmatch.append(rep["match_time_s"])
        wall.append(rep["wall_s"])
    cal = rep["calibration"]
    pos, ang = np.array(pos), np.array(ang)
    print(f"\n## Cell trials: {n} scenes x 4 pegs (seeds 0..{n - 1})")
    print("| quantity | mean | p95 | max | target |")
    print("|---|---|---|---|---|")
    print(f"| position error, world mm | {pos.mean():.3f} | {np.percentile(pos, 95):.3f} | {pos.max():.3f} | ≤ 0.2 |")
    print(f"| angle error, deg | {ang.mean():.3f} | {np.percentile(ang, 95):.3f} | {ang.max():.3f} | ≤ 0.3 |")
    print(f"| matching time per image, ms | {1e3 * np.mean(tmatch):.0f} | {1e3 * np.percentile(tmatch, 95):.0f} | {1e3 * np.max(tmatch):.0f} | ≤ 50 |")
    print(f"| insertions | {sum(ins)}/{len(ins)} = {100 * np.mean(ins):.1f} % | | | ≥ 99 % |")
    print(f"| wall time per trial, s | {np.mean(wall[1:] or wall):.1f} | | | |")
    print("\n## Calibration (grid model: k1 k2 k3 + principal point, chessboard)")
    print("| camera | RMS px | board-plane error mean mm | max mm |")
    print("|---|---|---|---|")
    for c in ("top", "side"):
        print(f"| {c} | {cal[c]['rms_px']:.3f} | {cal[c]['plane_error_mm_mean']:.3f} | {cal[c]['plane_error_mm_max']:.3f} |")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=10)
    ap.add_argument("--trials", type=int, default=50)
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    matching(a.images)
    trials(a.trials)
