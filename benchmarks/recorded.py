"""Recorded data at real size (issue #24): long simulated sequences with known truth through
`peghole reconstruct`, and the real SICK scan through the memory / tolerance path of `localize`.

    python benchmarks/recorded.py --scene room --views 20          # Kinect-like room, 640x480
    python benchmarks/recorded.py --scene workcell --views 20      # the panel workcell, D435-like
    python benchmarks/recorded.py --real                           # SICK scan: no ROI, strays, NaN, units
    python benchmarks/recorded.py --table                          # the panel on a table (issue #20's cost)
    python benchmarks/recorded.py ... --edge-weight measured --json out.json
    python benchmarks/recorded.py ... --config tuned               # the per-scene hand-tuned config

The default is the command's own configuration (`peghole reconstruct --views DIR` without
--config), so the figures are what a user gets.

Each alignment runs as its own `peghole reconstruct` process (so wall time and peak RSS are the
command's, read from wait4); the input poses are the truth off by --error-mm / --error-deg per
view (random directions). Errors are reported absolute and after the best rigid map of the
refined trajectory onto the truth (the gauge no scan can tell when every input pose is off).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from peghole.campaign.execute import provenance  # noqa: E402
from peghole.perception.cloud_io import write_views  # noqa: E402
from peghole.sim.room import off_by, pose_errors, simulate_recording  # noqa: E402

SICK = ROOT.parent / "shared" / "data" / "real" / "sick_pointcloud_matching"
ROOM_CONFIG = {"reconstruct": {"voxel_m": 0.02, "normal_radius_m": 0.06, "icp_max_corr_m": [0.1, 0.04, 0.015],
                               "icp_max_points": 20000, "max_depth_m": 2.5, "merge_voxel_m": 0.01,
                               "loop_closure_gap": 6, "loop_closure_init": "odometry"}}
WORKCELL_CONFIG = {"reconstruct": {"voxel_m": 0.006, "normal_radius_m": 0.015, "icp_max_corr_m": [0.03, 0.01, 0.004],
                                   "icp_max_points": 20000, "merge_voxel_m": 0.003, "loop_closure_gap": 6,
                                   "loop_closure_init": "odometry"}}




def run_measured(cmd: list[str], timeout_s: float = 900) -> dict:
    """Run a command; its exit code, wall time, CPU time, peak RSS (its own VmHWM) and the last
    lines it printed (peghole.campaign.execute.run_measured, as tests/test_recorded.py)."""
    from peghole.campaign.execute import run_measured as measured

    r = measured(cmd, os.environ | {"PYTHONPATH": str(ROOT), "COLUMNS": "200"}, str(ROOT), timeout_s)
    return r | {"output": [line for line in r["output"].splitlines() if line.strip()][-6:]}


def simulate(scene: str, n: int, seed: int, error_mm: float, error_deg: float):
    """(camera-frame clouds, true poses, input poses) of a simulated sequence."""
    rng = np.random.default_rng(seed)
    if scene == "room":
        rv = simulate_recording(n, rng, error_mm * 1e-3, error_deg)
        return rv.clouds_cam, rv.T_world_cam_true, rv.T_world_cam_input
    from peghole.cad import load_workpiece
    from peghole.config import LocalizeJob
    from peghole.sensors.camera import points_from_depth
    from peghole.sim.scan import simulate_scan

    job = LocalizeJob()
    job.scan.n_views = n
    job.scan.arc_deg = 90.0
    scan = simulate_scan(load_workpiece("panel"), job.scene, job.camera, job.scan, rng)
    clouds = [points_from_depth(v.depth, v.K)[0] for v in scan.views]
    return clouds, scan.T_base_cam_true, [off_by(T, rng, error_mm * 1e-3, error_deg) for T in scan.T_base_cam_true]


def bench_sequence(args) -> dict:
    t0 = time.perf_counter()
    clouds, T_true, T_in = simulate(args.scene, args.views, args.seed, args.error_mm, args.error_deg)
    t_sim = time.perf_counter() - t0
    if args.config == "default":  # what `peghole reconstruct --views DIR` does without a config
        from peghole.cell.reconstruct_job import ReconstructJob

        cfg = {"reconstruct": ReconstructJob.model_fields["reconstruct"].default.model_dump(mode="json")}
    else:  # tuned per scene by hand
        cfg = json.loads(json.dumps(ROOM_CONFIG if args.scene == "room" else WORKCELL_CONFIG))
    cfg["reconstruct"] |= {"edge_weight": args.edge_weight, "robot_sigma_m": args.error_mm * 1e-3,
                           "robot_sigma_deg": args.error_deg}
    if args.no_fallback:  # never rerun on the views' nearer half (the command before the check)
        cfg["reconstruct"]["consistency_sigmas"] = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_views(tmp / "views", clouds, T_in, "m")
        (tmp / "config.yaml").write_text(yaml.safe_dump(cfg | {"views": str(tmp / "views")}))
        run = run_measured([sys.executable, "-m", "peghole.cli", "reconstruct", "--views", str(tmp / "views"),
                            "--out", str(tmp / "out"), "--config", str(tmp / "config.yaml"), "--json", str(tmp / "r.json")])
        if run["rc"] != 0:
            return {"scene": args.scene, "run": run}
        rep = json.loads((tmp / "r.json").read_text())
        T_out = [np.asarray(T) for T in rep["T_base_cam_refined"]]
    # the gauge fitted at the scene's distance: the views' median depth (room ~2.5 m, workcell ~0.5 m)
    depth = float(np.median(np.concatenate([np.asarray(c)[:, 2] for c in clouds])))
    e_in, e_out = pose_errors(T_in, T_true), pose_errors(T_out, T_true)
    e_al = pose_errors(T_out, T_true, align=True, depth_m=depth)

    def stats(e):
        return {"max_mm": float(e[0].max() * 1e3), "mean_mm": float(e[0].mean() * 1e3), "max_deg": float(e[1].max()),
                "mean_deg": float(e[1].mean())}

    return {"scene": args.scene, "config_kind": args.config, "fallback": not args.no_fallback, "views": args.views, "points_per_view": int(np.mean([len(c) for c in clouds])),
            "seed": args.seed, "edge_weight": args.edge_weight, "simulate_s": t_sim,
            "command_wall_s": run["wall_s"], "command_cpu_s": run["cpu_s"], "alignment_s": rep["timings_s"]["reconstruct"],
            "timings_s": rep["timings_s"], "peak_rss_mb": run["peak_rss_mb"], "merged_points": rep["merged_points"],
            "input_error": stats(e_in), "refined_error": stats(e_out), "refined_error_gauge_aligned": stats(e_al),
            "registered_depth_quantile": rep["registered_depth_quantile"], "odometry_input_move": odometry_moves(rep),
            "gauge_depth_m": depth, "config": cfg["reconstruct"],
            "T_true": [T.tolist() for T in T_true], "T_input": [T.tolist() for T in T_in],
            "T_refined": [T.tolist() for T in T_out]}


def odometry_moves(rep: dict) -> dict:
    """How far the kept alignment's odometry pairs' ICP moved them from the input's relative poses."""
    odo = [p for p in rep["pairs"] if p["source"] == p["target"] + 1]
    mm, deg = np.array([p["input_move_mm"] for p in odo]), np.array([p["input_move_deg"] for p in odo])
    return {"mean_mm": float(mm.mean()), "max_mm": float(mm.max()), "mean_deg": float(deg.mean()),
            "max_deg": float(deg.max())}


