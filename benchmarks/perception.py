"""Perception benchmark: random placements of the panel, simulated D435 scans, localization.

Prints hole position error (with and without the direct hole measurement), axis error, gross
failures, stage timings and peak memory for peghole's default pipeline and, in the same run, for
the seed's configuration (camera-0 anchoring, CAD transfer only, RANSAC only) as the baseline.

    python benchmarks/perception.py --trials 20             # perception alone (no hand-eye error)
    python benchmarks/perception.py --trials 20 --hand-eye  # plus 1 mm / 0.3 deg shared error
    python benchmarks/perception.py --trials 20 --seed-size # 8 x 480x240 = 921,600 points
    python benchmarks/perception.py --trials 8 --faces any_stable --workpiece panel plate zoo:plate:0 zoo:bracket:0 \
        --json out.json                                      # any face up (issue #17), prior-free

    python benchmarks/perception.py --world hard --ablation --trials 8 --workpiece panel plate \
        --json out.json                                      # hard world (issue #18): each effect alone on

    python benchmarks/perception.py --trials 10 --placement anywhere --faces any_stable --distractors 4 \
        --workpiece panel plate zoo:plate:0 zoo:bracket:0 zoo:insert:0 --json out.json
                                                             # issue #16: no prior, 0-4 other objects, beside
                                                             # the prior-based method and the seed's Algorithm 1

``--placement anywhere``: the part dropped anywhere (+-25 cm, any yaw; on its own face unless
``--faces any_stable``), localized without a prior (ours), beside, on the same scans, today's
prior-based method (the nominal pose as prior, its bounds widened to the work area and any yaw)
and the seed's Algorithm 1 (FPFH + RANSAC + ICP, camera-0 anchoring, holes from the CAD, the same
widened bounds). ``--distractors N``: trial k has (seed0 + k) mod (N + 1) other objects (boxes,
cylinders; peghole.sim.randomize.random_distractors), 0..N in turn.

``--world hard``: the simulated hard world (peghole.config.WorldConfig: D435 flying pixels, IR
shadows, z^2 bias, temporal noise, clustered dropouts; the table and the part tilted), beside the
nominal world on the same seeds (the upper bound); ``--ablation`` adds one row per effect alone on.

``--faces any_stable``: the part dropped anywhere (+-scene.max_offset_m: 15 cm, any yaw) on any of its stable faces,
drawn by their quasi-static probability (peghole.cad.resting); localized without a prior over
every stable face, beside today's prior-free search on the nominal face only, on the same scans.
A gross failure: the cell raised (not found), a hole not localized, or one more than 5 mm off;
"accepted wrong": a gross hole on a pose reported found and not ambiguous.
"""

from __future__ import annotations

import argparse
import resource
import sys
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peghole.cad import load_workpiece  # noqa: E402
from peghole.cell.localize_job import localize_trial  # noqa: E402
from peghole.cell.registry import load  # noqa: E402
from peghole.config import LocalizeJob, PoseError, WorldConfig  # noqa: E402
from peghole.errors import PegholeError  # noqa: E402
from peghole.perception.pipeline import STAGES  # noqa: E402
from peghole.sensors.artifacts import SWITCHES  # noqa: E402

GROSS_MM = 5.0
args_verbose = False


def seed_config(job: LocalizeJob) -> LocalizeJob:
    """The same job with seed 000's Algorithm 1 (peghole.perception.seed_profile: camera-0
    anchoring, FPFH + RANSAC + ICP, holes from the CAD)."""
    from peghole.perception.seed_profile import seed_config as seed_perception

    j = job.model_copy(deep=True)
    j.perception = seed_perception(job.perception)
    j.next_best_view.enabled = False  # the seed takes no extra view
    return j


