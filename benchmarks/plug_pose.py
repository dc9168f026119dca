"""Pose and assembly benchmark of the plug cell (seed 002 Table 2 and sec. 4.2).

For the scenes of the data set's test split (scene i re-rendered at the full 1280 x 1024
sensor resolution), segment with the shipped attention U-net, then estimate B's pose with
Open3D's RANSAC + ICP (the default) and with our SAC-IA + ICP on the same points; print
translation / rotation errors (camera frame), the share within 0.5 mm / 0.5 deg, the coarse
stage's own error (before the ICPs and symmetry hops), retries, and times per stage with the
time ratio to SAC-IA. With ``--assembly N``, run N whole cycles (``run_plug``, one
simulated eye-to-hand calibration shared by all: the cell is calibrated once) and print the
success rate.

    python benchmarks/plug_pose.py --scenes 20 [--assembly 50] [--seed 0]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--first", type=int, default=450, help="first scene index (450 = the test split of 500)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--assembly", type=int, default=0)
    ap.add_argument("--segmenter", default="attention_unet")
    a = ap.parse_args()

    from peghole import spatial
    from peghole.perception.plug_pose import PoseConfig, estimate_pose, table_plane_in_camera
    from peghole.perception.segment.dataset import render_sample
    from peghole.perception.segment.predict import load_segmenter, segment_full
    from peghole.perception.segment.scene import PlugSceneConfig
    from peghole.sensors.camera import points_from_depth

    cfg = PlugSceneConfig()
    K = cfg.camera.intrinsics()
    seg = load_segmenter(a.segmenter, None, cfg.camera.intrinsics(8))
    res = {"ransac": [], "sac_ia": []}
    stages = {m: [] for m in res}
    seg_ms = []
    for i in range(a.first, a.first + a.scenes):
        depth, label, T_cam_part, _ = render_sample(cfg, a.seed, i, 1)
        t0 = time.perf_counter()
        mask = segment_full(seg, depth, 8)
        seg_ms.append((time.perf_counter() - t0) * 1e3)
        pts, idx = points_from_depth(depth, K)
        P = pts[mask.ravel()[idx]]
        for m in res:
            t0 = time.perf_counter()
            try:
                r = estimate_pose(P, PoseConfig(method=m), table_plane_cam=table_plane_in_camera(cfg.T_base_cam()))
                dt = time.perf_counter() - t0
                et, er = spatial.pose_error(T_cam_part, r.T_cam_part)
                ec, erc = spatial.pose_error(T_cam_part, r.T_cam_part_coarse)
                res[m].append((et * 1e3, np.degrees(er), dt, ec * 1e3, np.degrees(erc), r.n_points.get("retries", 0)))
                stages[m].append([r.timings_s[k] for k in ("preprocess", "features", "coarse", "icp")])
            except Exception as e:  # noqa: BLE001 - count it as a failure
                res[m].append((np.inf, np.inf, time.perf_counter() - t0, np.inf, np.inf, 0))
                print(f"scene {i} {m}: {e}")
    print(f"{a.scenes} test scenes (1280x1024 structured light), segmenter {a.segmenter} "
          f"({np.mean(seg_ms):.1f} ms/image incl. sampling and upsampling)")
    print(f"{'coarse method':14s} {'trans mean/med/max (mm)':>26s} {'rot mean/med/max (deg)':>25s} "
          f"{'<=0.5mm&0.5deg':>15s} {'time mean/max (s)':>18s} {'vs sac_ia':>9s} {'coarse-only ok':>14s} "
          f"{'flips>90deg':>11s} {'retries':>7s}")
    t_ref = np.mean(np.array(res["sac_ia"])[:, 2])
    for m, v in res.items():
        v = np.array(v)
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
    print("seed 002 Table 2 (its method): 1.19 mm, 1.27 deg, 7.5 s")
    if a.assembly:
        from peghole.cell.plug_job import PlugJob, believed_camera, run_plug

        job0 = PlugJob(seed=a.seed)
        T_bel, cal = believed_camera(job0, np.random.default_rng(a.seed))
        print(f"eye-to-hand calibration (simulated session): camera off by {cal['camera_translation_error_mm']:.3f} mm / "
              f"{cal['camera_rotation_error_deg']:.4f} deg")
        ok, hole_err, walls, fails = 0, [], [], []
        for k in range(a.assembly):
            t0 = time.perf_counter()
            try:
                rep = run_plug(PlugJob(seed=1000 + k, segmenter=a.segmenter), segmenter=seg, T_base_cam_believed=T_bel)
                ok += bool(rep["success"])
                hole_err.append(rep["hole_error_mm"])
                if not rep["success"]:
                    fails.append((1000 + k, rep["insertion"]["failure_reason"]))
            except Exception as e:  # noqa: BLE001
                fails.append((1000 + k, str(e)))
            walls.append(time.perf_counter() - t0)
        print(f"assembly: {ok}/{a.assembly} inserted ({ok / a.assembly:.1%}); bore error mean "
              f"{np.mean(hole_err):.3f} / max {np.max(hole_err):.3f} mm (base frame); {np.mean(walls):.1f} s per cycle")
        for s, f in fails:
            print(f"  seed {s}: {f}")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    main()
