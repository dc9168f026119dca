"""Speed against the libraries' own floor, in one process on the same data (issue #20).

(a) ``perception_vs_primitives``: ``peghole localize``'s pipeline
    (``peghole.perception.pipeline.localize`` on the simulated scan of ``localize_trial``) against
    the minimal chain of the same primitives on the same views: back-projection and crop, per
    view a voxel grid with normals, the pairwise ICPs of consecutive views, the merge, and one
    full-resolution ICP of the merged cloud to the (cached) CAD cloud.
(b) ``loop_vs_bare_mujoco``: the 1 kHz insertion loop (``insert_job.run_insert``, start above,
    no recording) against a bare ``mujoco.mj_step`` replay of the commanded control sequence
    (recorded per step during the skill run) on a copy of the same model and state; the replay
    is checked to end in the same joint state. ``--loop-repeats N``: both N times, interleaved,
    the best of each (the load on a shared machine moves single runs by ±30 %).
(c) ``run_vs_robot_time``: ``peghole run --seed S`` (the main job, one full cycle on the default
    panel, its run folder written) as its own process: its CPU (user + sys), wall and peak RSS
    against the robot time the cycle took (metrics.json): the target is CPU <= robot time / 3 and
    <= 600 MB. This figure is absolute, not a ratio: this VM's speed itself moves by up to 2x within
    minutes, so read it beside (b)'s bare ``mj_step`` time of the same run, the machine's gauge.

CPU (``time.process_time``) is printed beside wall time, with the load average: on a shared
machine the ratios are the figures to compare, the absolute times move with the load.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/speed.py --seed 0 --json /tmp/speed.json
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from cpu_clock import commit, cpu_model  # noqa: E402


class Clock:
    """Wall and CPU seconds of a ``with`` block."""

    def __enter__(self):
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.w0, time.process_time() - self.c0


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# ----------------------------------------------------------------------------- (a) perception


def primitive_chain(views, workpiece, T_base_nominal, table_z, cfg, T_base_part0):
    """The least the pipeline's work can cost with the same primitives: returns T_base_part."""
    import open3d as o3d

    from peghole import spatial
    from peghole.perception.localize import cached_model_cloud
    from peghole.perception.pipeline import part_region
    from peghole.sensors.camera import points_from_depth

    reg = o3d.pipelines.registration
    rc = cfg.reconstruct
    region = part_region(workpiece, T_base_nominal, cfg.localize.max_offset_m, cfg.preprocess.crop_margin_m, table_z)
    clouds = []
    pp = cfg.preprocess
    for v in views:  # back-projection, crop (table, cylinder), voxel grid + normals (camera frame)
        p = points_from_depth(v.depth, v.K)[0]
        b = spatial.apply(v.T_base_cam, p)
        z_min = table_z + pp.table_threshold_m + pp.table_noise_per_m2 * p[:, 2] ** 2
        p = p[(b[:, 2] > z_min) & (b[:, 2] <= region.z_max)
              & (np.sum((b[:, :2] - region.center[:2]) ** 2, axis=1) <= region.radius**2)]
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p)).voxel_down_sample(rc.voxel_m)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=rc.normal_radius_m, max_nn=rc.normal_max_nn))
        pcd.orient_normals_towards_camera_location(np.zeros(3))
        clouds.append(pcd)
    est = reg.TransformationEstimationPointToPlane()
    for i in range(len(clouds) - 1):  # pairwise ICP of consecutive views (finest pass)
        T_init = spatial.invert(views[i].T_base_cam) @ views[i + 1].T_base_cam
        reg.registration_icp(clouds[i + 1], clouds[i], rc.icp_max_corr_m[-1], T_init, est,
                             reg.ICPConvergenceCriteria(max_iteration=rc.icp_iterations))
    merged = o3d.geometry.PointCloud()
    for v, c in zip(views, clouds):
        merged += copy.deepcopy(c).transform(v.T_base_cam)
    merged = merged.voxel_down_sample(rc.merge_voxel_m)
    model = cached_model_cloud(workpiece, cfg.localize.model_spacing_m)
    lc = cfg.localize
    r = reg.registration_icp(merged, model, lc.icp_max_corr_m[-1], spatial.invert(T_base_part0), est,
                             reg.ICPConvergenceCriteria(max_iteration=lc.icp_iterations))
    return spatial.invert(np.asarray(r.transformation))