def bench_real(args) -> list[dict]:
    """The SICK scan through `peghole localize --cloud` without a ROI and with bad variants of it."""
    import open3d as o3d

    P = np.asarray(o3d.io.read_point_cloud(str(SICK / "data.ply")).points)
    rng = np.random.default_rng(0)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        nan = P.copy()
        nan[rng.random(len(P)) < 0.43] = np.nan
        cases = {"as recorded, no ROI": (P, "mm"), "two stray points 5 m away": (np.vstack([P, [[5000, 0, 0], [0, 5000, 300]]]), "mm"),
                 "x 1e12": (P * 1e12, "mm"), "43 % NaN": (nan, "mm"), "metre data given as mm": (P * 1e-3, "mm"),
                 "millimetre data without --units": (P, "m"), "40 points at +-1e30": (rng.choice([-1e30, 1e30], (40, 3)), "mm")}
        for i, (name, (Q, units)) in enumerate(cases.items()):
            f = tmp / f"case{i}.npy"
            np.save(f, Q)
            r = run_measured([sys.executable, "-m", "peghole.cli", "localize", "--cloud", str(f), "--units", units,
                              "--workpiece", str(SICK / "V2D63xModel.ply")])
            out.append({"case": name, **r})
            print(f"{name:34s} rc {r['rc']}  {r['wall_s']:6.1f} s  {r['peak_rss_mb']:7.0f} MB  {r['output'][-1][:110]}", flush=True)
    return out


def panel_on_table(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """tests/test_recorded.py's table scan (a 0.8 m table at 4 mm, the panel's surface sampled at
    30000 points lying on it, 70k points), seeded: (points (N, 3) m, the panel's true pose T_scan_part)."""
    import trimesh

    from peghole import spatial
    from peghole.cad import load_workpiece

    g = np.arange(0.0, 0.8, 0.004)
    X, Y = np.meshgrid(g, g)
    S = np.asarray(trimesh.sample.sample_surface(load_workpiece("panel").mesh, 30000, seed=seed)[0])
    t = np.array([0.4, 0.4, 0.0]) - [*S[:, :2].mean(0), S[:, 2].min()]
    P = np.vstack([np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)]), S[S[:, 2] > S[:, 2].min() + 1e-4] + t])
    return P, spatial.transform_from(p=t)