def run(job: LocalizeJob, trials: int, seed0: int, workpiece: str, distractors: int = 0, keep_prior: bool = False,
        seeds: list[int] | None = None) -> dict:
    """``trials`` runs of the localize cell (`peghole run --cell localize`), seeds seed0, seed0+1, ...
    (or the given ``seeds``): the same scans for every config given the same seeds;
    ``distractors``: seed mod (N + 1) other objects on the table."""
    cell = load("localize")
    job = job.model_copy(deep=True)
    job.scene.workpiece = workpiece
    n_holes = len(load_workpiece(workpiece).holes)
    err, cad_err, axis, gross, times = [], [], [], 0, {s: [] for s in (*STAGES, "total")}
    per_trial = []
    for k in range(trials):
        seed = seeds[k] if seeds else seed0 + k
        if distractors:
            job.scene.distractors = seed % (distractors + 1)
        t0 = time.perf_counter()
        try:
            rep = (localize_trial(job.model_copy(update={"seed": seed}, deep=True), keep_prior=True).report
                   if keep_prior else cell.run(job, seed).report)  # keep_prior: the nominal pose as a prior anyway
        except PegholeError as e:
            gross += n_holes
            per_trial.append({"seed": seed, "failed": str(e)[:200], "gross_holes": n_holes,
                              "distractors": job.scene.distractors, "wall_s": time.perf_counter() - t0})
            print(f"  trial {k}: failed: {str(e)[:120]}", file=sys.stderr)
            continue
        for s in times:
            times[s].append(rep["timings_s"][s])
        bad = sum(1 for h in rep["holes"] if not h["localized"] or h["error_mm"] > GROSS_MM)
        reg = rep.get("registration", {})
        per_trial.append({"seed": seed, "face_true": rep.get("face_true"), "face_found": reg.get("face"),
                          "ambiguous": reg.get("ambiguous"), "gross_holes": bad,
                          "errors_mm": [h["error_mm"] for h in rep["holes"]], "distractors": job.scene.distractors,
                          "cad_errors_mm": [h["cad_error_mm"] for h in rep["holes"]],
                          "sources": [h["source"] for h in rep["holes"]], "margin": reg.get("margin"),
                          "wall_s": time.perf_counter() - t0,
                          "next_best_view": (rep.get("next_best_view") or {}).get("outcome"),
                          "close_look": bool(rep.get("close_look", {}).get("taken")),
                          "close_look_moved_mm": rep.get("close_look", {}).get("moved_mm"),
                          "close_look_turned_deg": rep.get("close_look", {}).get("turned_deg"),
                          "accepted_wrong": bool(bad and reg.get("pose_found") and not reg.get("ambiguous"))})
        for h in rep["holes"]:
            if not h["localized"] or h["error_mm"] > GROSS_MM:
                gross += 1
            if args_verbose and (not h["localized"] or h["error_mm"] > 2.0):
                print(f"  trial {k} {h['name']}: {h['source']} error {h['error_mm']:.2f} mm, CAD "
                      f"{h['cad_error_mm']:.2f} mm, confidence {h['confidence']:.2f}", file=sys.stderr)
            if h["localized"]:
                err.append(h["error_mm"])
                axis.append(h["axis_error_deg"])
            cad_err.append(h["cad_error_mm"])
    return dict(err=np.array(err), cad=np.array(cad_err), axis=np.array(axis), gross=gross, n_holes=n_holes,
                times={s: np.array(v) for s, v in times.items()}, trials=per_trial)


def row(name: str, a: np.ndarray) -> str:
    if len(a) == 0:
        return f"{name:<34} {'-':>8} {'-':>8} {'-':>8}"
    return f"{name:<34} {a.mean():8.2f} {np.median(a):8.2f} {a.max():8.2f}"


def world_modes(job: LocalizeJob, ablation: bool) -> list[tuple[str, LocalizeJob]]:
    """The hard world and the nominal one (the upper bound), each with the table plane known
    (z = table_z, the views levelled onto it) and fitted from the scan; with ``ablation`` each
    effect alone on in an otherwise nominal world (the table tilt with either table model);
    every one on the same seeds."""
    def with_world(world: WorldConfig, table_plane: str | None = None) -> LocalizeJob:
        j = job.model_copy(deep=True)
        j.world = world
        if table_plane is not None:
            j.perception.preprocess.table_plane = table_plane
        return j

    modes = [("hard, table fitted", with_world(WorldConfig(profile="hard"), "fitted")),
             ("hard, table known", with_world(WorldConfig(profile="hard"), "known")),
             ("nominal, table fitted", with_world(WorldConfig(), "fitted")),
             ("nominal, table known", with_world(WorldConfig(), "known"))]
    if ablation:
        for name in SWITCHES:
            cam = WorldConfig().camera.model_copy(update={name: True})
            modes.append((f"  only {name}", with_world(WorldConfig(camera=cam))))
        modes.append(("  only table_tilt", with_world(WorldConfig(table_tilt=True))))
        modes.append(("  only table_tilt, fitted", with_world(WorldConfig(table_tilt=True), "fitted")))
        modes.append(("  only part_tilt", with_world(WorldConfig(part_tilt=True))))
    return modes