def one_blas_thread():
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def perception_vs_primitives(seed: int, repeats: int) -> dict:
    from peghole.cad import load_workpiece
    from peghole.cell.localize_job import localize_trial
    from peghole.config import LocalizeJob
    from peghole.perception.pipeline import localize

    run = localize_trial(LocalizeJob(seed=seed))  # the scan, the effective config, caches warm
    job, scan, wp = run.job, run.scan, load_workpiece(run.job.scene.workpiece)
    args = (scan.views, wp, scan.T_base_part_nominal, job.scene.table_z_m, job.perception)
    pipe, chain = [], []
    for _ in range(repeats):  # interleaved, so a load change hits both
        with Clock() as c:
            res = localize(*args, job.seed)
        pipe.append(c)
        with one_blas_thread(), Clock() as c:  # the floor at its best: BLAS on one thread
            T = primitive_chain(*args, res.T_base_part)
        chain.append(c)
    from peghole import spatial

    dt, dr = spatial.pose_error(T, res.T_base_part)
    out = {
        "seed": seed, "repeats": repeats, "points": int(sum(np.count_nonzero(v.depth > 0) for v in scan.views)),
        "views": len(scan.views),
        "pipeline_wall_s": min(c.wall for c in pipe), "pipeline_cpu_s": min(c.cpu for c in pipe),
        "primitives_wall_s": min(c.wall for c in chain), "primitives_cpu_s": min(c.cpu for c in chain),
        "pipeline_stages_s": {k: round(v, 3) for k, v in res.timings_s.items()},
        "pipeline_first_call_wall_s": run.result.timings_s["total"],  # cold: the model cloud, first touches
        "chain_vs_pipeline_pose_mm_deg": [dt * 1e3, float(np.degrees(dr))],
    }
    out["ratio_wall"] = out["pipeline_wall_s"] / out["primitives_wall_s"]
    out["ratio_cpu"] = out["pipeline_cpu_s"] / out["primitives_cpu_s"]
    return out


# ----------------------------------------------------------------------------- (c) peghole run


def run_vs_robot_time(seed: int, repeats: int = 1) -> dict:
    """``peghole run --seed seed`` in a child process ``repeats`` times: CPU, wall, peak RSS, robot time."""
    import subprocess
    import tempfile

    runs = []
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            w0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "peghole.cli", "run", "--seed", str(seed), "--out",
                                   str(Path(tmp) / "run")], capture_output=True, text=True)
            wall = time.perf_counter() - w0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            if proc.returncode != 0:
                raise RuntimeError(f"peghole run failed ({proc.returncode}): {proc.stderr[-2000:]}")
            metrics = json.loads((Path(tmp) / "run" / "metrics.json").read_text())
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        robot = float(metrics["timings_s"]["robot_total"])
        runs.append({"cpu_s": cpu, "user_s": after.ru_utime - before.ru_utime,
                     "sys_s": after.ru_stime - before.ru_stime, "wall_s": wall, "robot_s": robot,
                     "inserted": metrics["inserted"], "holes": metrics["holes_total"],
                     # the largest child's peak (Linux: kB); each run is this process's only child then
                     "peak_rss_mb": after.ru_maxrss / 1024.0})
    best = min(runs, key=lambda r: r["cpu_s"])
    return best | {"seed": seed, "repeats": repeats, "cpu_per_robot_s": best["cpu_s"] / best["robot_s"],
                   "cpu_s_all": [round(r["cpu_s"], 2) for r in runs]}


