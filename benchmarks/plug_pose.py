"""Pose and assembly benchmark of the plug cell (seed 002 Table 2 and sec. 4.2).

For the scenes of the data set's test split (scene i re-rendered at the full 1280 x 1024
sensor resolution), segment with the shipped attention U-net, then estimate B's pose with
Open3D's RANSAC + ICP (the default) and with our SAC-IA + ICP on the same points; print
translation / rotation errors (camera frame), the share within 0.5 mm / 0.5 deg, the coarse
stage's own error (before the ICPs and symmetry hops), retries, and times per stage with the
time ratio to SAC-IA. With ``--assembly N``, run N whole cycles (``run_plug``, one
simulated eye-to-hand calibration shared by all: the cell is calibrated once) and print the
success rate.

With ``--noise d435|tof`` (issue #22) the scenes are rendered with a real sensor's depth noise
instead of the cell's structured light (``none``; sensors/plug_sensor.py: the D435 at its own
675 px focal length, the SICK ToF figures; the pose sees every 3rd pixel, the D435's pitch) and
``--world hard`` adds the D435's artifacts. Beside RANSAC and SAC-IA (ours) the seed's pipeline
as published runs on the same points (``seed``: SOR eq. 5 two-sided 1 sigma on the raw points,
voxel grid, FPFH, SAC-IA, point-to-point ICP eq. 8). ``--pipeline`` picks the one the assembly
cycles use; they count the keyed plugs inserted with the key aligned (rib within 2.5 deg of the
slot, ``plug_job.KEY_ALIGNED_DEG``).

    python benchmarks/plug_pose.py --scenes 20 [--noise none|d435|tof] [--world nominal|hard]
        [--assembly 50] [--pipeline ours|seed] [--seed 0] [--json PATH]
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peghole.campaign.execute import provenance  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--first", type=int, default=450, help="first scene index (450 = the test split of 500)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--assembly", type=int, default=0)
    ap.add_argument("--segmenter", default="attention_unet")
    ap.add_argument("--noise", choices=("none", "d435", "tof"), default="none",
                    help="none: the cell's structured light; d435 / tof: a real sensor's noise")
    ap.add_argument("--world", choices=("nominal", "hard"), default="nominal", help="hard: the D435's artifacts too")
    ap.add_argument("--pipeline", choices=("ours", "seed"), default="ours", help="the pose pipeline of the assembly")
    ap.add_argument("--mask", choices=("segmenter", "truth"), default="segmenter",
                    help="truth: B's true mask (the pose alone, without the segmenter's errors)")
    ap.add_argument("--json", type=Path, help="write every scene, cycle and the summary here")
    a = ap.parse_args()

    from peghole import spatial
    from peghole.perception.plug_pose import PoseConfig, estimate_pose, table_plane_in_camera
    from peghole.perception.segment.dataset import render_sample
    from peghole.perception.segment.predict import load_segmenter, segment_full
    from peghole.perception.segment.scene import PlugSceneConfig
    from peghole.sensors.camera import points_from_depth

    from peghole.perception.segment.metrics import confusion, dice
    from peghole.sensors.plug_sensor import PlugSensorConfig, on_stride

    info = provenance(Path(__file__).resolve().parents[1])
    w0 = time.perf_counter()
    sensor = PlugSensorConfig(noise="structured_light" if a.noise == "none" else a.noise, world=a.world)
    cfg = PlugSceneConfig(sensor=sensor)
    K = cfg.camera.intrinsics()
    seg = load_segmenter(a.segmenter, None, cfg.camera.intrinsics(8))
    configs = {"ransac": PoseConfig(method="ransac"), "sac_ia": PoseConfig(method="sac_ia"),
               "seed": PoseConfig(pipeline="seed")}
    res = {m: [] for m in configs}
    stages = {m: [] for m in res}
    seg_ms, dices, n_pts = [], [], []
    for i in range(a.first, a.first + a.scenes):
        depth, label, T_cam_part, _ = render_sample(cfg, a.seed, i, 1)
        t0 = time.perf_counter()
        mask = segment_full(seg, depth, 8)
        seg_ms.append((time.perf_counter() - t0) * 1e3)
        dices.append(dice(*confusion(mask, label > 0)))
        if a.mask == "truth":
            mask = (label > 0) & (depth > 0)
        # the pose sees every n-th pixel (the sensor's density, sensors/plug_sensor.py)
        pts, idx = points_from_depth(np.where(on_stride(depth.shape, sensor.stride()), depth, 0.0), K)
        P = pts[mask.ravel()[idx]]
        n_pts.append(len(P))
        for m in res:
            t0 = time.perf_counter()
            try:
                r = estimate_pose(P, configs[m], table_plane_cam=table_plane_in_camera(cfg.T_base_cam()))
                dt = time.perf_counter() - t0
                et, er = spatial.pose_error(T_cam_part, r.T_cam_part)
                ec, erc = spatial.pose_error(T_cam_part, r.T_cam_part_coarse)
                res[m].append((et * 1e3, np.degrees(er), dt, ec * 1e3, np.degrees(erc), r.n_points.get("retries", 0)))
                stages[m].append([r.timings_s[k] for k in ("preprocess", "features", "coarse", "icp")])
            except Exception as e:  # noqa: BLE001 - count it as a failure
                res[m].append((np.inf, np.inf, time.perf_counter() - t0, np.inf, np.inf, 0))
                print(f"scene {i} {m}: {e}")
    print(f"{a.scenes} test scenes (1280x1024, noise {a.noise}, world {a.world}, mask {a.mask}, pose on every {sensor.stride()}. "
          f"pixel: {np.mean(n_pts):.0f} segmented points on B mean), segmenter {a.segmenter} "
          f"({np.mean(seg_ms):.1f} ms/image incl. sampling and upsampling, full-resolution Dice {np.mean(dices):.3f} "
          f"mean / {np.min(dices):.3f} min)")
    print(f"{'coarse method':14s} {'trans mean/med/max (mm)':>26s} {'rot mean/med/max (deg)':>25s} "
          f"{'<=0.5mm&0.5deg':>15s} {'time mean/max (s)':>18s} {'vs sac_ia':>9s} {'coarse-only ok':>14s} "
          f"{'flips>90deg':>11s} {'retries':>7s}")
    t_ref = np.mean(np.array(res["sac_ia"])[:, 2])
    summary = {}
    for m, v in res.items():
        v = np.array(v)
        fin = np.isfinite(v[:, 0])
        summary[m] = {"translation_mean_mm": float(v[fin, 0].mean()) if fin.any() else None,
                      "translation_max_mm": float(v[:, 0].max()), "rotation_mean_deg": float(v[fin, 1].mean()) if fin.any() else None,
                      "rotation_max_deg": float(v[:, 1].max()), "within_0p5": float(np.mean((v[:, 0] <= 0.5) & (v[:, 1] <= 0.5))),
                      "time_mean_s": float(v[:, 2].mean()), "failed": int((~fin).sum())}
        ok = np.mean((v[:, 0] <= 0.5) & (v[:, 1] <= 0.5))
        ok_coarse = np.mean((v[:, 3] <= 5.0) & (v[:, 4] <= 10.0))  # within the coarse ICP's reach
        print(f"{m:14s} {v[:,0].mean():8.3f} {np.median(v[:,0]):8.3f} {v[:,0].max():8.3f} "
              f"{v[:,1].mean():8.3f} {np.median(v[:,1]):7.3f} {v[:,1].max():8.3f} {ok:15.2%} "
              f"{v[:,2].mean():8.2f} {v[:,2].max():8.2f} {v[:,2].mean() / t_ref:9.2f} {ok_coarse:14.0%} "
              f"{int(np.sum(v[:, 4] > 90)):11d} {int(v[:, 5].sum()):7d}")
    print("coarse-only ok: the coarse stage's own result within 5 mm / 10 deg; flips: coarse result > 90 deg off "
          "(the symmetry hops and the coarse ICP recover those)")
    for m, st in stages.items():
        if st:
            st = np.mean(st, axis=0)
            print(f"{m} time per stage (mean s): preprocess {st[0]:.3f}, features {st[1]:.3f}, coarse {st[2]:.3f}, "
                  f"icp {st[3]:.3f}")
    print("seed 002 Table 2 (its method, real camera): 1.19 mm, 1.27 deg, 7.5 s")
    cycles = []
    if a.assembly:
        from peghole.cell.plug_job import KEY_ALIGNED_DEG, PlugJob, believed_camera, run_plug
        from peghole.perception.plug_pose import PoseConfig as _PC

        job0 = PlugJob(seed=a.seed)
        T_bel, cal = believed_camera(job0, np.random.default_rng(a.seed))
        print(f"eye-to-hand calibration (simulated session): camera off by {cal['camera_translation_error_mm']:.3f} mm / "
              f"{cal['camera_rotation_error_deg']:.4f} deg")
        ok, aligned, hole_err, key_err, walls, fails = 0, 0, [], [], [], []
        for k in range(a.assembly):
            t0 = time.perf_counter()
            try:
                job = PlugJob(seed=1000 + k, segmenter=a.segmenter, scene=cfg, pose=_PC(pipeline=a.pipeline))
                rep = run_plug(job, segmenter=seg, T_base_cam_believed=T_bel)
                ins = rep["insertion"]
                ok += bool(rep["success"])
                aligned += bool(ins["key_aligned"])
                hole_err.append(rep["hole_error_mm"])
                key_err.append(rep["key_error_deg"])
                cycles.append({"seed": 1000 + k, "success": rep["success"], "key_aligned": ins["key_aligned"],
                               "key_misalignment_deg": ins["key_misalignment_deg"], "hole_error_mm": rep["hole_error_mm"],
                               "key_error_deg": rep["key_error_deg"], "pose_translation_error_mm": rep["pose_translation_error_mm"],
                               "pose_rotation_error_deg": rep["pose_rotation_error_deg"], "failure": ins["failure_reason"]})
                if not ins["key_aligned"]:
                    fails.append((1000 + k, f"{ins['failure_reason']} (key estimate {rep['key_error_deg']:.2f} deg off, "
                                            f"rib {ins['key_misalignment_deg']:+.2f} deg from the slot)"))
            except Exception as e:  # noqa: BLE001
                fails.append((1000 + k, str(e)))
                cycles.append({"seed": 1000 + k, "success": False, "key_aligned": False, "failure": str(e)})
            walls.append(time.perf_counter() - t0)
        print(f"assembly ({a.pipeline} pipeline, keyed plugs): {ok}/{a.assembly} inserted, {aligned}/{a.assembly} with "
              f"the key aligned (rib within {KEY_ALIGNED_DEG} deg: {aligned / a.assembly:.1%}); bore error mean "
              f"{np.mean(hole_err):.3f} / max {np.max(hole_err):.3f} mm, key estimate error mean {np.mean(key_err):.3f} / "
              f"max {np.max(key_err):.3f} deg (base frame); {np.mean(walls):.1f} s per cycle")
        for sd, f in fails:
            print(f"  seed {sd}: {f}")
        summary["assembly"] = {"pipeline": a.pipeline, "n": a.assembly, "inserted": ok, "key_aligned": aligned,
                               "hole_error_mean_mm": float(np.mean(hole_err)) if hole_err else None,
                               "key_error_mean_deg": float(np.mean(key_err)) if key_err else None}
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {peak:.0f} MB")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        scenes = {m: [dict(zip(("translation_mm", "rotation_deg", "time_s", "coarse_translation_mm", "coarse_rotation_deg",
                                "retries"), map(float, r))) for r in v] for m, v in res.items()}
        a.json.write_text(json.dumps({"args": {k: str(v) for k, v in vars(a).items()}, "summary": summary,
                                      "scenes": scenes, "dice": dices, "cycles": cycles,
                                      "wall_s": time.perf_counter() - w0, "peak_rss_mb": peak,
                                      "machine": info | {"loadavg_end": os.getloadavg()}}, indent=1, default=float))


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    main()