def world_table(out: dict, trials: int) -> None:
    """One table: a row per world, per workpiece hole error mean / max and gross failures."""
    parts = list(out)
    head = f"{'world (simulated)':<26}" + "".join(f" | {p + ' mean':>11} {'max':>6} {'gross':>7}" for p in parts)
    print("\n== hole position error (mm) by world, " + f"{trials} seeds each\n" + head + "\n" + "-" * len(head))
    for mode in out[parts[0]]:
        cells = []
        for p in parts:
            r = out[p][mode]
            e = np.array(r["err_mm"])
            cells.append(f" | {e.mean() if len(e) else float('nan'):11.2f} {e.max() if len(e) else float('nan'):6.2f} "
                         f"{str(r['gross']) + '/' + str(r['holes']):>7}")
        print(f"{mode:<26}" + "".join(cells))


def faces_config(job: LocalizeJob) -> LocalizeJob:
    """Today's prior-free search on the same scans: the nominal face only."""
    j = job.model_copy(deep=True)
    j.perception.localize.rest_faces = "nominal"
    return j


def prior_config(job: LocalizeJob, seed_method: bool = False) -> LocalizeJob:
    """Today's prior-based localization on a part dropped anywhere: the nominal pose taken as a
    prior anyway, its bounds widened to the work area (+-max_offset_m) and any yaw (180 deg);
    ``seed_method``: the same with seed 000's Algorithm 1 (``seed_config``)."""
    j = seed_config(job) if seed_method else job.model_copy(deep=True)
    lc = j.perception.localize
    lc.placement_prior = "nominal"  # kept by localize_trial(keep_prior=True) (see run)
    lc.max_offset_m = max(lc.max_offset_m, j.scene.max_offset_m)
    lc.max_tilt_deg = 180.0
    return j


def summary_table(out: dict, trials: int) -> None:
    """One row per (workpiece, method): gross holes, wrong poses accepted, ambiguous, not found,
    hole error mean / max, median wall time per localization (the cell's whole trial)."""
    print(f"\n== summary over {trials} placements each (gross: > {GROSS_MM:.0f} mm or not localized or not found;"
          " wrong accepted: a gross hole on a pose found and not ambiguous)")
    print("   mean / max: every localized hole, ambiguous poses included; decided: the holes of poses found and not "
          "ambiguous; nbv: ambiguous poses decided by one more view / given one (peghole.perception.next_best_view, a "
          "free camera); close: trials measured on a close look (peghole.perception.close_look)")
    head = (f"{'workpiece':<15} {'method':<40} {'gross':>8} {'wrong acc':>9} {'ambig':>5} {'not found':>9} "
            f"{'mean mm':>8} {'max mm':>7} {'decided mean/max':>16} {'nbv':>5} {'close':>5} {'s/loc':>6}")
    print(head + "\n" + "-" * len(head))
    for wp, modes in out.items():
        for name, r in modes.items():
            t = r["trials"]
            e = np.array(r["err_mm"])
            dec = np.array([v for x in t if "errors_mm" in x and not x.get("ambiguous") for v in x["errors_mm"]
                            if np.isfinite(v)])
            dec_s = f"{dec.mean():.2f} / {dec.max():.2f}" if len(dec) else "-"
            wall = np.median([x["wall_s"] for x in t]) if t and "wall_s" in t[0] else float("nan")
            nbv = [x["next_best_view"] for x in t if x.get("next_best_view")]
            nbv_s = f"{sum(o.startswith('decided') for o in nbv)}/{len(nbv)}"
            print(f"{wp:<15} {name:<40} {str(r['gross']) + '/' + str(r['holes']):>8} "
                  f"{sum(bool(x.get('accepted_wrong')) for x in t):>9} {sum(bool(x.get('ambiguous')) for x in t):>5} "
                  f"{sum('failed' in x for x in t):>9} {e.mean() if len(e) else float('nan'):8.2f} "
                  f"{e.max() if len(e) else float('nan'):7.2f} {dec_s:>16} {nbv_s:>5} "
                  f"{sum(bool(x.get('close_look')) for x in t):>5} {wall:6.1f}")