# ----------------------------------------------------------------------------- (b) the 1 kHz loop


class ControlTape:
    """A ``Workcell.step_hooks`` entry: after the first step it copies the model and the state;
    then it records the control of every step and the step the gripper opens at."""

    def __init__(self) -> None:
        self.ctrl: list[np.ndarray] = []
        self.model = self.data = self.release_at = self.peg = None
        self.final_qpos = None

    def __call__(self, cell) -> None:
        if self.model is None:
            self.model, self.data = copy.deepcopy(cell.model), copy.deepcopy(cell.data)
            self.peg = (list(cell._peg_geoms), cell._peg_body)
            return
        if self.release_at is None and cell.released:  # release() took effect before this step
            self.release_at = len(self.ctrl)
        self.ctrl.append(cell.data.ctrl.copy())
        self.final_qpos = cell.data.qpos.copy()


def replay(tape: ControlTape) -> tuple[Clock, np.ndarray]:
    import mujoco

    m, d = copy.deepcopy(tape.model), copy.deepcopy(tape.data)
    U = np.asarray(tape.ctrl)
    k_rel = len(U) if tape.release_at is None else tape.release_at
    geoms, body = tape.peg
    with Clock() as c:
        for u in U[:k_rel]:
            d.ctrl[:] = u
            mujoco.mj_step(m, d)
        if k_rel < len(U):  # the gripper opens (Workcell.release) and the replay goes on
            for g in geoms:
                m.geom_contype[g] = 0
                m.geom_conaffinity[g] = 0
            m.body_mass[body] = 1e-9
            m.body_inertia[body] = 1e-12
            for u in U[k_rel:]:
                d.ctrl[:] = u
                mujoco.mj_step(m, d)
    return c, d.qpos.copy()


