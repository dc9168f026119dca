"""The whole assembly cycle over a campaign of randomized trials, beside seed 000's figures.

    .venv/bin/python benchmarks/cycle.py --trials 35 --workers 2 [--out DIR] [--resume]
        [--pattern lissajous|spiral] [--set path=value ...]
    .venv/bin/python benchmarks/cycle.py --world hard [--ablation] [--reduced] --trials 5 --workers 1 [--json F]

Each trial is one `peghole run` cycle on `panel` (random placement ±15 cm / ±20°, fabrication
deviation 1.5 mm, believed hand-eye off by 1 mm / 0.3°, light, grasp and friction drawn from the
trial seed). Prints insertion success, search time, hole error, vision compute, robot time to the
first peg and for the whole cycle — the seed's values in the same table — and the peak resident
memory of the workers (budget 2 GB). The campaign folder (report.html, Table 2, Fig. 9, Fig. 11)
stays in --out.

``--world hard`` (issue #18) runs the nominal world (the baseline, the upper bound) and the hard
world on the same trial seeds, one row each; ``--ablation`` adds the nominal world with the table
plane fitted (the hard world's perception) and one row per effect of ``config.WORLD_SWITCHES``
alone on (with the table fitted too). Hard and ablation rows set
``perception.preprocess.table_plane: fitted`` (``--table-plane known`` to keep the level table).
``--reduced``: the tests' cycle size (plate, 4 views of 320 x 240, 20k RANSAC iterations, no
traces). Rows print insertion success, hole error mean / max, search time mean / max (inserted
holes) with the insertion rate's exact 95 % interval, the failures and the workers' peak memory
(``--no-nominal``: the hard rows alone); ``--json`` writes them with commit, CPU, wall
time and load average. ``--methods ours seed-controller seed-registration`` adds, for the nominal
and hard rows, seed 000 as published beside ours on the same trial seeds: its controller (Table 1,
the approach through the admittance, eq. 19; ``--controller seed``) or its Algorithm 1
(``--registration seed``); each sets its whole section over the ``--set`` overrides.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.stats import binomtest

from peghole.campaign.config import CampaignConfig
from peghole.campaign.runner import run_campaign
from peghole.config import WORLD_SWITCHES, parse_set

REDUCED = {"scene": {"workpiece": "plate"}, "scan": {"n_views": 4}, "camera": {"width": 320, "height": 240},
           "perception": {"localize": {"ransac_iterations": 20000}}, "record": False}

SEED = {"success": "94.2 % (99/105)", "search_mean": "~5 s", "error_mean": "~4 mm", "error_max": "16.5 mm",
        "vision": "~14 s", "first_peg": "137 s (2 min 17 s)", "cycle": "—"}


def _overrides(items: list[str]) -> dict:
    """``--set PATH=VALUE`` items (parsed as `peghole run --set` parses them) as a nested dict."""
    out: dict = {}
    for item in items:
        key, value = parse_set(item)
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return out


def _merge(a: dict, b: dict) -> dict:
    """``a`` with ``b`` merged in, dict by dict (b wins)."""
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _switch(path: str) -> dict:
    """``world.<path>: true`` as a nested dict (e.g. camera.ir_shadow -> {world: {camera: {ir_shadow: true}}})."""
    node: dict = {}
    out = {"world": node}
    *parents, leaf = path.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[leaf] = True
    return out


#: --methods: the section each puts over the trial (``cell.registry``'s --controller / --registration)
METHODS = ("ours", "seed-controller", "seed-registration")


def method_section(method: str) -> dict:
    """The trial section that runs ``method``: nothing for ours, seed 000's whole skill or
    perception section as published for the seed's."""
    from peghole.cell.registry import controller_skill, registration_perception

    if method == "seed-controller":
        return {"skill": controller_skill("seed")}
    if method == "seed-registration":
        return {"perception": registration_perception("seed")}
    return {}


def world_rows(ablation: bool, table_plane: str) -> list[tuple[str, dict]]:
    """(name, trial overrides) of the --world hard / --ablation rows."""
    fitted = {"perception": {"preprocess": {"table_plane": table_plane}}}
    rows = [("nominal", {})]
    if ablation:
        rows.append((f"nominal, table {table_plane}", fitted))
    rows.append(("hard (all on)", _merge({"world": {"profile": "hard"}}, fitted)))
    if ablation:
        rows += [(f"only {k}", _merge(_switch(k), fitted)) for k in WORLD_SWITCHES]
    return rows


