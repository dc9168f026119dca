"""A small campaign on Ray through the Python API: localize trials of the plate (each its own
random placement, light and fabrication), two at a time on a local Ray cluster (start one with
`ray start --head` and pass --address auto to use it), then the summary and report.html.

    python examples/campaign_on_ray.py [--trials 4] [--out DIR] [--address ADDRESS]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--address", default=None, help="a Ray cluster's address (default: a local one)")
    a = ap.parse_args()

    from peghole.campaign.config import CampaignConfig
    from peghole.campaign.report import summarize
    from peghole.campaign.runner import run_campaign
    from peghole.config import load_config

    cfg = load_config(Path(__file__).parent / "jobs" / "campaign_localize_plate.yaml", CampaignConfig)
    cfg = cfg.model_copy(update={"trials": a.trials})
    out = a.out or Path(tempfile.mkdtemp(prefix="peghole-campaign-"))
    records = run_campaign(cfg, out, workers=2, backend="ray", ray_address=a.address)
    s = summarize(records)
    print(f"{s['trials']} trials: {s['holes_succeeded']}/{s['holes']} holes localized; "
          f"position error mean {s['position_error_mm']['mean']:.2f} mm; report {out / 'report.html'}")
    return 0 if s["holes_succeeded"] == s["holes"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
