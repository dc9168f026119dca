"""Peak resident memory and time of campaign workers, per trial and per worker process.

    .venv/bin/python benchmarks/campaign_memory.py [--trials 4] [--workers 2] [--kind localize]
        [--backend local|ray] [--small]

Default trials are full-size localize trials (the panel, 8 views of 640x480, the defaults of
``peghole localize``); ``--small`` uses the test's plate at 320x240 with 4 views. Prints a table
and whether every worker stayed under the 2 GB budget (exit code 1 if not).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from peghole.campaign.config import CampaignConfig
from peghole.campaign.runner import run_campaign

SMALL = {"scene": {"workpiece": "plate"}, "camera": {"width": 320, "height": 240}, "scan": {"n_views": 4}}
BUDGET_MB = 2048.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--kind", default="localize")
    ap.add_argument("--backend", default="local", choices=["local", "ray"])
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="keep the campaign folder here")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="peghole-campaign-bench-"))
    cfg = CampaignConfig(kind=a.kind, trials=a.trials, trial=SMALL if a.small and a.kind == "localize" else {})
    t0 = time.perf_counter()
    records = run_campaign(cfg, out, workers=a.workers, backend=a.backend)
    wall = time.perf_counter() - t0
    print(f"{a.kind} campaign, {a.trials} trials on {a.workers} {a.backend} workers: {wall:.1f} s  ({out})")
    print(f"{'trial':>5} {'status':>8} {'light':>7} {'wall s':>7} {'compute s':>9} {'peak RSS MiB':>12} {'pid':>8}")
    per_pid: dict[int, float] = {}
    for r in records:
        res = r["resources"]
        rss = res.get("peak_rss_mb") or 0.0
        if res.get("pid"):
            per_pid[res["pid"]] = max(per_pid.get(res["pid"], 0.0), rss)
        print(f"{r['trial']:>5} {r['status']:>8} {r.get('draws', {}).get('light', ''):>7} {res['wall_s']:>7.2f} "
              f"{r.get('timings_s', {}).get('total', float('nan')):>9.2f} {rss:>12.0f} {res.get('pid') or '':>8}")
    peak = max(per_pid.values(), default=0.0)
    print("peak RSS per worker process (MiB): " + ", ".join(f"{pid}: {v:.0f}" for pid, v in per_pid.items()))
    ok = peak < BUDGET_MB
    print(f"max worker peak RSS {peak:.0f} MiB: {'under' if ok else 'OVER'} the {BUDGET_MB:.0f} MiB budget")
    return 0 if ok else 1


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    raise SystemExit(main())
