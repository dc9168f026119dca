"""Segmentation benchmark (seed 002 Table 1): Acc / Dice (eq. 9-10) on the same test split for
the attention U-net and the plain U-net (both shipped, trained the same way: 25 epochs, focal
loss, Adam 1e-3, batch 4, on ``peghole dataset segmentation --n 500`` seed 0) and the
geometric baseline, with CPU ms per image (batch 1, input preparation included, torch threads
as given).

    python benchmarks/segmentation.py --data DIR [--unet PATH] [--threads 1]

DIR comes from ``peghole dataset segmentation --n 500 --out DIR`` (seed 0 by default).
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--model", type=Path, default=None, help="attention U-net checkpoint (default: shipped)")
    ap.add_argument("--unet", type=Path, default=None, help="plain U-net checkpoint (default: shipped)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--split", default="test")
    a = ap.parse_args()

    from peghole.errors import PerceptionError
    from peghole.perception.segment.dataset import load_meta, load_split
    from peghole.perception.segment.metrics import scores
    from peghole.perception.segment.predict import load_segmenter
    from peghole.sensors.camera import Intrinsics

    s = load_split(a.data, a.split)
    K = Intrinsics(**load_meta(a.data)["intrinsics"])
    rows = []
    for kind, path in (("attention_unet", a.model), ("unet", a.unet), ("geometric", None)):
        try:
            seg = load_segmenter(kind, path, K, threads=a.threads)
        except PerceptionError as e:
            rows.append((kind, None, str(e)))
            continue
        seg.segment(s["depth"][0])
        preds, t = [], 0.0
        for d in s["depth"]:
            t0 = time.perf_counter()
            preds.append(seg.segment(d))
            t += time.perf_counter() - t0
        r = scores(np.array(preds), s["label"] > 0)
        r["ms"] = t / len(preds) * 1e3
        ck = getattr(seg, "checkpoint", None)
        note = f"{ck['config']['epochs']} epochs, {sum(v.numel() for v in ck['state_dict'].values())} params" if ck else "no training"
        rows.append((kind, r, note))
    print(f"test split of {a.data}: {len(s['depth'])} images {s['depth'].shape[2]}x{s['depth'].shape[1]}, "
          f"torch threads {a.threads}")
    print(f"{'method':16s} {'Acc':>7s} {'Dice':>7s} {'Dice/img':>9s} {'min':>6s} {'ms/img':>7s}  note")
    for kind, r, note in rows:
        if r is None:
            print(f"{kind:16s} {'-':>7s} {'-':>7s} {'-':>9s} {'-':>6s} {'-':>7s}  {note}")
        else:
            print(f"{kind:16s} {r['accuracy']:7.4f} {r['dice']:7.4f} {r['dice_mean_per_image']:9.4f} {r['dice_min']:6.3f} "
                  f"{r['ms']:7.1f}  {note}")
    print("seed 002 Table 1: U-net 0.921 / 0.813, Attention U-Net 0.933 / 0.825, improved U-net 0.961 / 0.876")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    main()
