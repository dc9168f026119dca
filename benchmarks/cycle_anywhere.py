"""The arm cell with the part dropped anywhere (issue #16), beside the prior-based cycle at the
nominal placement, on the same seeds.

    .venv/bin/python benchmarks/cycle_anywhere.py --trials 10 --workers 2 [--full] [--json F]
    .venv/bin/python benchmarks/cycle_anywhere.py --parts zoo:insert:0 --placements anywhere --distractors 2 \
        --full --trials 10                                        # the near-symmetric insert beside 2 objects (#16)

Rows, each ``--trials`` cycles (seeds seed0 .. seed0 + trials - 1): ``plate`` and the near-symmetric
``pocket_block`` (peghole.cad.pocket_block: the half turn looks the same from above), each at
``placement: nominal`` (±15 cm, ±20°, the nominal pose as the localization's prior — the
baseline) and ``placement: anywhere`` (any yaw, ±15 cm, no prior; an ambiguous pose gets the
next-best view). Reduced cycles by default (4 views of 320 x 240, 20k RANSAC iterations: the
tests' size); ``--full`` runs the cell's defaults (8 views of 640 x 480). Columns: poses found
without ambiguity after the scan; ambiguous after the scan and decided by the extra view; refused
(still ambiguous: nothing inserted); not found; holes inserted; hole error of the holes the cycle
acted on (mean / max, mm); holes more than 5 mm off (a wrong pose acted on).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from peghole.cad import pocket_block  # noqa: E402
from peghole.campaign.config import CampaignConfig  # noqa: E402
from peghole.campaign.execute import provenance  # noqa: E402
from peghole.campaign.runner import run_campaign  # noqa: E402




def row(records: list[dict]) -> dict:
    """Counts and hole errors of one campaign's records."""
    out = {"trials": len(records), "found": 0, "resolved": 0, "refused": 0, "not_found": 0, "errors": 0}
    err, inserted, n_holes, robot = [], 0, 0, []
    for r in records:
        n_holes += len(r["holes"])
        inserted += sum(bool(h["inserted"]) for h in r["holes"])
        if r["status"] != "ok":
            out["errors"] += 1
            continue
        pose, nbv = r["detail"].get("pose"), r["detail"].get("next_best_view")
        out["close_looks"] = out.get("close_looks", 0) + bool((r["detail"].get("close_look") or {}).get("taken"))
        robot.append(r["detail"].get("robot_total_s"))
        if pose is None:
            out["not_found"] += 1
        elif pose["ambiguous"]:
            out["refused"] += 1
        elif nbv is not None:
            out["resolved"] += 1
        else:
            out["found"] += 1
        err += [h["error_mm"] for h in r["holes"] if h["error_mm"] is not None and not (pose or {}).get("ambiguous")]
    e = np.array(err)
    return out | {"inserted": inserted, "holes": n_holes,
                  "error_mean_mm": round(float(e.mean()), 3) if e.size else None,
                  "error_max_mm": round(float(e.max()), 3) if e.size else None,
                  "gross": int((e > 5.0).sum()),
                  "robot_s_mean": round(float(np.mean([t for t in robot if t is not None])), 2) if any(robot) else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed0", type=int, default=0, help="the first trial's seed (trials seed0 .. seed0 + trials - 1)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--full", action="store_true", help="the cell's default scan (8 views, 640 x 480)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--parts", nargs="+", default=["plate", "pocket_block"],
                    choices=["plate", "pocket_block", "zoo:insert:0"])
    ap.add_argument("--distractors", type=int, default=0,
                    help="placement anywhere: this many other objects on the table in every trial")
    ap.add_argument("--placements", nargs="+", default=["nominal", "anywhere"], choices=["nominal", "anywhere"])
    ap.add_argument("--close-look", nargs="+", default=["auto"], choices=["auto", "off"],
                    help="placement anywhere: a row per setting of scan.close_look (off: the one-scan baseline)")
    a = ap.parse_args()
    out = a.out or Path(tempfile.mkdtemp(prefix="peghole-cycle-anywhere-"))
    info = provenance(ROOT)
    part = str(pocket_block.write(out / "part"))
    reduced = {} if a.full else {"scan": {"n_views": 4}, "camera": {"width": 320, "height": 240},
                                 "perception": {"localize": {"ransac_iterations": 20000}}}
    rows, t0 = [], time.perf_counter()
    for name, wp in (("plate", "plate"), ("pocket_block", part), ("zoo:insert:0", "zoo:insert:0")):
        if name not in a.parts:
            continue
        for placement in a.placements:
            for look in a.close_look if placement == "anywhere" else ["auto"]:
                trial = reduced | {"scene": {"workpiece": wp, "placement": placement,
                                             "distractors": a.distractors if placement == "anywhere" else 0}}
                trial["scan"] = trial.get("scan", {}) | {"close_look": look}
                cfg = CampaignConfig(kind="arm", trials=a.trials, seed=a.seed0, trial=trial)
                t = time.perf_counter()
                label = placement if placement == "nominal" or look == "auto" else f"{placement}, one scan"
                records = run_campaign(cfg, out / f"{name}-{placement}-{look}", workers=a.workers)
                rows.append({"part": name, "placement": label, "wall_s": round(time.perf_counter() - t, 1)}
                            | row(records))
                print(f"{name} {label}: {rows[-1]}", flush=True)
    print(f"\n{'part':13} {'placement':19} {'found':>6} {'NBV-resolved':>13} {'refused':>8} {'not found':>10} "
          f"{'close looks':>12} {'inserted':>9} {'hole err mean/max (mm)':>23} {'> 5 mm':>7} {'robot s':>8}")
    for r in rows:
        e = "—" if r["error_mean_mm"] is None else f"{r['error_mean_mm']:.2f} / {r['error_max_mm']:.2f}"
        print(f"{r['part']:13} {r['placement']:19} {r['found']:>6} {r['resolved']:>13} {r['refused']:>8} "
              f"{r['not_found']:>10} {r.get('close_looks', 0):>12} {r['inserted']:>4}/{r['holes']:<4} {e:>23} "
              f"{r['gross']:>7} {r['robot_s_mean'] if r['robot_s_mean'] is not None else '—':>8}")
    print("(nominal: the prior-based localization, the baseline; anywhere: no prior, next-best view when ambiguous)")
    report = info | {"wall_s": round(time.perf_counter() - t0, 1), "loadavg_end": os.getloadavg(),
                     "reduced": not a.full, "trials": a.trials, "seed0": a.seed0, "distractors": a.distractors,
                     "rows": rows}
    if a.json:
        a.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