def bench_table(args) -> list[dict]:
    """`peghole localize --cloud` on the panel-on-a-table scan, as recorded and with 43 % NaN and two
    stray points (tests/test_recorded.py's memory case), each with the command's defaults and, in
    the same run, a baseline with every scan point in every ICP (match.icp_max_points: null):
    wall, CPU (the command's own, wait4), peak RSS, their ratios, and the pose error."""
    from peghole import spatial
    from peghole.cad import load_workpiece

    P, T_true = panel_on_table(args.seed)
    V = np.asarray(load_workpiece("panel").mesh.vertices)
    centre = 0.5 * (V.min(0) + V.max(0))
    rng = np.random.default_rng(0)
    nan = P[rng.permutation(len(P))]
    nan[rng.random(len(nan)) < 0.43] = np.nan
    nan = np.vstack([nan, [[5.4, 0.4, 0.0], [0.4, 5.4, 0.3]]])
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "baseline.yaml").write_text(yaml.safe_dump({"workpiece": "panel", "match": {"icp_max_points": None}}))
        for case, Q in (("as recorded (70k points)", P), ("43 % NaN + 2 strays", nan)):
            np.save(tmp / "scan.npy", Q)
            rows = {}
            for variant, extra in (("peghole", []), ("baseline: every point in every ICP", ["--config",
                                                                                     str(tmp / "baseline.yaml")])):
                r = run_measured([sys.executable, "-m", "peghole.cli", "localize", "--cloud", str(tmp / "scan.npy"),
                                  "--workpiece", "panel", "--json", str(tmp / "r.json"), *extra])
                rep = json.loads((tmp / "r.json").read_text()) if r["rc"] in (0, 1) else {}
                T = np.asarray(rep.get("T_scan_part", np.eye(4)))
                dt = float(np.linalg.norm(spatial.apply(T, centre[None]) - spatial.apply(T_true, centre[None])))
                dr = float(np.degrees(spatial.rotation_angle(T[:3, :3].T @ T_true[:3, :3])))
                rows[variant] = {"case": case, "variant": variant, "rc": r["rc"], "wall_s": r["wall_s"],
                                 "cpu_s": r["cpu_s"], "peak_rss_mb": r["peak_rss_mb"], "found": rep.get("found"),
                                 "error_mm": dt * 1e3, "error_deg": dr,
                                 "match_s": rep.get("timings_s", {}).get("match")}
                x = rows[variant]
                print(f"{case:26s} {variant:36s} rc {x['rc']}  wall {x['wall_s']:6.1f} s  CPU {x['cpu_s']:6.1f} s  "
                      f"peak {x['peak_rss_mb']:5.0f} MB  error {x['error_mm']:.3f} mm / {x['error_deg']:.3f} deg",
                      flush=True)
            a, b = rows.values()
            print(f"{'':26s} {'ratio peghole / baseline':36s}       wall {a['wall_s'] / b['wall_s']:6.2f}    CPU "
                  f"{a['cpu_s'] / b['cpu_s']:6.2f}      peak {a['peak_rss_mb'] / b['peak_rss_mb']:5.2f}", flush=True)
            out += list(rows.values())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", choices=["room", "workcell"], default="room")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--error-mm", type=float, default=5.0)
    ap.add_argument("--error-deg", type=float, default=1.0)
    ap.add_argument("--edge-weight", choices=["constant", "measured"], default="measured")
    ap.add_argument("--config", choices=["default", "tuned"], default="default",
                    help="the command's own default (what a user gets) or the per-scene hand-tuned one")
    ap.add_argument("--no-fallback", action="store_true",
                    help="consistency_sigmas 0: keep the all-point alignment however far it moved the views")
    ap.add_argument("--real", action="store_true", help="the SICK scan's memory / tolerance path instead")
    ap.add_argument("--table", action="store_true", help="the panel-on-a-table scan through localize --cloud, "
                                                          "beside a baseline with every point in every ICP")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    result = provenance(ROOT)
    if args.real:
        result["real"] = bench_real(args)
    elif args.table:
        result["table"] = bench_table(args)
    else:
        r = bench_sequence(args)
        result["sequence"] = r
        if "refined_error" in r:
            print(f"{r['scene']}: {r['views']} views x {r['points_per_view']} points, {args.config} config, "
                  f"{r['edge_weight']} weights: "
                  f"alignment {r['alignment_s']:.1f} s (command {r['command_wall_s']:.1f} s wall, {r['command_cpu_s']:.1f} s CPU, "
                  f"peak {r['peak_rss_mb']:.0f} MB)")
            print(f"  (gauge fitted {r['gauge_depth_m']:.2f} m in front of the cameras: the views' median depth)")
            for k in ("input_error", "refined_error", "refined_error_gauge_aligned"):
                e = r[k]
                print(f"  {k:28s} max {e['max_mm']:6.2f} mm {e['max_deg']:6.3f} deg   mean {e['mean_mm']:6.2f} mm "
                      f"{e['mean_deg']:6.3f} deg")
            m, q = r["odometry_input_move"], r["registered_depth_quantile"]
            print(f"  registered on {'every point' if q is None else f'the nearer {q:.0%} of each view'}; its odometry "
                  f"pairs moved from the input by {m['mean_mm']:.1f} mm mean / {m['max_mm']:.1f} mm max, "
                  f"{m['max_deg']:.2f} deg max")
        else:
            print("reconstruct failed:", r["run"])
    result["loadavg_end"] = os.getloadavg()
    print("load average", result["loadavg_start"], "->", result["loadavg_end"])
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    main()