def loop_vs_bare_mujoco(seed: int, repeats: int = 1) -> dict:
    from peghole.cell.insert_job import InsertJob, run_insert
    from peghole.sim.workcell import Workcell

    job = InsertJob(seed=seed, start="above", record=False)
    try:  # the compiled kernels load (or compile, on a cold cache) at their first call: once per process, apart
        from peghole.control.kernels import warm_up
    except ImportError:  # a tree without them
        warm_up = None
    with Clock() as warm:
        if warm_up is not None:
            warm_up()
    runs, bares = [], []
    for _ in range(repeats):  # interleaved, so a load change hits both; the best of each is kept
        tape = ControlTape()
        Workcell.step_hooks.append(tape)
        try:
            runs.append(run_insert(job))
        finally:
            Workcell.step_hooks.remove(tape)
        bare, q_end = replay(tape)
        bares.append(bare)
    res = min(runs, key=lambda r: r.cpu_s)
    bare = min(bares, key=lambda c: c.cpu)
    res.wall_s = min(r.wall_s for r in runs)
    bare.wall = min(c.wall for c in bares)
    n = len(tape.ctrl) + 1
    out = {
        "seed": seed, "steps": n, "sim_s": res.sim_s, "success": res.success, "depth_mm": res.depth_mm,
        "search_s": res.search_s,
        "loop_wall_s": res.wall_s, "loop_cpu_s": res.cpu_s,
        "loop_us_per_step_wall": res.wall_s / n * 1e6, "loop_us_per_step_cpu": res.cpu_s / n * 1e6,
        "bare_wall_s": bare.wall, "bare_cpu_s": bare.cpu,
        "bare_us_per_step_wall": bare.wall / (n - 1) * 1e6, "bare_us_per_step_cpu": bare.cpu / (n - 1) * 1e6,
        "replay_max_qpos_diff": float(np.abs(q_end - tape.final_qpos).max()),
        "real_time_factor_cpu": res.sim_s / res.cpu_s,
        "kernels_first_call_wall_s": warm.wall, "kernels_first_call_cpu_s": warm.cpu,
        "repeats": repeats, "loop_us_per_step_cpu_all": [r.cpu_s / n * 1e6 for r in runs],
        "bare_us_per_step_cpu_all": [c.cpu / (n - 1) * 1e6 for c in bares],
    }
    out["ratio_wall"] = out["loop_us_per_step_wall"] / out["bare_us_per_step_wall"]
    out["ratio_cpu"] = out["loop_us_per_step_cpu"] / out["bare_us_per_step_cpu"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=2, help="perception timings: the best of this many")
    ap.add_argument("--only", choices=("perception", "loop", "run"), default=None)
    ap.add_argument("--loop-repeats", type=int, default=1, help="the loop and its replay: the best of this many")
    ap.add_argument("--run-repeats", type=int, default=1, help="peghole run: the best of this many")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        print("speed.py: --repeats must be at least 1", file=sys.stderr)
        return 2
    report = {"commit": commit(), "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
              "load_average_start": load_average()}
    w0, c0 = time.perf_counter(), time.process_time()
    if a.only in (None, "perception"):
        p = report["perception_vs_primitives"] = perception_vs_primitives(a.seed, a.repeats)
        print(f"perception (seed {a.seed}, {p['views']} views, best of {a.repeats}): pipeline "
              f"{p['pipeline_cpu_s']:.2f} s CPU / {p['pipeline_wall_s']:.2f} s wall, primitives "
              f"{p['primitives_cpu_s']:.2f} s CPU / {p['primitives_wall_s']:.2f} s wall: "
              f"{p['ratio_cpu']:.2f}x CPU, {p['ratio_wall']:.2f}x wall (target 1.5x); stages {p['pipeline_stages_s']}; "
              f"first call in the process {p['pipeline_first_call_wall_s']:.2f} s wall")
    if a.only in (None, "loop"):
        lp = report["loop_vs_bare_mujoco"] = loop_vs_bare_mujoco(a.seed, max(1, a.loop_repeats))
        print(f"1 kHz loop (seed {a.seed}, {lp['steps']} steps, inserted {lp['success']}, best of {lp['repeats']}): "
              f"{lp['loop_us_per_step_cpu']:.0f} us CPU / {lp['loop_us_per_step_wall']:.0f} us wall per step, "
              f"bare mj_step {lp['bare_us_per_step_cpu']:.0f} us CPU / {lp['bare_us_per_step_wall']:.0f} us wall: "
              f"{lp['ratio_cpu']:.2f}x CPU, {lp['ratio_wall']:.2f}x wall (target 2x); "
              f"replay ends {lp['replay_max_qpos_diff']:.1e} rad from the run; kernels' first calls (numba's cache "
              f"or a compile, once per process, not in the loop's time) {lp['kernels_first_call_cpu_s']:.2f} s CPU")
    if a.only in (None, "run"):
        r = report["run_vs_robot_time"] = run_vs_robot_time(a.seed, max(1, a.run_repeats))
        print(f"peghole run --seed {a.seed} (best of {r['repeats']}): {r['cpu_s']:.1f} s CPU (user {r['user_s']:.1f} + "
              f"sys {r['sys_s']:.1f}) / {r['wall_s']:.1f} s wall for {r['robot_s']:.1f} s of robot time: "
              f"{r['cpu_per_robot_s']:.2f} x robot time (target 0.33), "
              f"peak RSS {r['peak_rss_mb']:.0f} MB (target 600), "
              f"{r['inserted']}/{r['holes']} inserted; all runs' CPU {r['cpu_s_all']}")
    report |= {"wall_s": time.perf_counter() - w0, "cpu_s": time.process_time() - c0,
               "load_average_end": load_average(), "peak_rss_mb": peak_rss_mb()}
    print(f"total {report['cpu_s']:.1f} s CPU / {report['wall_s']:.1f} s wall, peak RSS {report['peak_rss_mb']:.0f} MB, "
          f"load average {report['load_average_start']} -> {report['load_average_end']}, {report['cpu_model']}, "
          f"commit {report['commit']}")
    if a.json:
        a.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