def report(results: dict, trials: int) -> None:
    for name, r in results.items():
        print(f"\n== {name}")
        print(f"{'metric':<34} {'mean':>8} {'median':>8} {'max':>8}")
        print(row("hole position error (mm)", r["err"]))
        print(row("  CAD transfer only (mm)", r["cad"]))
        print(row("axis error (deg)", r["axis"]))
        for s, v in r["times"].items():
            print(row(f"time {s} (s)", v))
        print(f"gross failures (> {GROSS_MM:.0f} mm or not localized): {r['gross']} of {trials * r['n_holes']} holes")
        print(f"  accepted wrong (found, not ambiguous): {sum(t.get('accepted_wrong', False) for t in r['trials'])}; "
              f"ambiguous: {sum(bool(t.get('ambiguous')) for t in r['trials'])}; "
              f"not found: {sum('failed' in t for t in r['trials'])}")
        for t in r["trials"]:
            if t.get("next_best_view"):
                print(f"  seed {t['seed']}: next-best view {t['next_best_view']}; gross holes {t['gross_holes']}")
        faced = [t for t in r["trials"] if t.get("face_true") not in (None, "nominal")]
        if any(t.get("face_true") for t in r["trials"]):
            bad_other = sum(1 for t in faced if t["gross_holes"])
            print(f"  on another face than the nominal: {len(faced)} trials, {bad_other} with a gross hole; "
                  f"accepted wrong (found, not ambiguous): {sum(t.get('accepted_wrong', False) for t in r['trials'])}; "
                  f"ambiguous: {sum(bool(t.get('ambiguous')) for t in r['trials'])}")
    if len(results) >= 2:
        (na, a), (nb, b) = list(results.items())[:2]
        print(f"\n== ratios {na} / {nb} (same run)")
        for key, label in (("err", "mean hole error"), ("axis", "mean axis error")):
            if len(a[key]) and len(b[key]):
                print(f"{label:<34} {a[key].mean() / b[key].mean():8.2f}")
        if len(a["times"]["total"]) and len(b["times"]["total"]):
            print(f"{'median total time':<34} {np.median(a['times']['total']) / np.median(b['times']['total']):8.2f}")


