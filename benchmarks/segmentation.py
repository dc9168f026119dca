"""Segmentation benchmark (seed 002 Table 1): Acc / Dice (eq. 9-10) on one test split for every
shipped net — ours (the improved U-net with AFFM), the plain U-net, and the seed's comparison
networks Attention U-Net (Oktay), R2U-Net and DeepLabV3+ — all trained the same way (50 epochs,
focal loss, Adam 1e-3, batch 4, on ``peghole dataset segmentation --n 500`` seed 0), and the
geometric baseline; CPU ms per image (batch 1, input preparation included, torch threads as
given), median and p95 over the split; the seed's own Table 1 beside them.

    python benchmarks/segmentation.py --data DIR [--threads 1] [--repeats 3] [--json FILE] [--nets a,b]

DIR comes from ``peghole dataset segmentation --n 500 --out DIR`` (seed 0 by default). The seed's
figures are from real, cluttered Neutrik plug images; ours are from the synthetic structured-
light scenes of ``perception/segment/scene.py`` — the same data for every row here, not the
seed's data.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import numpy as np

import cpu_clock

# seed 002, Table 1 (Acc, Dice): real Neutrik plug depth images
SEED_TABLE1 = {"unet": (0.921, 0.813), "oktay_attention_unet": (0.933, 0.825), "r2unet": (0.937, 0.831),
               "deeplabv3plus": (0.944, 0.843), "attention_unet": (0.961, 0.876)}
LABELS = {"attention_unet": "ours (improved U-net, AFFM)", "unet": "U-net", "oktay_attention_unet": "Attention U-Net",
          "r2unet": "R2U-Net", "deeplabv3plus": "DeepLab V3+", "geometric": "geometric (plane + DBSCAN)"}


def evaluate(kinds: list[str], split: dict, K, threads: int, repeats: int) -> dict:
    """Every net on every image, the nets taken in turn per image (round robin, ``repeats`` times),
    so a change in the machine's speed during the run (a shared VM's) falls on every net alike."""
    from peghole.errors import PerceptionError
    from peghole.perception.segment.metrics import scores
    from peghole.perception.segment.predict import load_segmenter

    segs, rows = {}, {}
    for kind in kinds:
        try:
            segs[kind] = load_segmenter(kind, None, K, threads=threads)
            segs[kind].segment(split["depth"][0])  # warm-up
        except PerceptionError as e:
            rows[kind] = {"error": str(e)}
    preds = {k: [] for k in segs}
    ms = {k: [] for k in segs}
    cpu = dict.fromkeys(segs, 0.0)
    for rep in range(repeats):
        for d in split["depth"]:
            for kind, seg in segs.items():
                t0, c0 = time.perf_counter(), time.process_time()
                mask = seg.segment(d)
                ms[kind].append((time.perf_counter() - t0) * 1e3)
                cpu[kind] += time.process_time() - c0
                if rep == 0:
                    preds[kind].append(mask)
    for kind, seg in segs.items():
        r = scores(np.array(preds[kind]), split["label"] > 0)
        r.update(ms_median=float(np.median(ms[kind])), ms_p95=float(np.percentile(ms[kind], 95)),
                 cpu_ms_mean=cpu[kind] / len(ms[kind]) * 1e3)
        ck = getattr(seg, "checkpoint", None)
        if ck:
            r.update(epochs=ck["config"]["epochs"], params=int(sum(p.numel() for p in seg.model.parameters())),
                     train_s=ck.get("train_s"))
        rows[kind] = r
    return {k: rows[k] for k in kinds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--split", default="test")
    ap.add_argument("--nets", default="attention_unet,unet,oktay_attention_unet,r2unet,deeplabv3plus,geometric")
    ap.add_argument("--repeats", type=int, default=3, help="timing passes over the split (the first scores)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()

    from peghole.perception.segment.dataset import load_meta, load_split
    from peghole.sensors.camera import Intrinsics

    load0, wall0 = os.getloadavg(), time.perf_counter()
    s = load_split(a.data, a.split)
    K = Intrinsics(**load_meta(a.data)["intrinsics"])
    rows = evaluate(a.nets.split(","), s, K, a.threads, a.repeats)
    print(f"{a.split} split of {a.data}: {len(s['depth'])} images {s['depth'].shape[2]}x{s['depth'].shape[1]}, "
          f"torch threads {a.threads}")
    base = rows.get("unet", {}).get("ms_median")
    print(f"{'method':28s} {'Acc':>7s} {'Dice':>7s} {'Dice/img':>9s} {'min':>6s} {'ms med':>7s} {'ms p95':>7s} "
          f"{'x U-net':>7s} {'params':>8s} {'epochs':>6s} | seed Table 1 Acc / Dice")
    for kind, r in rows.items():
        seed = SEED_TABLE1.get(kind)
        seed_txt = f"{seed[0]:.3f} / {seed[1]:.3f}" if seed else "-"
        if "error" in r:
            print(f"{LABELS.get(kind, kind):28s} {r['error']}")
            continue
        print(f"{LABELS.get(kind, kind):28s} {r['accuracy']:7.4f} {r['dice']:7.4f} {r['dice_mean_per_image']:9.4f} "
              f"{r['dice_min']:6.3f} {r['ms_median']:7.1f} {r['ms_p95']:7.1f} "
              f"{r['ms_median'] / base if base else float('nan'):7.2f} {r.get('params', 0):8d} "
              f"{r.get('epochs', '-')!s:>6s} | {seed_txt}")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print("the seed's figures are on its real plug images; every other row is on this synthetic split; ms: "
          f"segment() per image incl. input preparation, the nets in turn on each image, {a.repeats} passes")
    print(f"peak RSS {rss:.0f} MB, load average {load0[0]:.2f} -> {os.getloadavg()[0]:.2f}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"argv": vars(a) | {"data": str(a.data), "json": str(a.json)}, **cpu_clock.machine(),
                                      "wall_s": time.perf_counter() - wall0, "load_average": [load0, os.getloadavg()],
                                      "peak_rss_mib": rss, "seed_table1": SEED_TABLE1, "results": rows},
                                     indent=1, default=float))


if __name__ == "__main__":
    cpu_clock.report_at_exit()
    main()
