"""One compliant insertion through the Python API: the insert cell of the registry, a hole whose
estimate is 2 mm and 1° off, the spiral search; prints the outcome in the one result schema.

    python examples/one_insertion.py [--seed 0] [--pattern spiral|lissajous]
"""

from __future__ import annotations

import argparse
import json

from peghole.cell.registry import load
from peghole.cell.report import build_report


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pattern", default="spiral", choices=["spiral", "lissajous"])
    a = ap.parse_args()
    cell = load("insert")
    cfg = cell.configure(options={"--workpiece": "plate", "--hole": "p2", "--position-error-mm": 2.0,
                                  "--axis-error-deg": 1.0, "--pattern": a.pattern},
                         sets={"start": "above", "record": False})  # start 60 mm above the estimate
    result = cell.run(cfg, a.seed)
    report = build_report(cell, result, a.seed).to_json()
    (hole,) = report["holes"]
    print(json.dumps({k: hole[k] for k in ("name", "inserted", "search_s", "failure_reason")}))
    print(f"depth {hole['extra']['depth_mm']:.2f} mm, peak force {hole['extra']['peak_force_n']:.1f} N")
    return 0 if report["success"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
