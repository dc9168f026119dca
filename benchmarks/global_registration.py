"""Global registration without a pose prior (issue #16): candidates side by side on the same scans.

Per placement (``--placement anywhere``: yaw uniform in [0, 360), offset uniform in +-25 cm, on the
nominal face), a survey scan (8 views on an arc 0.6 m from the work area's centre, looking at
it), table plane fitted from the scan, the views preprocessed in the whole work area and
reconstructed: the scene cloud. Then each global method maps scene -> model once, and the same
fine ICP (Open3D point-to-plane, the pipeline's stages) refines it; small_gicp's GICP is measured
as an alternative fine stage from the seed method's coarse result. Reported: success (every CAD
hole within 5 mm of where the true pose puts it, after the fine stage), mean / max hole error of
the successes, the global stage's time. ``--dump DIR`` writes each scene and model cloud (with
normals) and the truth as .npz, for benchmarks/global_registration_ppf.py (OpenCV's PPF lives in
a separate interpreter path: its wheel conflicts with opencv-python-headless).

    python benchmarks/global_registration.py --trials 10 --workpiece panel plate [--dump /tmp/scans] [--pipelines-only] [--distractors 4]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peghole import spatial  # noqa: E402
from peghole.cad import load_workpiece  # noqa: E402
from peghole.config import LocalizeJob  # noqa: E402
from peghole.perception import registration as reg  # noqa: E402
from peghole.errors import RegistrationError  # noqa: E402
from peghole.perception.localize import cached_model_cloud, register_to_cad  # noqa: E402
from peghole.perception.localize_anywhere import register_anywhere  # noqa: E402
from peghole.perception.pipeline import part_region, scene_cloud  # noqa: E402
from peghole.perception.scan_plan import plan_scan  # noqa: E402
from peghole.sim.randomize import anywhere_placement, random_distractors  # noqa: E402
from peghole.sim.scan import nominal_pose, simulate_scan  # noqa: E402

GROSS_M = 0.005


def hole_errors(workpiece, T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    C = np.array([h.center for h in workpiece.holes])
    return np.linalg.norm(spatial.apply(T_est, C) - spatial.apply(T_true, C), axis=1)


def global_ransac(src, dst, fs, fd, v, seed):
    g = reg.ransac_on_features(src, dst, fs, fd, 1.5 * v, 200000, 0.9999, mutual_filter=True, seed=seed)
    return np.asarray(g.transformation)


def global_fgr(src, dst, fs, fd, v, seed):
    import open3d as o3d

    r = o3d.pipelines.registration
    g = r.registration_fgr_based_on_feature_matching(
        src, dst, fs, fd, r.FastGlobalRegistrationOption(maximum_correspondence_distance=1.5 * v))
    return np.asarray(g.transformation)


def global_kiss(src, dst, fs, fd, v, seed):
    import kiss_matcher

    m = kiss_matcher.KISSMatcher(kiss_matcher.KISSMatcherConfig(voxel_size=v))
    sol = m.estimate(np.asarray(src.points, np.float32), np.asarray(dst.points, np.float32))
    return spatial.transform_from(np.asarray(sol.rotation), np.asarray(sol.translation).ravel())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--workpiece", nargs="+", default=["panel", "plate"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dump", type=Path)
    ap.add_argument("--distractors", type=int, default=0, help="up to this many boxes / cylinders beside the part "
                    "(uniform 0..N per placement)")
    ap.add_argument("--pipelines-only", action="store_true", help="skip the single global methods (measured once)")
    a = ap.parse_args()
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    methods = {"fpfh_ransac (seed Alg. 1)": global_ransac, "fgr (open3d)": global_fgr, "kiss_matcher 1.0.2": global_kiss}
    rows: dict[str, list] = {}
    for name in a.workpiece:
        wp = load_workpiece(name)
        job = LocalizeJob()
        job.scene.workpiece = name
        cfg = job.perception
        lc = cfg.localize
        v = lc.global_voxel_m
        model = cached_model_cloud(wp, lc.model_spacing_m)
        dst, fd = reg.voxel_fpfh(model, v, lc.fpfh_radius_factor * v)
        T_nom = nominal_pose(wp, job.scene)
        lc_free = lc.model_copy(update={"placement_prior": "none"})
        lc_prior = lc.model_copy(update={"max_offset_m": 0.25})
        for i in range(a.trials):
            rng = np.random.default_rng(a.seed * 100003 + i)
            T_true = anywhere_placement(wp, T_nom, rng, 0.25, job.scene.table_z_m)
            others = []
            if a.distractors:  # drawn only then: the scans without distractors stay those of earlier runs
                radius = 0.5 * float(np.linalg.norm(np.ptp(wp.mesh.vertices, axis=0)[:2]))
                others = random_distractors(rng, int(rng.integers(0, a.distractors + 1)), T_nom, 0.25, T_true, radius,
                                            job.scene.table_z_m)
            plan = plan_scan(T_nom, wp.mesh.bounds.mean(0), job.scan.model_copy(update={"distance_m": 0.6}))
            scan = simulate_scan(wp, job.scene, job.camera, job.scan, rng, T_base_part_true=T_true,
                                 T_base_cam_planned=plan, distractors=others)
            area = part_region(wp, T_nom, 0.25, cfg.preprocess.crop_margin_m, 0.0)
            rec, _, _, viewpoint = scene_cloud(scan.views, area, None, cfg, i)
            src, fs = reg.voxel_fpfh(rec.cloud, v, lc.fpfh_radius_factor * v, viewpoint)
            if a.dump:
                a.dump.mkdir(parents=True, exist_ok=True)
                full = o3d.geometry.PointCloud(rec.cloud)
                reg.estimate_normals(full, 2.5 * lc.finalist_voxel_m, 30, viewpoint)
                np.savez(a.dump / f"{name}_{i:03d}.npz", scene=np.asarray(full.points), scene_n=np.asarray(full.normals),
                         model=np.asarray(model.points), model_n=np.asarray(model.normals), T_true=T_true,
                         holes=np.array([h.center for h in wp.holes]))
            r = reg.icp_point_to_plane_o3d(rec.cloud, model, spatial.invert(T_true), lc.icp_max_corr_m, lc.icp_iterations)
            e = hole_errors(wp, spatial.invert(np.asarray(r.transformation)), scan.T_base_part_true)
            rows.setdefault(f"{name}: (fine ICP from the true pose)", []).append((e.max(), e.mean(), 0.0, "accepted"))
            for mname, fn in ({} if a.pipelines_only else methods).items():
                t0 = time.perf_counter()
                try:
                    T0 = fn(src, dst, fs, fd, v, a.seed * 7919 + i)
                except Exception as e:  # noqa: BLE001 - a method that throws counts as a failure
                    print(f"{name} {i} {mname}: {e}")
                    T0 = np.eye(4)
                t_glob = time.perf_counter() - t0
                r = reg.icp_point_to_plane_o3d(rec.cloud, model, T0, lc.icp_max_corr_m, lc.icp_iterations)
                e = hole_errors(wp, spatial.invert(np.asarray(r.transformation)), scan.T_base_part_true)
                rows.setdefault(f"{name}: {mname}", []).append((e.max(), e.mean(), t_glob, "accepted"))
                if mname.startswith("fpfh"):  # small_gicp from the same coarse pose
                    import small_gicp

                    t0 = time.perf_counter()
                    g = small_gicp.align(np.asarray(model.points), np.asarray(rec.cloud.points), T0, "GICP",
                                         downsampling_resolution=0.002, max_correspondence_distance=lc.icp_max_corr_m[0],
                                         num_threads=1, max_iterations=50)
                    t_fine = time.perf_counter() - t0
                    e = hole_errors(wp, spatial.invert(np.asarray(g.T_target_source)), scan.T_base_part_true)
                    rows.setdefault(f"{name}: fpfh_ransac + small_gicp fine", []).append((e.max(), e.mean(), t_fine, "accepted"))
            # the pipelines, with their verification: prior-free, and today's prior-based one
            for pname, run in (("prior-free (register_anywhere)",
                                lambda: register_anywhere(rec.cloud, model, wp, T_nom[:3, :3], lc_free, i, viewpoint)),
                               ("today's prior-based (register_to_cad)",
                                lambda: register_to_cad(rec.cloud, model, T_nom, lc_prior, i, viewpoint))):
                t0 = time.perf_counter()
                try:
                    R = run()
                    e = hole_errors(wp, R.T_base_part, scan.T_base_part_true)
                    flag = "ambiguous" if R.ambiguous else "accepted"
                    print(f"  {pname}: winner {R.method}, margin {R.margin:.3f}, fitness {R.fitness:.2f}, "
                          f"coverage {R.coverage:.2f}, free space {R.free_space:.3f}")
                    if R.ambiguous:
                        print(f"  ambiguous: margin {R.margin:.3f}, {len(R.competitors)} competitors, "
                              f"winner error {e.max() * 1e3:.1f} mm")
                except RegistrationError as ex:
                    e, flag = np.full(1, np.inf), "not found"
                    print(f"  {pname}: {ex}"[:200])
                rows.setdefault(f"{name}: {pname}", []).append((e.max(), e.mean(), time.perf_counter() - t0, flag))
            print(f"{name} {i} ({len(others)} distractors): " + "  ".join(f"{k.split(': ')[1][:12]} {r[-1][0] * 1e3:.1f}" for k, r in rows.items()
                                               if k.startswith(name)), flush=True)
    print(f"\nload average {os.getloadavg()[0]:.1f}; success = every hole within {GROSS_M * 1e3:.0f} mm after the fine ICP")
    print(f"{'workpiece: method':48s} {'success':>9s} {'wrong accepted':>15s} {'ambiguous':>10s} {'not found':>10s} "
          f"{'hole err mean / max (mm, successes)':>36s} {'time mean (s)':>14s}")
    for k, r in rows.items():
        e = np.array([x[:3] for x in r], float)
        flag = np.array([x[3] for x in r])
        ok = (e[:, 0] < GROSS_M) & (flag == "accepted")
        wrong = (e[:, 0] >= GROSS_M) & (flag == "accepted")
        err = f"{e[ok, 1].mean() * 1e3:.2f} / {e[ok, 0].max() * 1e3:.2f}" if ok.any() else "-"
        print(f"{k:48s} {ok.sum():4d}/{len(r):<4d} {wrong.sum():15d} {(flag == 'ambiguous').sum():10d} "
              f"{(flag == 'not found').sum():10d} {err:>36s} {e[:, 2].mean():14.2f}")


if __name__ == "__main__":
    main()
