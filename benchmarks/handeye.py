"""Hand–eye benchmark: simulated sessions with corrupted samples, and the real rct data set.

Part 1 (simulation) — for each seed and mount: M = 20 poses planned on the FR3, images rendered
from the *true* mount (nominal + 3 mm / 0.3°), intrinsics calibrated from the same images, 10–20 %
of the samples corrupted (a robot pose off by 2–6 mm / 0.5–2°, or an image taken while the arm
still moves: displaced and motion-blurred). Every method with and without seed 002's filtering:
error of X against the true mount, E (eq. 3), the point-to-point error (Fig. 15–16) of the
chosen result on 5 check views, and which samples the filter removed.

Part 2 (real data) — ROS-Industrial's eye-in-hand "test_set_10x10": intrinsics RMS, every
method's E and PnP agreement, the chain reprojection RMS, and the dot pitch (25.4 vs 20 mm).

    python benchmarks/handeye.py                        # 20 seeds, both mounts, + real data
    python benchmarks/handeye.py --seeds 5 --mounts in-hand --workers 2
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peghole.calibration import handeye as he  # noqa: E402

TARGET_T_MM, TARGET_R_DEG, TARGET_E_MM = 0.3, 0.05, 0.08


def one_trial(args: tuple[str, int]) -> dict:
    """One simulated session; returns plain numbers."""
    mount, seed = args
    from peghole.calibration.sim import SimCalibrationConfig, calibrate_in_sim

    rng = np.random.default_rng(seed)
    frac = float(rng.choice([0.10, 0.15, 0.20]))
    cfg = SimCalibrationConfig(mount=mount, corrupt_fraction=frac)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rep, data, truth = calibrate_in_sim(cfg, rng)
    out = {"mount": mount, "seed": seed, "time_s": time.perf_counter() - t0, "corrupted": sorted(data.corrupted),
           "removed": list(rep.removed), "method": rep.method, "E_mm": rep.E_m * 1e3,
           "t_mm": truth["translation_error_mm"], "r_deg": truth["rotation_error_deg"],
           "p2p_mm": truth.get("point_to_point_error_mm", {}).get("mean", np.nan), "methods": {}}
    for m, r in rep.methods.items():
        t = truth["methods"][m]
        out["methods"][m] = {"t_raw": t["translation_error_mm"], "r_raw": t["rotation_error_deg"],
                             "t_f": t["filtered_translation_error_mm"], "r_f": t["filtered_rotation_error_deg"],
                             "E_raw": r.E_m * 1e3, "E_f": r.E_filtered_m * 1e3,
                             "caught": len(set(r.removed) & set(data.corrupted)),
                             "false": len(set(r.removed) - set(data.corrupted))}
    return out


def stats(x) -> str:
    x = np.asarray(x, float)
    return f"{np.median(x):7.3f} {np.percentile(x, 90):7.3f} {x.max():7.3f}"


def simulation(mounts: list[str], seeds: int, seed0: int, workers: int) -> bool:
    jobs = [(m, seed0 + k) for m in mounts for k in range(seeds)]
    t0 = time.perf_counter()
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            res = list(ex.map(one_trial, jobs))
    else:
        res = [one_trial(j) for j in jobs]
    wall = time.perf_counter() - t0
    ok_all = True
    for mount in mounts:
        rs = [r for r in res if r["mount"] == mount]
        n_bad = sum(len(r["corrupted"]) for r in rs)
        print(f"\n## simulation, {mount}: {len(rs)} seeds x M = 20 poses, {n_bad} corrupted samples in all "
              f"({n_bad / (20 * len(rs)):.0%}); nominal CAD mount is 3.00 mm / 0.300° off")
        print("columns: median / 90th percentile / max over seeds; 'caught' = corrupted samples removed, "
              "'false' = good samples removed (totals)")
        print(f"{'method':<11} {'t raw mm':>23} {'t filt mm':>23} {'r raw deg':>23} {'r filt deg':>23} "
              f"{'E raw mm':>23} {'E filt mm':>23} {'caught':>7} {'false':>6}")
        for m in he.METHODS:
            g = lambda k: [r["methods"][m][k] for r in rs]  # noqa: E731
            print(f"{m:<11} {stats(g('t_raw'))} {stats(g('t_f'))} {stats(g('r_raw'))} {stats(g('r_f'))} "
                  f"{stats(g('E_raw'))} {stats(g('E_f'))} {sum(g('caught')):>4}/{n_bad:<2} {sum(g('false')):>6}")
        t, r, E = [x["t_mm"] for x in rs], [x["r_deg"] for x in rs], [x["E_mm"] for x in rs]
        caught = sum(len(set(x["removed"]) & set(x["corrupted"])) for x in rs)
        false = sum(len(set(x["removed"]) - set(x["corrupted"])) for x in rs)
        print(f"{'auto':<11} {'':>23} {stats(t)} {'':>23} {stats(r)} {'':>23} {stats(E)} {caught:>4}/{n_bad:<2} {false:>6}")
        picks = {}
        for x in rs:
            picks[x["method"]] = picks.get(x["method"], 0) + 1
        print(f"auto picked: {picks}; point-to-point error (5 check views, mean per seed): "
              f"{stats([x['p2p_mm'] for x in rs])} mm")
        meet = [x["t_mm"] <= TARGET_T_MM and x["r_deg"] <= TARGET_R_DEG and x["E_mm"] <= TARGET_E_MM for x in rs]
        print(f"targets (t <= {TARGET_T_MM} mm, r <= {TARGET_R_DEG}°, E <= {TARGET_E_MM} mm, auto with filtering): "
              f"met in {sum(meet)}/{len(rs)} seeds; worst t {max(t):.3f} mm, worst r {max(r):.4f}°, "
              f"worst E {max(E):.3f} mm")
        ok_all &= all(meet)
    print(f"\n({len(jobs)} sessions in {wall:.0f} s wall on {workers} worker(s), "
          f"{np.mean([r['time_s'] for r in res]):.1f} s per session)")
    return ok_all


def real_data() -> None:
    from peghole import spatial
    from peghole.calibration import io
    from peghole.calibration.pipeline import check_target_scale, hand_eye_at_pitches, pnp_agreement

    env = os.environ.get("PEGHOLE_REAL_DATA")
    root = Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
    path = root / "rct_handeye_10x10"
    print(f"\n## real data: {path}")
    if not (path / "cal_data.yaml").is_file():
        print("   not found (set PEGHOLE_REAL_DATA)")
        return
    imgs, poses, target = io.load_rct(path)
    reps = hand_eye_at_pitches(imgs, poses, target, (0.0254, 0.020), (640, 480))
    rep = reps[0.0254]
    intr = rep.intrinsics
    K = intr.intrinsics
    print(f"{len(rep.names)}/{len(imgs)} photos with the 10x10 grid and its origin dot; intrinsics (k1 k2 k3): "
          f"fx {K.fx:.1f} fy {K.fy:.1f} cx {K.cx:.1f} cy {K.cy:.1f} px, k = {np.round(intr.dist[[0, 1, 4]], 4).tolist()}, "
          f"reprojection RMS {intr.rms_px:.3f} px (worst view {max(intr.view_rms_px.values()):.3f} px; "
          f"upstream accepts < 1.5, aim < 0.5)")
    print(f"{'method':<11} {'E mm @25.4':>11} {'E filt':>8} {'removed':>8} {'PnP mm':>8} {'PnP deg':>8} "
          f"{'E mm @20':>9} {'PnP mm @20':>11}")
    for m in he.METHODS:
        row = []
        for pitch in (0.0254, 0.020):
            r = reps[pitch].methods[m]
            chain = he.chain_target_poses(r.filtered.X, r.filtered.Y, reps[pitch].T_base_flange, "in-hand")
            d = np.array([spatial.pose_error(a, b) for a, b in zip(chain, reps[pitch].T_cam_target)])
            row.append((r, d[:, 0].mean() * 1e3, np.degrees(d[:, 1].mean())))
        (r25, p25, a25), (r20, p20, _) = row
        print(f"{m:<11} {r25.E_m * 1e3:11.2f} {r25.E_filtered_m * 1e3:8.2f} {len(r25.removed):8d} {p25:8.1f} {a25:8.2f} "
              f"{r20.E_m * 1e3:9.2f} {p20:11.1f}")
    t, a, _ = pnp_agreement(rep)
    print(f"chosen ({rep.method}): E {rep.E_m * 1e3:.2f} mm, chain vs per-image PnP {t * 1e3:.1f} mm / "
          f"{np.degrees(a):.2f}° "
          "mean (upstream accepts < 20 mm / 3°, aim < 5 mm / 1°)")
    for pitch in (0.0254, 0.020):
        s = check_target_scale(reps[pitch])
        print(f"start from pitch {pitch * 1e3:.1f} mm: fitted scale {s.scale:.4f} ± {s.scale_std:.4f} -> pitch "
              f"{pitch * s.scale * 1e3:.2f} mm; chain reprojection RMS {s.rms_px:.2f} px (2-D), "
              f"{s.rms_px / np.sqrt(2):.2f} px per coordinate")
    print("pitch: 25.4 mm (the config), not the 20 mm printed on the target — at 20 mm E is "
          f"{reps[0.020].E_m / rep.E_m:.1f}x larger (the loop does not close), and the robot's translations fit "
          "the same ~24.8 mm from either start (-2.3 % of 25.4: a print scaled to fit, or focal length/scale coupling)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--seed0", type=int, default=1000)
    ap.add_argument("--mounts", nargs="+", default=["in-hand", "to-hand"], choices=["in-hand", "to-hand"])
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--no-real", action="store_true")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    ok = simulation(a.mounts, a.seeds, a.seed0, a.workers) if a.seeds > 0 else True
    if not a.no_real:
        real_data()
    print("\nall simulation targets met" if ok else "\nsome simulation targets missed (see above)")


if __name__ == "__main__":
    main()
