"""Is each hole's stated uncertainty honest? Simulated scans of the randomly placed panel (the
localize cell, `peghole run --cell localize`), each hole's in-plane error against its stated sigma
(``perception.uncertainty``): the share within 1, 2 and 3 sigma beside what a 2D Gaussian of that
sigma gives (39.3 %, 86.5 %, 98.9 %), per world (nominal, hard) on the same seeds.

    python benchmarks/sigma.py --trials 8 --worlds nominal hard --json out.json

Simulated world only. Writes every hole, the summary and the machine (commit, CPU, wall time,
load average) to --json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from peghole.campaign.execute import provenance  # noqa: E402
from peghole.config import parse_set  # noqa: E402

GAUSS_2D = {k: 1.0 - np.exp(-0.5 * k * k) for k in (1, 2, 3)}  # P(|e| < k sigma), e ~ N(0, sigma² I_2)


def run(world: str, seed: int, workpiece: str, sets: dict) -> list[dict]:
    from peghole.cell.registry import load
    from peghole.errors import PegholeError

    cell = load("localize")
    cfg = cell.configure(sets={"scene.workpiece": workpiece, "world.profile": world, **sets})
    try:
        rep = cell.run(cfg, seed).report
    except PegholeError as e:
        return [{"world": world, "seed": seed, "failed": str(e)[:200]}]
    return [{"world": world, "seed": seed, "hole": h["name"], "source": h["source"], "error_mm": h["error_mm"],
             "plane_error_mm": h["plane_error_mm"], "sigma_mm": h["sigma_mm"], "localized": h["localized"]}
            for h in rep["holes"]]


def summarize(rows: list[dict]) -> dict:
    ok = [r for r in rows if r.get("localized") and np.isfinite(r["sigma_mm"])]
    if not ok:
        return {"n": 0, "failed": len(rows)}
    z = np.array([r["plane_error_mm"] / r["sigma_mm"] for r in ok])
    return {"n": len(ok), "failed": sum(1 for r in rows if "failed" in r),
            "error_mean_mm": float(np.mean([r["plane_error_mm"] for r in ok])),
            "error_max_mm": float(np.max([r["plane_error_mm"] for r in ok])),
            "sigma_mean_mm": float(np.mean([r["sigma_mm"] for r in ok])),
            **{f"within_{k}sigma": float(np.mean(z < k)) for k in (1, 2, 3)}, "z_max": float(z.max()),
            "rim": sum(r["source"] == "rim" for r in ok)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--worlds", nargs="+", default=["nominal", "hard"], choices=["nominal", "hard"])
    ap.add_argument("--workpiece", default="panel")
    ap.add_argument("--seed", type=int, default=0, help="first scene seed")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="a localize-cell setting")
    args = ap.parse_args()
    sets = dict(map(parse_set, args.set))  # FIELD=VALUE, the value as YAML (as peghole's own --set)
    info = provenance(ROOT)
    t0 = time.perf_counter()
    rows: list[dict] = []
    for w in args.worlds:
        hard = {"perception.preprocess.table_plane": "fitted"} if w == "hard" else {}  # as benchmarks/cycle.py
        for k in range(args.trials):
            rows += run(w, args.seed + k, args.workpiece, hard | sets)
            print(f"  {w} seed {args.seed + k}: " + ", ".join(
                f"{r['hole']} {r['plane_error_mm']:.2f}/{r['sigma_mm']:.2f} mm" if "hole" in r else r["failed"][:80]
                for r in rows if r["world"] == w and r["seed"] == args.seed + k), flush=True)
    wall = time.perf_counter() - t0
    print(f"\n{args.workpiece}, {args.trials} scans per world in {wall:.0f} s, commit {info['commit']}, load "
          f"{info['loadavg_start'][0]:.1f} -> {os.getloadavg()[0]:.1f}")
    print(f"{'world':>8} {'holes':>5} {'rim':>4} {'error mean/max':>15} {'sigma mean':>10} {'<1σ':>6} {'<2σ':>6} "
          f"{'<3σ':>6} {'max e/σ':>7}")
    print(f"{'Gauss':>8} {'':>5} {'':>4} {'':>15} {'':>10} " + " ".join(f"{100 * GAUSS_2D[k]:>5.1f}%" for k in (1, 2, 3)))
    table = {}
    for w in args.worlds:
        s = table[w] = summarize([r for r in rows if r["world"] == w])
        if not s["n"]:
            print(f"{w:>8} nothing localized")
            continue
        print(f"{w:>8} {s['n']:>5} {s['rim']:>4} {s['error_mean_mm']:>7.2f} / {s['error_max_mm']:<5.2f} "
              f"{s['sigma_mean_mm']:>8.2f}mm " + " ".join(f"{100 * s[f'within_{k}sigma']:>5.1f}%" for k in (1, 2, 3))
              + f" {s['z_max']:>7.2f}" + (f"  ({s['failed']} scans failed)" if s["failed"] else ""))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory {peak:.0f} MB")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"summary": table, "holes": rows, "wall_s": wall, "args": vars(args),
                                         "machine": info | {"loadavg_end": os.getloadavg()}, "peak_rss_mb": peak},
                                        indent=1, default=str))


if __name__ == "__main__":
    main()
