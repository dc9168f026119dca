"""Randomized insertions into the three ``panel`` holes, Lissajous and spiral side by side.

Per trial (the same draws for both patterns): a hole (h1, h2, h3 in turn), the estimate off by a
position error uniform in a 5 mm disc and an axis error uniform in [0, 2]°, a grasp error (offset
uniform in [0, 1] mm, tilt in [0, 1]°), friction uniform in [0.1, 0.4] and the clearance within
±10 % of its nominal value. Prints success rate, search time mean / median / max, peak estimated
and true force, the real-time factor of the contact phases, and the failures.

    .venv/bin/python benchmarks/insertion.py --trials 100 --clearances 0.5 0.2 --workers 2

``--error-mm E1 E2 ...`` (issue #18): the estimate off by exactly E mm (a random direction per
trial, the other draws as above) with a stated sigma of E / ``--sigma-ratio`` (2.5: the error is a
2.5 sigma event) handed to the plan; per E two rows on the same draws, the search scaled to the
stated sigma (``scaled``) and the configured search (``fixed``: no sigma stated); holes refused
before motion (their needed budget over ``skill.search.max_search_s``) are counted apart:

    .venv/bin/python benchmarks/insertion.py --trials 10 --clearances 0.5 --patterns spiral --error-mm 1 4 8 16.5

The arm starts above the estimated hole (``start='above'``): the approach from home is the same
for every trial and is not what is measured. Real-time factors are simulated seconds per wall
second (and per CPU second of the worker process) over contact → release.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peghole.campaign.execute import provenance  # noqa: E402
from peghole.config import parse_set  # noqa: E402

HOLES = ("h1", "h2", "h3")


def trial_params(i: int, clearance_mm: float, seed: int, error_mm: float | None = None) -> dict:
    rng = np.random.default_rng([seed, i, int(round(clearance_mm * 1000))])
    disc = float(5.0 * np.sqrt(rng.uniform()))  # drawn either way: the other draws stay the same
    return {
        "workpiece": "panel",
        "hole": HOLES[i % 3],
        "position_error_mm": disc if error_mm is None else float(error_mm),
        "axis_error_deg": float(rng.uniform(0.0, 2.0)),
        "grasp_offset_mm": float(rng.uniform(0.0, 1.0)),
        "grasp_tilt_deg": float(rng.uniform(0.0, 1.0)),
        "friction": float(rng.uniform(0.1, 0.4)),
        "clearance_mm": float(clearance_mm * rng.uniform(0.9, 1.1)),
        "clearance_nominal_mm": clearance_mm,
        "seed": int(seed * 100_003 + i),
        "start": "above",
        "record": False,
    }


def pattern_sets(pattern: str) -> dict:
    """The config sets of a pattern spec: ``spiral``, ``lissajous`` (as configured), ``lissajous:FX/FY``
    (eq. 19 at FX / FY Hz, the configured amplitudes) or ``lissajous:seed`` (seed_profile's)."""
    name, _, spec = pattern.partition(":")
    sets: dict = {"skill.search.pattern": name}
    if spec:
        from peghole.control.search import LissajousParams
        from peghole.control.seed_profile import SEED_LISSAJOUS

        if name != "lissajous":
            raise SystemExit(f"pattern {pattern!r}: only lissajous takes :FX/FY or :seed")
        a = LissajousParams().a_x_m if spec == "seed" else 0.006
        lp = SEED_LISSAJOUS if spec == "seed" else LissajousParams(
            a_x_m=a, a_y_m=a, omega_x_rad_s=2 * np.pi * float(spec.split("/")[0]),
            omega_y_rad_s=2 * np.pi * float(spec.split("/")[1]))
        sets["skill.search.lissajous"] = lp.model_dump()
    return sets


def run_one(args: tuple) -> dict:
    """One trial: (params, pattern[, controller[, config sets]])."""
    params, pattern, controller, extra = [*args, *["ours", {}][len(args) - 2:]]
    from peghole.cell.registry import load
    from peghole.control.seed_profile import controller_skill_dict
    from peghole.errors import InsertionRefused

    cell = load("insert")  # the insert cell of `peghole run --cell insert`
    t0 = time.perf_counter()
    p = params
    try:
        cfg = cell.configure(sets={
            "skill": controller_skill_dict(controller),  # first: the settings below go on top of it
            "workpiece": p["workpiece"], "hole": p["hole"],
            "position_error_m": p["position_error_mm"] * 1e-3, "axis_error_deg": p["axis_error_deg"],
            "workcell.grasp.offset_m": p["grasp_offset_mm"] * 1e-3, "workcell.grasp.tilt_deg": p["grasp_tilt_deg"],
            "workcell.friction": p["friction"], "workcell.clearance_m": p["clearance_mm"] * 1e-3,
            **pattern_sets(pattern), "start": p["start"], "record": p["record"],
            **({"position_sigma_m": p["sigma_mm"] * 1e-3} if p.get("sigma_mm") is not None else {}), **extra})
        out = cell.summary(cell.run(cfg, p["seed"]))
    except InsertionRefused as e:  # refused before any motion (the needed search too long): counted apart
        out = {"success": False, "refused": str(e), "failure_reason": "refused", "search_s": float("nan"),
               "peak_force_n": float("nan"), "peak_true_force_n": float("nan"), "contact_real_time_factor": float("nan"),
               "contact_cpu_real_time_factor": float("nan"), "depth_mm": float("nan")}
    except Exception as e:  # a crash is a failed trial, reported as such
        out = {"success": False, "failure_reason": f"crash: {type(e).__name__}: {e}", "search_s": float("nan"),
               "peak_force_n": float("nan"), "peak_true_force_n": float("nan"), "contact_real_time_factor": float("nan"),
               "contact_cpu_real_time_factor": float("nan"), "depth_mm": float("nan")}
    out.update(params=params, pattern=pattern, controller=controller, trial_wall_s=time.perf_counter() - t0)
    return out




def summarize(rows: list[dict]) -> dict:
    refused = [r for r in rows if r.get("refused")]
    rows = [r for r in rows if not r.get("refused")]
    ok = [r for r in rows if r["success"]]
    s = np.array([r["search_s"] for r in ok]) if ok else np.array([np.nan])
    pf = np.array([r["peak_force_n"] for r in rows], float)
    pt = np.array([r["peak_true_force_n"] for r in rows], float)
    rtf = np.array([r["contact_real_time_factor"] for r in rows], float)
    rtf_cpu = np.array([r["contact_cpu_real_time_factor"] for r in rows], float)
    reasons = Counter((r["failure_reason"] or "").split(" (")[0] for r in rows if not r["success"])
    return {"n": len(rows), "success_rate": len(ok) / max(len(rows), 1),
            "search_mean_s": float(np.nanmean(s)), "search_median_s": float(np.nanmedian(s)),
            "search_max_s": float(np.nanmax(s)), "peak_force_mean_n": float(np.nanmean(pf)),
            "peak_force_max_n": float(np.nanmax(pf)), "peak_true_force_mean_n": float(np.nanmean(pt)),
            "peak_true_force_max_n": float(np.nanmax(pt)), "rtf_wall_median": float(np.nanmedian(rtf)),
            "rtf_cpu_median": float(np.nanmedian(rtf_cpu)), "failures": dict(reasons), "refused": len(refused),
            "inserted": len(ok), "tried": len(rows) + len(refused)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=100, help="trials per clearance (each run with both patterns)")
    ap.add_argument("--clearances", type=float, nargs="+", default=[0.5, 0.2], help="nominal clearances, mm")
    ap.add_argument("--patterns", nargs="+", default=["lissajous", "spiral"],
                    help="spiral, lissajous (as configured), lissajous:FX/FY (eq. 19 at FX / FY Hz, 6 mm) or "
                         "lissajous:seed (seed_profile's eq. 19)")
    ap.add_argument("--controller", choices=["ours", "seed"], default="ours",
                    help="ours (the default SkillConfig) or seed 000's as published (control.seed_profile)")
    ap.add_argument("--error-mm", type=float, nargs="+", help="estimate errors, mm (exact magnitudes): per error a "
                    "row with the search scaled to the stated sigma and one with the configured search")
    ap.add_argument("--sigma-ratio", type=float, default=2.5, help="with --error-mm: stated sigma = error / this")
    ap.add_argument("--modes", nargs="+", default=["scaled", "fixed"], choices=["scaled", "fixed"],
                    help="with --error-mm: which rows")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, help="write every trial and the summary here")
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                    help="override a job setting, e.g. skill.search.spiral.speed_m_s=0.02 (repeatable)")
    args = ap.parse_args()
    overrides: dict = {}  # a trial's draw (friction=0.3, ...)
    config_sets: dict = {}  # any job config field by its dotted path, on top of the trial's own sets
    param_names = set(trial_params(0, 0.5, 0))
    for key, v in map(parse_set, args.set):  # FIELD=VALUE, the value as YAML (as peghole's own --set)
        (overrides if key in param_names else config_sets)[key] = v

    if args.error_mm:  # per error: the scaled search (sigma stated) and the fixed one, on the same draws
        jobs = [(trial_params(i, c, args.seed, e) | overrides | {"sigma_mm": sig, "error_row": e,
                                                                 "mode": "scaled" if sig is not None else "fixed"},
                 p, args.controller, config_sets)
                for e in args.error_mm for c in args.clearances for i in range(args.trials) for p in args.patterns
                for sig in [e / args.sigma_ratio] * ("scaled" in args.modes) + [None] * ("fixed" in args.modes)]
        return error_rows(args, jobs)
    jobs = [(trial_params(i, c, args.seed) | overrides, p, args.controller, config_sets) for c in args.clearances for i in range(args.trials)
            for p in args.patterns]
    info = provenance(Path(__file__).resolve().parents[1])
    t0 = time.perf_counter()
    rows: list[dict] = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for k, r in enumerate(pool.map(run_one, jobs, chunksize=1)):
            rows.append(r)
            if not r["success"]:
                p = r["params"]
                print(f"  fail {r['pattern']:9s} c={p['clearance_mm']:.2f} {p['hole']} e={p['position_error_mm']:.1f} mm "
                      f"a={p['axis_error_deg']:.1f}° μ={p['friction']:.2f} seed={p['seed']}: {r['failure_reason']}",
                      flush=True)
            if (k + 1) % 20 == 0:
                print(f"  {k + 1}/{len(jobs)} trials, {time.perf_counter() - t0:.0f} s", flush=True)
    wall = time.perf_counter() - t0

    table = {}
    hdr = (f"{'clearance':>9} {'pattern':>20} {'n':>4} {'success':>8} {'search mean':>11} {'median':>7} {'max':>6} "
           f"{'peak f̂ mean/max':>16} {'peak f true mean/max':>21} {'RTF wall':>8} {'RTF cpu':>7}")
    print(f"\n{len(jobs)} insertions in {wall:.0f} s on {args.workers} worker(s), controller {args.controller}\n" + hdr)
    for c in args.clearances:
        for p in args.patterns:
            sel = [r for r in rows if r["pattern"] == p and r["params"]["clearance_nominal_mm"] == c]
            s = summarize(sel)
            table[f"{c}mm/{p}"] = s
            print(f"{c:>7.2f}mm {p:>20} {s['n']:>4} {100 * s['success_rate']:>7.1f}% {s['search_mean_s']:>10.2f}s "
                  f"{s['search_median_s']:>6.2f}s {s['search_max_s']:>5.2f}s "
                  f"{s['peak_force_mean_n']:>7.1f} / {s['peak_force_max_n']:>5.1f} N "
                  f"{s['peak_true_force_mean_n']:>9.1f} / {s['peak_true_force_max_n']:>5.1f} N "
                  f"{s['rtf_wall_median']:>8.2f} {s['rtf_cpu_median']:>7.2f}")
            if s["failures"]:
                print(f"{'':>31} failures: {s['failures']}")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peak_kids_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"peak memory {peak_mb:.0f} MB (this process), {peak_kids_mb:.0f} MB (largest worker)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"summary": table, "trials": rows, "wall_s": wall, "machine": info | {"loadavg_end": os.getloadavg()},
                                         "controller": args.controller, "peak_rss_mb": peak_mb,
                                         "peak_worker_rss_mb": peak_kids_mb}, indent=1, default=float))


