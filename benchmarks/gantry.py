"""The gantry cell over many randomized trials (issue 7): insertion success, position / angle
error of every object, matching time per image, peak memory.

    .venv/bin/python benchmarks/gantry.py [--trials 50] [--first-seed 0] [--renderer raycast|mujoco]

Each trial is ``peghole run --cell gantry --seed N`` (``run_gantry``): a new random layout of
four pegs and four holes (round, square, hex, keyed) at random yaws, new brightness / noise,
both cameras' images, the full 360° search, seed 001's steps (i)-(v) in MuJoCo. Angle errors are
modulo each shape's symmetry (round: undefined, left out). The plain cross-correlation baseline
of the seed is in ``benchmarks/template.py`` (same images, same matcher, ratios).
Targets: insertions ≥ 99 % over ≥ 50 trials, position ≤ 0.2 mm (world) and ≤ 0.3 px, angle ≤ 0.3°,
≤ 50 ms per image.
"""

from __future__ import annotations

import argparse
import resource
import time
import warnings

import numpy as np

from peghole.cell.registry import load


def main(trials: int, first_seed: int, renderer: str = "raycast") -> None:
    rows, pegs, tm, tcpu, wall = [], [], [], [], []
    t0 = time.perf_counter()
    for seed in range(first_seed, first_seed + trials):
        cell = load("gantry")  # `peghole run --cell gantry`
        rep = cell.run(cell.configure(options={"--renderer": renderer}), seed)
        rows += [dict(o, seed=seed) for o in rep["objects"]]
        pegs += [dict(p, seed=seed) for p in rep["pegs"]]
        tm.append(rep["match_time_s"])
        tcpu.append(rep["match_cpu_s"])
        wall.append(rep["wall_s"])
    found = [o for o in rows if o["found"]]
    pos = np.array([o["position_error_mm"] for o in found])
    px = np.array([o["px_error"] for o in found])
    ins = np.array([p["inserted"] for p in pegs])

    def stats(a: np.ndarray) -> str:
        return f"{a.mean():.3f} | {np.percentile(a, 95):.3f} | {a.max():.3f}" if len(a) else "- | - | -"

    print(f"\n## Gantry cell ({renderer} camera images): {trials} trials (seeds {first_seed}..{first_seed + trials - 1}) x 4 pegs, "
          f"{time.perf_counter() - t0:.0f} s")
    print(f"insertions: {int(ins.sum())}/{len(ins)} = {100 * ins.mean():.1f} %   (target ≥ 99 %)")
    print(f"objects found: {len(found)}/{len(rows)}")
    print("\n| quantity | mean | p95 | max | target |")
    print("|---|---|---|---|---|")
    print(f"| position error, world mm (all objects) | {stats(pos)} | ≤ 0.2 |")
    print(f"| position error, px (undistorted top image) | {stats(px)} | ≤ 0.3 |")
    for shape in ("square", "hex", "keyed"):
        for kind in ("peg", "hole"):
            a = np.array([o["angle_error_deg"] for o in found if o["name"] == f"{kind}_{shape}"])
            print(f"| angle error, deg, {kind} {shape} (mod {dict(square=90, hex=60, keyed=360)[shape]}°) | {stats(a)} | ≤ 0.3 |")
    ang = np.array([o["angle_error_deg"] for o in found if o["angle_defined"]])
    print(f"| angle error, deg, all with an angle | {stats(ang)} | ≤ 0.3 |")
    print(f"| matching time per image (8 templates, 360°), wall ms | {stats(1e3 * np.array(tm))} | ≤ 50 |")
    print(f"| matching time per image, process CPU ms | {stats(1e3 * np.array(tcpu))} | |")
    print(f"| wall time per trial, s | {stats(np.array(wall[1:] or wall))} | |")
    bad = [p for p in pegs if not p["inserted"]]
    for p in bad:
        print(f"not inserted: seed {p['seed']} peg {p['shape']}: depth {p.get('depth_mm', float('nan')):.2f} mm "
              f"{p['error'] or ''}")
    print(f"\npeak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--renderer", choices=("raycast", "mujoco"), default="raycast",
                    help="mujoco: MuJoCo's OpenGL renderer through EGL (templates learned from its images too)")
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    main(a.trials, a.first_seed, a.renderer)
