"""Insertion traces for a before/after check of the 1 kHz loop (issue #20: results identical
within 1e-9 when the loop is made faster).

``save``: run the insertions below with the traces recorded and write every per-period array
(joint angles, estimated and true forces, tip, depths, phases, time) and the scalars (search
time, depth, peak forces, outcome) to one ``.npz``. ``compare``: the largest absolute
difference of each array between two such files, and whether the shapes match.

    PYTHONPATH=/path/to/old/tree python benchmarks/loop_traces.py save /tmp/before.npz
    PYTHONPATH=$PWD python benchmarks/loop_traces.py save /tmp/after.npz
    python benchmarks/loop_traces.py compare /tmp/before.npz /tmp/after.npz

Cases: the speed benchmark's trial (panel, start above) for seeds 0 and 1, ``peghole insert``'s
job on the plate (start home, seed 0), the skill tests' plate job (hole p2), a square hole of
the zoo (the hole-shape tests' job), and trials 0 and 1 of ``benchmarks/insertion.py`` (0.5 mm,
spiral and Lissajous).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

SCALARS = ("success", "skill_success", "search_s", "depth_mm", "depth_estimated_mm", "peak_force_n",
           "peak_true_force_n", "sim_s")


def cases():
    from peghole.cell.insert_job import InsertJob

    for seed in (0, 1):
        yield f"above_s{seed}", InsertJob(seed=seed, start="above", record=True)
    yield "plate_home_s0", InsertJob(workpiece="plate", seed=0, record=True)
    # tests/test_control_skill.py's PLATE_JOB: (search_s, depth_mm, peak_force_n) = (1.312, 11.845, 13.643) at b72e6ec
    yield "plate_p2_test", InsertJob(workpiece="plate", hole="p2", position_error_m=0.003, axis_error_deg=1.0, seed=0,
                                     workcell={"grasp": {"offset_m": 0.0005, "tilt_deg": 0.5}}, start="above",
                                     record=True)
    # a square hole (tests/test_hole_shapes.py): the yaw turn, the rotation search's spin fed forward
    yield "square_block111", InsertJob.model_validate({
        "workpiece": "zoo:block:111", "hole": "h1", "seed": 2, "start": "above", "start_yaw_deg": 10.0,
        "position_error_m": 0.001, "axis_error_deg": 0.5, "yaw_error_deg": 1.5, "record": True,
        "workcell": {"clearance_m": 0.0002}})
    from insertion import pattern_sets, trial_params

    for i in (0, 1):
        p = trial_params(i, 0.5, 0)
        for pattern in ("spiral", "lissajous"):
            job = InsertJob(workpiece=p["workpiece"], hole=p["hole"], position_error_m=p["position_error_mm"] * 1e-3,
                            axis_error_deg=p["axis_error_deg"], seed=p["seed"], start="above", record=True)
            job = job.model_copy(update={"workcell": job.workcell.model_copy(update={
                "grasp": job.workcell.grasp.model_copy(update={"offset_m": p["grasp_offset_mm"] * 1e-3,
                                                                "tilt_deg": p["grasp_tilt_deg"]}),
                "friction": p["friction"], "clearance_m": p["clearance_mm"] * 1e-3}),
                "skill": job.skill.model_copy(update={"search": job.skill.search.model_copy(update={
                    "pattern": pattern_sets(pattern)["skill.search.pattern"]})})})
            yield f"bench_t{i}_{pattern}", job


def save(path: Path, only: list[str] | None) -> None:
    from peghole.cell.insert_job import run_insert

    out = {}
    for name, job in cases():
        if only and name not in only:
            continue
        r = run_insert(job)
        for k in SCALARS:
            out[f"{name}/{k}"] = np.asarray(float(getattr(r, k)))
        for k, v in r.traces.items():
            out[f"{name}/trace/{k}"] = np.asarray(v, dtype=np.float64)
        print(f"{name}: success {r.success}, search {r.search_s:.3f} s, depth {r.depth_mm:.3f} mm, peak est "
              f"{r.peak_force_n:.3f} N, peak true {r.peak_true_force_n:.3f} N, {len(r.traces['t'])} periods, "
              f"{r.cpu_s:.2f} s CPU", flush=True)
    np.savez(path, **out)


def compare(a: Path, b: Path) -> int:
    A, B = np.load(a), np.load(b)
    worst, bad = 0.0, []
    cases_a, cases_b = {k.split("/")[0] for k in A.files}, {k.split("/")[0] for k in B.files}
    if cases_a != cases_b:
        print(f"compared on the cases both ran: {sorted(cases_a & cases_b)}")
    keys = [k for k in sorted(set(A.files) | set(B.files)) if k.split("/")[0] in cases_a & cases_b]
    for k in keys:
        if k not in A.files or k not in B.files or A[k].shape != B[k].shape:
            bad.append(f"{k}: only in one, or shapes differ")
            continue
        x, y = A[k], B[k]
        both_nan = np.isnan(x) & np.isnan(y)
        d = float(np.max(np.abs(np.where(both_nan, 0.0, x - y)), initial=0.0))
        if np.any(np.isnan(x) != np.isnan(y)):
            d = float("inf")
        worst = max(worst, d)
        if d > 0.0:
            print(f"{k}: max |diff| {d:.3e}")
    for line in bad:
        print(line)
    print(f"{len(keys)} arrays; max abs difference over all: {worst:.3e}" + (f"; {len(bad)} mismatched" if bad else ""))
    return 0 if not bad and worst <= 1e-9 else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("save")
    s.add_argument("path", type=Path)
    s.add_argument("--only", nargs="*", default=None)
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    a = ap.parse_args(argv)
    if a.cmd == "save":
        save(a.path, a.only)
        return 0
    return compare(a.a, a.b)


if __name__ == "__main__":
    sys.exit(main())