def error_rows(args, jobs: list) -> None:
    """``--error-mm``: run the jobs, print one row per (error, clearance, pattern, scaled|fixed)."""
    info = provenance(Path(__file__).resolve().parents[1])
    t0 = time.perf_counter()
    rows: list[dict] = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for r in pool.map(run_one, jobs, chunksize=1):
            rows.append(r)
            p = r["params"]
            if not r["success"]:
                why = r.get("refused") or r["failure_reason"]
                print(f"  fail {p['mode']:6s} e={p['position_error_mm']:.1f} mm {p['hole']} seed={p['seed']}: {why}",
                      flush=True)
    wall = time.perf_counter() - t0
    print(f"\n{len(jobs)} insertions in {wall:.0f} s on {args.workers} worker(s), commit {info['commit']}, load "
          f"{info['loadavg_start'][0]:.1f} -> {os.getloadavg()[0]:.1f}; stated sigma = error / {args.sigma_ratio:g}")
    print(f"{'error':>7} {'sigma':>6} {'clear.':>6} {'pattern':>9} {'search':>7} {'inserted':>9} {'refused':>8} "
          f"{'search mean':>11} {'max':>6}  failures")
    table = {}
    for e in args.error_mm:
        for c in args.clearances:
            for pat in args.patterns:
                for mode in args.modes:
                    sel = [r for r in rows if r["params"]["error_row"] == e and r["pattern"] == pat and
                           r["params"]["clearance_nominal_mm"] == c and r["params"]["mode"] == mode]
                    s = summarize(sel)
                    table[f"{e}mm/{c}mm/{pat}/{mode}"] = s
                    print(f"{e:>5.1f}mm {e / args.sigma_ratio:>4.1f}mm {c:>4.2f}mm {pat:>9} {mode:>7} "
                          f"{s['inserted']:>4}/{s['tried']:<4} {s['refused']:>8} {s['search_mean_s']:>10.2f}s "
                          f"{s['search_max_s']:>5.2f}s  {s['failures'] or '-'}")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    peak_kids_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print(f"peak memory {peak_mb:.0f} MB (this process), {peak_kids_mb:.0f} MB (largest worker)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"summary": table, "trials": rows, "wall_s": wall, "args": vars(args),
                                         "machine": info | {"loadavg_end": os.getloadavg()}, "peak_rss_mb": peak_mb,
                                         "peak_worker_rss_mb": peak_kids_mb}, indent=1, default=str))


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    main()