def summarize(records: list[dict]) -> dict:
    """One row: inserted / holes, hole error mean / max (mm), search time mean / max (s, inserted
    holes), failures by reason, peak worker memory."""
    ok = [r for r in records if r["status"] == "ok"]
    holes = [h for r in ok for h in r["holes"]]
    n_part = max((len(r["holes"]) for r in records), default=3)
    n_holes = sum(len(r["holes"]) or n_part for r in records)
    search = np.array([h["search_s"] for h in holes if h["inserted"] and h["search_s"] is not None])
    err = np.array([h["error_mm"] for h in holes if h["error_mm"] is not None])
    # the true tip's offset from the true axis at the standoff: what the search had to make up
    arrival = np.array([h["arrival_mm"] for h in holes if h.get("arrival_mm") is not None])
    fails: dict[str, int] = {}
    for r in records:
        if r["status"] != "ok":
            key = f"trial error: {(r['failure_reason'] or '?')[:60]}"
            fails[key] = fails.get(key, 0) + 1
        for h in r["holes"]:
            if not h["inserted"]:
                key = (h["failure_reason"] or "?").split(" (")[0]
                fails[key] = fails.get(key, 0) + 1

    def num(x):
        return round(float(x), 3) if np.isfinite(x) else None

    inserted = sum(bool(h["inserted"]) for h in holes)
    # the rate's 95 % interval (Clopper-Pearson, exact): what so many holes can tell of it
    ci = binomtest(inserted, n_holes).proportion_ci(0.95, "exact") if n_holes else None
    return {"cycles": len(records), "inserted": inserted, "holes": n_holes,
            "inserted_ci95": [round(ci.low, 4), round(ci.high, 4)] if ci else None,
            "error_mean_mm": num(err.mean()) if err.size else None, "error_max_mm": num(err.max()) if err.size else None,
            "error_p95_mm": num(np.percentile(err, 95)) if err.size else None,
            "arrival_mean_mm": num(arrival.mean()) if arrival.size else None,
            "arrival_p95_mm": num(np.percentile(arrival, 95)) if arrival.size else None,
            "arrival_max_mm": num(arrival.max()) if arrival.size else None,
            "search_mean_s": num(search.mean()) if search.size else None,
            "search_max_s": num(search.max()) if search.size else None, "failures": fails,
            "peak_rss_mb": max((r["resources"].get("peak_rss_mb") or 0.0) for r in records) if records else 0.0}


