"""Insertions into square, rectangular and keyed holes of the part zoo (keyed: round bores with a
key slot, seeds >= 200), round holes of the same parts as the baseline in the same run, at each hole's own clearance (issue #17: >= 98 % at 0.1-0.5 mm).

Per trial (the same draws for every shape at one clearance and trial index): a hole of the shape
(in turn over ``HOLES``), the estimate off by a position error uniform in a ``--position-mm`` disc,
an axis error uniform in [0, 1]°, a square/rect/keyed hole's yaw off by uniform [0, ``--yaw-deg``]°
(sign drawn), a grasp error (offset uniform in [0, 0.5] mm, tilt in [0, 0.5]°), friction uniform in
[0.1, 0.4] and the clearance within ±10 % of its nominal value. The arm starts above the estimated
hole (``start='above'``), as in benchmarks/insertion.py. Prints per shape and clearance: success
rate, search time mean / median / max, whole-skill time, peak estimated force, and the failures;
writes every trial, the summary and the machine (commit, CPU, wall time, load average) to --json.

    .venv/bin/python benchmarks/shapes.py --trials 20 --clearances 0.1 0.2 0.5 --workers 2

Simulated world only (MuJoCo insert cell, ``peghole run --cell insert``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from peghole.campaign.execute import provenance  # noqa: E402
from peghole.config import parse_set  # noqa: E402

#: (workpiece, hole) per shape: zoo parts of seed >= 100 (square/rect holes), round holes of the same parts
HOLES = {
    "square": (("zoo:block:111", "h1"), ("zoo:block:121", "h1"), ("zoo:insert:125", "h2")),  # 10.1, 8.7, 6.4 mm
    "rect": (("zoo:block:105", "h1"), ("zoo:block:119", "h1"), ("zoo:insert:100", "h2")),  # 13.6x7.7, 10.4x5.5, 7.1x4.3
    "keyed": (("zoo:block:200", "h1"), ("zoo:block:204", "h1"), ("zoo:insert:217", "h1")),  # Ø12.3, 8.8, 11.6
    "round": (("zoo:block:111", "h2"), ("zoo:block:121", "h2"), ("zoo:insert:100", "h1")),  # Ø5.1, 11.0, 10.0
}


def trial_params(shape: str, i: int, clearance_mm: float, seed: int, position_mm: float, yaw_deg: float) -> dict:
    rng = np.random.default_rng([seed, i, int(round(clearance_mm * 1000))])  # shape-independent draws
    wp, hole = HOLES[shape][i % len(HOLES[shape])]
    return {
        "shape": shape, "workpiece": wp, "hole": hole,
        "position_error_mm": float(position_mm * np.sqrt(rng.uniform())),
        "axis_error_deg": float(rng.uniform(0.0, 1.0)),
        "yaw_error_deg": float(rng.uniform(0.0, yaw_deg)),
        "grasp_offset_mm": float(rng.uniform(0.0, 0.5)),
        "grasp_tilt_deg": float(rng.uniform(0.0, 0.5)),
        "friction": float(rng.uniform(0.1, 0.4)),
        "clearance_mm": float(clearance_mm * rng.uniform(0.9, 1.1)),
        "clearance_nominal_mm": clearance_mm,
        "seed": int(seed * 100_003 + i),
    }


def run_one(args: tuple[dict, dict]) -> dict:
    p, sets = args
    from peghole.cell.registry import load
    from peghole.errors import InsertionRefused

    cell = load("insert")
    t0 = time.perf_counter()
    if p.get("sigma_ratio"):  # the estimate states its uncertainty: the errors it is off by / the ratio
        pos = sets.get("position_error_m", p["position_error_mm"] * 1e-3)
        yaw = sets.get("yaw_error_deg", p["yaw_error_deg"])
        sets = {"position_sigma_m": pos / p["sigma_ratio"], "yaw_sigma_deg": yaw / p["sigma_ratio"], **sets}
    try:
        cfg = cell.configure(sets={
            "workpiece": p["workpiece"], "hole": p["hole"],
            "position_error_m": p["position_error_mm"] * 1e-3, "axis_error_deg": p["axis_error_deg"],
            "yaw_error_deg": p["yaw_error_deg"],
            "workcell.grasp.offset_m": p["grasp_offset_mm"] * 1e-3, "workcell.grasp.tilt_deg": p["grasp_tilt_deg"],
            "workcell.friction": p["friction"], "workcell.clearance_m": p["clearance_mm"] * 1e-3,
            "start": "above", "record": False, **sets})
        out = cell.summary(cell.run(cfg, p["seed"]))
    except InsertionRefused as e:  # refused before motion: not a trial
        out = {"success": False, "refused": str(e), "failure_reason": "refused"}
    except Exception as e:  # a crash is a failed trial, reported as such
        out = {"success": False, "failure_reason": f"crash: {type(e).__name__}: {e}"}
    out.update(params=p, trial_wall_s=time.perf_counter() - t0)
    return out


def summarize(rows: list[dict]) -> dict:
    rows = [r for r in rows if not r.get("refused")]
    ok = [r for r in rows if r["success"]]
    s = np.array([r["search_s"] for r in ok]) if ok else np.array([np.nan])
    skill_s = np.array([_skill_s(r) for r in ok]) if ok else np.array([np.nan])
    pf = np.array([r.get("peak_force_n", np.nan) for r in rows], float)
    reasons = Counter((r["failure_reason"] or "").split(" (")[0] for r in rows if not r["success"])
    return {"n": len(rows), "success_rate": len(ok) / max(len(rows), 1),
            "search_mean_s": float(np.nanmean(s)), "search_median_s": float(np.nanmedian(s)),
            "search_max_s": float(np.nanmax(s)), "skill_mean_s": float(np.nanmean(skill_s)),
            "peak_force_mean_n": float(np.nanmean(pf)) if len(pf) else float("nan"), "failures": dict(reasons)}


def _skill_s(r: dict) -> float:
    """Contact to the end of the insert phase, s (the part the search and the shape change)."""
    t = {p["phase"]: p for p in r.get("timeline", [])}
    if "contact" not in t or "insert" not in t:
        return float("nan")
    return float(t["insert"]["t_end_s"] - t["contact"]["t_start_s"])




def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=20, help="trials per shape and clearance")
    ap.add_argument("--clearances", type=float, nargs="+", default=[0.1, 0.2, 0.5], help="nominal clearances, mm")
    ap.add_argument("--shapes", nargs="+", default=["round", "square", "rect"], choices=sorted(HOLES))
    ap.add_argument("--position-mm", type=float, default=2.0, help="position error disc radius, mm")
    ap.add_argument("--yaw-deg", type=float, default=2.0, help="square/rect yaw error drawn in [0, this], deg")
    ap.add_argument("--sigma-ratio", type=float, help="the estimate states a position and yaw sigma of its errors "
                    "/ this (issue #18: the search and the rotation search scale with them); default: none stated")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, help="write every trial, the summary and the machine here")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="an insert-cell setting for every trial, e.g. skill.yaw_search_deg=3 (repeatable)")
    args = ap.parse_args()
    sets = dict(map(parse_set, args.set))  # FIELD=VALUE, the value as YAML (as peghole's own --set)
    info = provenance(ROOT)
    jobs = [(trial_params(sh, i, c, args.seed, args.position_mm, args.yaw_deg) | {"sigma_ratio": args.sigma_ratio}, sets)
            for c in args.clearances for i in range(args.trials) for sh in args.shapes]
    t0 = time.perf_counter()
    rows: list[dict] = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for r in pool.map(run_one, jobs, chunksize=1):
            rows.append(r)
            p = r["params"]
            if not r["success"]:
                print(f"  fail {p['shape']:6s} c={p['clearance_mm']:.2f} {p['workpiece']} {p['hole']} "
                      f"e={p['position_error_mm']:.1f} mm yaw={p['yaw_error_deg']:.1f}° μ={p['friction']:.2f} "
                      f"seed={p['seed']}: {r['failure_reason']}", flush=True)
    wall = time.perf_counter() - t0
    table = {}
    print(f"\n{len(jobs)} insertions in {wall:.0f} s on {args.workers} worker(s), commit {info['commit']}, load "
          f"{info['loadavg_start'][0]:.1f} -> {os.getloadavg()[0]:.1f}; settings {sets or 'defaults'}; stated sigma "
          + (f"= error / {args.sigma_ratio:g}" if args.sigma_ratio else "none"))
    print(f"{'clearance':>9} {'shape':>7} {'n':>4} {'success':>8} {'search mean':>11} {'median':>7} {'max':>6} "
          f"{'contact..insert':>15} {'peak f̂':>7}")
    for c in args.clearances:
        for sh in args.shapes:
            s = summarize([r for r in rows if r["params"]["shape"] == sh and r["params"]["clearance_nominal_mm"] == c])
            table[f"{c}mm/{sh}"] = s
            print(f"{c:>7.2f}mm {sh:>7} {s['n']:>4} {100 * s['success_rate']:>7.1f}% {s['search_mean_s']:>10.2f}s "
                  f"{s['search_median_s']:>6.2f}s {s['search_max_s']:>5.2f}s {s['skill_mean_s']:>14.2f}s "
                  f"{s['peak_force_mean_n']:>6.1f}N")
            if s["failures"]:
                print(f"{'':>20} failures: {s['failures']}")
    refused = sorted({(r["params"]["workpiece"], r["params"]["hole"]) for r in rows if r.get("refused")})
    if refused:
        print(f"refused before motion (not counted): {refused}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"summary": table, "trials": rows, "wall_s": wall, "settings": sets,
                                         "machine": info | {"loadavg_end": os.getloadavg()}, "args": vars(args)},
                                        indent=1, default=str))


if __name__ == "__main__":
    main()