def main() -> None:
    import json
    import os

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed0", type=int, default=1000)
    ap.add_argument("--seeds", type=int, nargs="+", default=None,
                    help="these trial seeds instead of --trials from --seed0 (e.g. the ambiguous ones of a run)")
    ap.add_argument("--workpiece", nargs="+", default=["panel"])
    ap.add_argument("--hand-eye", action="store_true", help="add the shared 1 mm / 0.3 deg camera error")
    ap.add_argument("--seed-size", action="store_true", help="8 views of 480x240 (921,600 points, the seed's size)")
    ap.add_argument("--faces", choices=("own", "any_stable"), default="own",
                    help="any_stable: dropped anywhere on any stable face, localized without a prior (issue #17)")
    ap.add_argument("--placement", choices=("nominal", "anywhere"), default="nominal",
                    help="anywhere: +-25 cm, any yaw, no prior (issue #16), beside the prior-based method and "
                         "the seed's Algorithm 1 on the same scans")
    ap.add_argument("--distractors", type=int, default=0, help="trial k: (seed0 + k) mod (N + 1) other objects")
    ap.add_argument("--world", choices=("nominal", "hard"), default="nominal",
                    help="hard: the hard simulated world (issue #18) beside the nominal one, on the same seeds")
    ap.add_argument("--ablation", action="store_true", help="with --world hard: also each effect alone on")
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                    help="override a config field, e.g. perception.reconstruct.anchor=fit")
    ap.add_argument("-v", "--verbose", action="store_true", help="print every hole worse than 2 mm")
    args = ap.parse_args()
    if args.seeds:
        args.trials = len(args.seeds)
    global args_verbose
    args_verbose = args.verbose
    job = LocalizeJob()
    if not args.hand_eye:
        job.camera_pose.hand_eye = PoseError()
    if args.seed_size:
        job.camera.width, job.camera.height = 480, 240
    if args.faces == "any_stable" or args.placement == "anywhere":
        job.scene.placement = "anywhere"
    if args.placement == "anywhere":  # the issue's +-25 cm (--faces any_stable alone keeps the scene's +-15 cm)
        job.scene.max_offset_m = max(job.scene.max_offset_m, 0.25)
    if args.faces == "any_stable":
        job.scene.faces = "any_stable"
    for item in args.set:
        path, value = item.split("=", 1)
        *parents, leaf = path.split(".")
        obj = job
        for name in parents:
            obj = getattr(obj, name)
        setattr(obj, leaf, yaml.safe_load(value))
    wall0, cpu0, load0 = time.perf_counter(), time.process_time(), os.getloadavg()
    out = {}
    for workpiece in args.workpiece:
        place = (f"anywhere (+-{job.scene.max_offset_m * 1e2:.0f} cm, any yaw), "
                 f"{'any stable face' if args.faces == 'any_stable' else 'its own face'}"
                 + (f", 0-{args.distractors} distractors" if args.distractors else "")
                 if job.scene.placement == "anywhere" else
                 f"+-{job.scene.max_offset_m * 1e3:.0f} mm, +-{job.scene.max_yaw_deg:.0f} deg")
        print(f"\n######## perception benchmark: {args.trials} placements of {workpiece} ({place}), fabrication "
              f"{job.scene.fabrication_m * 1e3:.1f} mm, "
              f"{job.scan.n_views} x {job.camera.width}x{job.camera.height} views, light {job.camera.light}, camera error "
              f"shared {job.camera_pose.hand_eye.translation_m * 1e3:.1f} mm/{job.camera_pose.hand_eye.rotation_deg:.2f} deg"
              f" + per view {job.camera_pose.per_view.translation_m * 1e3:.1f} mm/{job.camera_pose.per_view.rotation_deg:.2f}"
              " deg (RMS)")
        if args.world == "hard":
            modes = world_modes(job, args.ablation)
        elif args.placement == "anywhere":
            modes = [("prior-free (ours)", job)] + ([] if args.no_baseline else
                                                    [("prior-based, bounds widened", prior_config(job)),
                                                     ("seed Alg. 1, bounds widened", prior_config(job, True))])
        elif args.faces == "any_stable":
            modes = [("prior-free, every stable face", job)] + (
                [] if args.no_baseline else [("prior-free, nominal face only (before)", faces_config(job))])
        else:
            modes = [("peghole", job)] + ([] if args.no_baseline else [("seed-like baseline", seed_config(job))])
        results = {}
        for name, j in modes:
            t0 = time.perf_counter()
            results[name] = run(j, args.trials, args.seed0, workpiece, args.distractors, seeds=args.seeds,
                                keep_prior=name.startswith(("prior-based", "seed Alg. 1")))
            print(f"  [{name}: {time.perf_counter() - t0:.0f} s wall]", file=sys.stderr)
        if args.world != "hard":
            report(results, args.trials)
        out[workpiece] = {name: {"gross": r["gross"], "holes": args.trials * r["n_holes"], "err_mm": r["err"].tolist(),
                                 "cad_err_mm": r["cad"].tolist(), "trials": r["trials"]} for name, r in results.items()}
    if args.world == "hard":
        world_table(out, args.trials)
    else:
        summary_table(out, args.trials)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    wall, cpu, load1 = time.perf_counter() - wall0, time.process_time() - cpu0, os.getloadavg()
    print(f"\nwall {wall:.0f} s, CPU {cpu:.0f} s, load average {load0[0]:.2f} -> {load1[0]:.2f}, peak resident memory "
          f"{rss:.0f} MB")
    if args.json:
        import cpu_clock

        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"argv": sys.argv[1:], **cpu_clock.machine(), "wall_s": wall,
                                         "cpu_s": cpu, "load_average": [load0, load1], "peak_rss_mib": rss,
                                         "results": out}, indent=1, default=float))


if __name__ == "__main__":
    import cpu_clock  # CPU time beside wall time, printed at exit

    cpu_clock.report_at_exit()
    main()