def run_world_rows(a, base_trial: dict, out: Path) -> int:
    """--world hard / --ablation: one campaign per row on the same trial seeds, one table."""
    from peghole.campaign.execute import provenance

    info, rows, t0 = provenance(Path(__file__).resolve().parents[1]), [], time.perf_counter()
    runs = [(world if m == "ours" else f"{world}, {m}", world, over, m)
            for world, over in world_rows(a.ablation, a.table_plane)
            for m in a.methods if m == "ours" or world in ("nominal", "hard (all on)")]
    for name, world, over, method in runs:
        if a.only and world not in ("nominal", "hard (all on)") and not any(world.endswith(k) for k in a.only):
            continue
        if a.no_nominal and world == "nominal":
            continue
        trial = _merge(_merge(base_trial, method_section(method)), over)
        cfg = CampaignConfig(kind="arm", trials=a.trials, seed=a.seed, trial=trial)
        t = time.perf_counter()
        folder = out / name.replace(" ", "_").replace(",", "").replace("(", "").replace(")", "")
        rec = summarize(run_campaign(cfg, folder, workers=a.workers, resume=a.resume, report=False))
        rows.append({"row": name, "method": method, "trial": over, "wall_s": round(time.perf_counter() - t, 1)} | rec)
        print(f"{name}: {rows[-1]}", flush=True)
    w = max([30] + [len(r["row"]) for r in rows])
    print(f"\n{'world':{w}} {'inserted':>14} {'hole err mean/max (mm)':>23} {'search mean/max (s)':>20} {'wall':>7}")
    print(f"{'seed 000 (real FR3)':{w}} {SEED['success']:>14} {SEED['error_mean'] + ' / ' + SEED['error_max']:>23} "
          f"{SEED['search_mean']:>20}")
    for r in rows:
        e = "—" if r["error_mean_mm"] is None else f"{r['error_mean_mm']:.2f} / {r['error_max_mm']:.2f}"
        srch = "—" if r["search_mean_s"] is None else f"{r['search_mean_s']:.2f} / {r['search_max_s']:.2f}"
        ins = f"{100 * r['inserted'] / max(r['holes'], 1):.0f} % ({r['inserted']}/{r['holes']})"
        ci = "" if not r["inserted_ci95"] else f"  95 % CI {100 * r['inserted_ci95'][0]:.1f}-{100 * r['inserted_ci95'][1]:.1f} %"
        print(f"{r['row']:{w}} {ins:>14} {e:>23} {srch:>20} {r['wall_s']:>6.0f}s{ci}")
    for r in rows:
        if r["arrival_mean_mm"] is not None:  # everything the search had to make up, at the standoff
            print(f"  {r['row']}: the true tip {r['arrival_mean_mm']:.2f} mm mean / {r['arrival_p95_mm']:.2f} p95 / "
                  f"{r['arrival_max_mm']:.2f} max off the true hole axis as the descent began")
    for r in rows:
        if r["failures"]:
            print(f"  {r['row']}: " + ", ".join(f"{k} x{v}" for k, v in r["failures"].items()))
    print(f"worker peak RSS: {max(r['peak_rss_mb'] for r in rows):.0f} MiB (budget 2048); folders in {out}")
    if a.json:
        a.json.write_text(json.dumps(info | {"wall_s": round(time.perf_counter() - t0, 1), "loadavg_end": os.getloadavg(),
                                             "reduced": a.reduced, "trials": a.trials, "seed": a.seed,
                                             "pattern": a.pattern, "rows": rows}, indent=2))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=35)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="campaign seed (trial seeds derive from it)")
    ap.add_argument("--pattern", default="spiral", choices=["lissajous", "spiral"])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", help="override a CycleJob setting")
    ap.add_argument("--world", default="nominal", choices=["nominal", "hard"],
                    help="hard: the nominal and the hard world side by side (issue #18)")
    ap.add_argument("--ablation", action="store_true", help="with --world hard: also each effect alone on")
    ap.add_argument("--no-nominal", action="store_true",
                    help="--world hard: leave out the nominal row (e.g. a long run of the hard world alone)")
    ap.add_argument("--only", nargs="+", default=[], metavar="SWITCH", help="ablation rows of these switches only")
    ap.add_argument("--table-plane", default="fitted", choices=["fitted", "known"],
                    help="the hard and ablation rows' perception.preprocess.table_plane")
    ap.add_argument("--reduced", action="store_true", help="the tests' cycle size (plate, 4 views of 320 x 240)")
    ap.add_argument("--json", type=Path, default=None, help="--world hard: write the rows as JSON")
    ap.add_argument("--methods", nargs="+", default=["ours"], choices=METHODS,
                    help="--world hard: also seed 000 as published (its controller, its registration) on the "
                         "nominal and hard rows")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="peghole-cycle-bench-"))
    trial = _merge(REDUCED if a.reduced else {}, {"skill": {"search": {"pattern": a.pattern}}})
    trial = _merge(trial, _overrides(a.set))
    if a.world == "hard" or a.ablation:
        return run_world_rows(a, trial, out)
    cfg = CampaignConfig(kind="arm", trials=a.trials, seed=a.seed, trial=trial)
    t0 = time.perf_counter()
    records = run_campaign(cfg, out, workers=a.workers, resume=a.resume)
    wall = time.perf_counter() - t0

    ok = [r for r in records if r["status"] == "ok"]
    holes = [h for r in ok for h in r["holes"]]
    inserted = sum(bool(h["inserted"]) for h in holes)
    n_part = max((len(r["holes"]) for r in records), default=3)  # a trial that died may list none
    n_holes = sum(len(r["holes"]) or n_part for r in records)
    search = np.array([h["search_s"] for h in holes if h["inserted"] and h["search_s"] is not None])
    err = np.array([h["error_mm"] for h in holes if h["error_mm"] is not None])
    # the true tip's offset from the true axis at the standoff: what the search had to make up
    arrival = np.array([h["arrival_mm"] for h in holes if h.get("arrival_mm") is not None])
    vision = np.array([r["timings_s"].get("perception", np.nan) for r in ok])
    first = np.array([r["detail"].get("robot_to_first_peg_s") or np.nan for r in ok])
    cycle = np.array([r["detail"].get("robot_total_s", np.nan) for r in ok])
    rss = max((r["resources"].get("peak_rss_mb") or 0.0) for r in records) if records else 0.0

    print(f"\n{len(records)} cycles ({a.pattern}) in {wall:.0f} s on {a.workers} workers -> {out}")
    print(f"{'':34} {'seed 000':>20} {'peghole':>22}")
    rows = [
        ("insertion success", SEED["success"], f"{100 * inserted / max(n_holes, 1):.1f} % ({inserted}/{n_holes})"),
        ("search time mean / max", SEED["search_mean"], f"{search.mean():.2f} / {search.max():.2f} s" if search.size else "—"),
        ("hole error mean / max", f"{SEED['error_mean']} / {SEED['error_max']}",
         f"{err.mean():.2f} / {err.max():.2f} mm" if err.size else "—"),
        ("tip off the true axis at standoff", "—",
         f"{arrival.mean():.2f} / {arrival.max():.2f} mm" if arrival.size else "—"),
        ("vision compute (wall, 2 cores)", SEED["vision"], f"{np.nanmean(vision):.1f} s mean"),
        ("robot time to the first peg", SEED["first_peg"], f"{np.nanmean(first):.1f} s mean"),
        ("robot time, whole 3-hole cycle", SEED["cycle"], f"{np.nanmean(cycle):.1f} s mean, {np.nanmax(cycle):.1f} max"),
        ("worker peak RSS", "—", f"{rss:.0f} MiB (budget 2048)"),
    ]
    for name, s, o in rows:
        print(f"{name:34} {s:>20} {o:>22}")
    fails: dict[str, int] = {}
    for r in records:
        if r["status"] != "ok":
            fails[f"trial error: {r['failure_reason'][:60]}"] = fails.get(f"trial error: {r['failure_reason'][:60]}", 0) + 1
        for h in r["holes"]:
            if not h["inserted"]:
                key = (h["failure_reason"] or "?").split(" (")[0]
                fails[key] = fails.get(key, 0) + 1
    if fails:
        print("failures: " + ", ".join(f"{k} x{v}" for k, v in fails.items()))
    print(f"report: {out / 'report.html'}")
    return 0


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    raise SystemExit(main())
