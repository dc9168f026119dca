"""The whole assembly cycle over a campaign of randomized trials, beside seed 000's figures.

    .venv/bin/python benchmarks/cycle.py --trials 35 --workers 2 [--out DIR] [--resume]
        [--pattern lissajous|spiral] [--set path=value ...]

Each trial is one `peghole run` cycle on `panel` (random placement ±15 cm / ±20°, fabrication
deviation 1.5 mm, believed hand-eye off by 1 mm / 0.3°, light, grasp and friction drawn from the
trial seed). Prints insertion success, search time, hole error, vision compute, robot time to the
first peg and for the whole cycle — the seed's values in the same table — and the peak resident
memory of the workers (budget 2 GB). The campaign folder (report.html, Table 2, Fig. 9, Fig. 11)
stays in --out.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from peghole.campaign.config import CampaignConfig
from peghole.campaign.runner import run_campaign
from peghole.config import parse_set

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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=35)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="campaign seed (trial seeds derive from it)")
    ap.add_argument("--pattern", default="spiral", choices=["lissajous", "spiral"])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", help="override a CycleJob setting")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="peghole-cycle-bench-"))
    trial = {"skill": {"search": {"pattern": a.pattern}}}
    for k, v in _overrides(a.set).items():  # merged one level deep (skill.* keeps the pattern)
        trial[k] = trial[k] | v if isinstance(v, dict) and isinstance(trial.get(k), dict) else v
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
