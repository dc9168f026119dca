"""Any part: localization and insertion over the procedural zoo, per family, beside today's
defaults in the same run.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/parts.py --seeds 3 [--families plate,insert+shaped]
        [--max-holes 2] [--json PATH] [--no-baseline]

A family ``F+shaped`` is family F's seeds from ``zoo.SHAPED_FROM`` on (``--first-seed`` counts from
there): blocks and inserts whose holes are a third square or rectangular (yawed); ``F+keyed`` its
seeds from ``zoo.KEYED_FROM``, where half the round holes of 8 mm and more have a key slot too. Keyed
holes are inserted first, then shaped ones.

Per family and seed (part ``zoo:FAMILY:SEED``, placed by the seed ±15 cm / ±20 deg, fabrication
deviation 1.5 mm, the localize cell's camera-pose errors):

* localize — the localize cell with the settings derived from the part
  (peghole.perception.part_settings) and, as the baseline, with the defaults as they were
  (``derive_from_part=False``), both perception alone: the per-view robot error (0.5 mm / 0.15 deg
  RMS) but no shared hand-eye error. The row ``derived+he`` adds the cell's default shared
  hand-eye error (1 mm / 0.3 deg RMS), which moves every view alike: at 0.3 m its 0.3 deg alone
  is 1.6 mm at the part, an error of the calibration that no scan removes. A gross failure: the cell raised, a hole was not localized or
  came out more than 5 mm off. Hole error: every localized hole's 3D error, mm; "CAD only": the
  same holes by the CAD transfer alone.
* insert — the first ``--max-holes`` holes of the part, each through the insert cell (start
  above the hole, estimate off by 1 mm / 0.5 deg, clearance drawn in 0.1-0.5 mm, grasp off by
  0.5 mm / 0.5 deg). With the hole's own depth (peghole.control.insert_plan): refused holes
  counted (at the default 30 mm stick-out), then inserted with a grasp sized to the hole
  (stick-out target + 13 mm); judged at the hole's success depth. A hole the hand (body and
  fingers, swept down the axis) would touch at every turn is refused ("hand refused"). Baseline: the seed's fixed
  stroke (1 + 7 mm) judged at 7 mm ("counted"), and whether it reached the hole's success
  depth ("really"). "hand touched": trials where the hand's boxes (body, fingers) held more than
  1 mm³ of the part at a true pose sampled every 20 ms in contact (the simulated hand collides only
  with the hole module and the table, so this is measured against the part's mesh afterwards).

Prints one table per stage; ``--json`` writes every trial plus commit, CPU, wall, load and peak
RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import numpy as np

import cpu_clock  # the machine's facts for the JSON (a sibling module: benchmarks/ is on sys.path)

from peghole.cad import zoo
from peghole.cell.registry import load
from peghole.config import LocalizeJob, PoseError
from peghole.errors import InsertionRefused, PegholeError

GROSS_MM = 5.0
HAND_TOUCH_MM3 = 1.0  # the hand touched the part: more than this of it inside the hand's boxes at a sampled pose
VARIANTS = {"+shaped": zoo.SHAPED_FROM, "+keyed": zoo.KEYED_FROM}  # a row's suffix: its first part seed
DEFAULT_FAMILIES = (*zoo.FAMILIES, *(f"{f}{v}" for v in VARIANTS for f in ("block", "insert")))


def zoo_part(family: str, seed: int) -> tuple[str, int]:
    """(the zoo family, the part's seed) of a row ``family`` (``F``, ``F+shaped``, ``F+keyed``) at ``seed``."""
    for suffix, first in VARIANTS.items():
        if family.endswith(suffix):
            return family[: -len(suffix)], first + seed
    return family, seed


SETTINGS = {"derived": (True, False), "derived+he": (True, True), "defaults": (False, False)}  # (derive, hand-eye)


def localize_trial(family: str, seed: int, settings: str) -> dict:
    from peghole.cell.localize_job import localize_trial as trial

    derive, hand_eye = SETTINGS[settings]
    name, part_seed = zoo_part(family, seed)
    job = LocalizeJob.model_validate({"seed": part_seed, "scene": {"workpiece": f"zoo:{name}:{part_seed}"}})
    if not hand_eye:
        job.camera_pose.hand_eye = PoseError()
    t0 = time.perf_counter()
    try:
        r = trial(job, derive_from_part=derive).report
    except PegholeError as e:
        return {"family": family, "seed": seed, "settings": settings, "gross": True, "error": str(e)[:300],
                "wall_s": time.perf_counter() - t0, "holes": []}
    holes = [{"name": h["name"], "localized": h["localized"], "error_mm": h["error_mm"],
              "cad_error_mm": h["cad_error_mm"], "source": h["source"]} for h in r["holes"]]
    gross = any((not h["localized"]) or h["error_mm"] > GROSS_MM for h in holes)
    return {"family": family, "seed": seed, "settings": settings, "gross": gross, "holes": holes,
            "fitness": r["registration"]["fitness"], "views": len(r["views_used"]),
            "distance_m": r["config"]["scan"]["distance_m"], "wall_s": time.perf_counter() - t0}


def insert_trials(family: str, seed: int, max_holes: int, baseline: bool, part_yaw_deg: float = 0.0,
                  hand_turn: bool = True) -> list[dict]:
    from peghole.cell.insert_job import plan_for
    from peghole.control.skill_config import SkillConfig
    from peghole.sim.workcell import WorkcellConfig

    cell = load("insert")
    name, seed = zoo_part(family, seed)
    wp = zoo.part(name, seed)
    rng = np.random.default_rng(np.random.SeedSequence([7, seed, zoo.FAMILIES.index(name)]))
    out = []
    for hole in sorted(wp.holes, key=lambda h: (h.key is None, h.shape == "round"))[:max_holes]:  # keyed, shaped first
        clearance = round(float(rng.uniform(0.0001, 0.0005)), 5)
        base = dict(workpiece=f"zoo:{name}:{seed}", hole=hole.name, position_error_m=0.001, axis_error_deg=0.5,
                    seed=seed, start="above", record=False, hand_turn=hand_turn)
        wc = {"clearance_m": clearance, "grasp": {"offset_m": 0.0005, "tilt_deg": 0.5}, "part_yaw_deg": part_yaw_deg}
        rec = {"family": family, "seed": seed, "hole": hole.name, "shape": "keyed" if hole.key else hole.shape,
               "diameter_mm": hole.diameter * 1e3,
               "hole_depth_mm": hole.depth * 1e3, "through": hole.through, "clearance_mm": clearance * 1e3}
        try:
            plan_for(hole, WorkcellConfig(**wc), SkillConfig(), wp.mesh)
            rec["refused_default_grasp"] = None
        except InsertionRefused as e:
            rec["refused_default_grasp"] = str(e)
        plan = plan_for(hole, WorkcellConfig(clearance_m=clearance, grasp={"stickout_m": 0.06}, peg_length_m=0.1),
                        SkillConfig())
        stickout = round(max(0.03, plan.target_m + 0.013), 4)
        wc_sized = wc | {"grasp": wc["grasp"] | {"stickout_m": stickout}, "peg_length_m": round(stickout + 0.02, 4)}
        t0 = time.perf_counter()
        try:
            r = cell.run(cell.config.model_validate(base | {"workcell": wc_sized}), seed)
            rec.update(inserted=bool(r.success), depth_mm=r.depth_mm, target_mm=plan.target_m * 1e3,
                       success_depth_mm=plan.success_m * 1e3, failure=r.failure_reason, search_s=r.search_s,
                       peak_true_force_n=r.peak_true_force_n, stickout_mm=stickout * 1e3,
                       key_misalignment_deg=r.key_misalignment_deg, hand_overlap_mm3=r.hand_overlap_mm3)
        except InsertionRefused as e:  # the sized grasp: only the hand's clearance can refuse it
            rec.update(inserted=False, failure=f"refused: {e}", hand_refused="the hand would touch" in str(e))
        rec["wall_s"] = time.perf_counter() - t0
        if baseline:
            seed_skill = {"insert": {"depth_m": 0.007, "seated_m": 0.0075}}
            try:
                rb = cell.run(cell.config.model_validate(base | {"workcell": wc, "skill": seed_skill,
                                                                 "min_depth_m": 0.007}), seed)
                rec.update(baseline_counted=bool(rb.success), baseline_depth_mm=rb.depth_mm,
                           baseline_really=bool(rb.success and rb.depth_mm >= plan.success_m * 1e3),
                           baseline_failure=rb.failure_reason)
            except InsertionRefused as e:  # the seed's stroke deeper than the grasp allows
                rec.update(baseline_counted=False, baseline_really=False, baseline_failure=f"refused: {e}")
        out.append(rec)
    return out


def _fmt(xs, f="{:.2f}") -> str:
    return f.format(float(np.mean(xs))) if len(xs) else "-"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--families", default=",".join(DEFAULT_FAMILIES))
    ap.add_argument("--max-holes", type=int, default=2)
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--skip", default="", help="stages to skip: localize, insert")
    ap.add_argument("--part-yaw-deg", type=float, default=0.0, help="insert: the part turned this much on the table")
    ap.add_argument("--no-hand-turn", action="store_true", help="insert: the wrist as the IK leaves it (hand_turn off)")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    fams = [f for f in a.families.split(",") if f]
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    wall0, cpu0, load0 = time.perf_counter(), time.process_time(), os.getloadavg()
    loc, ins = [], []
    for fam in fams:
        for s in seeds:
            if "localize" not in a.skip:
                for settings in (["derived", "derived+he"] if a.no_baseline else SETTINGS):
                    loc.append(localize_trial(fam, s, settings))
                    t = loc[-1]
                    print(f"localize {fam}:{s} {settings}: "
                          f"{'GROSS ' + t.get('error', '') if t['gross'] else 'ok'} "
                          f"{[round(h['error_mm'], 2) for h in t['holes']]} {t['wall_s']:.1f} s", flush=True)
            if "insert" not in a.skip:
                for r in insert_trials(fam, s, a.max_holes, not a.no_baseline, a.part_yaw_deg, not a.no_hand_turn):
                    ins.append(r)
                    print(f"insert {fam}:{s} {r['hole']} {r['shape']} d{r['diameter_mm']:.1f} "
                          f"{'through' if r['through'] else 'blind'} "
                          f"{r['hole_depth_mm']:.1f} mm: {'inserted' if r['inserted'] else r['failure']} "
                          f"({r.get('depth_mm', float('nan')):.1f} mm) baseline "
                          f"{r.get('baseline_counted')}/{r.get('baseline_really')} {r['wall_s']:.1f} s", flush=True)
    wall, cpu, load1 = time.perf_counter() - wall0, time.process_time() - cpu0, os.getloadavg()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    if loc:
        print("\nlocalization (zoo:FAMILY:SEED; per-view error 0.5 mm / 0.15 deg; +he: shared hand-eye 1 mm / 0.3 deg)")
        print(f"{'family':13} {'settings':10} {'runs':>4} {'gross':>5} {'holes':>5} {'err mean':>8} {'err max':>7} "
              f"{'CAD only':>8} {'rim used':>8}")
        for fam in fams:
            for settings in SETTINGS:
                ts = [t for t in loc if t["family"] == fam and t["settings"] == settings]
                if not ts:
                    continue
                hs = [h for t in ts for h in t["holes"] if h["localized"]]
                e = [h["error_mm"] for h in hs]
                print(f"{fam:13} {settings:10} {len(ts):4d} {sum(t['gross'] for t in ts):5d} "
                      f"{len(hs):5d} {_fmt(e):>8} {(f'{max(e):.2f}' if e else '-'):>7} "
                      f"{_fmt([h['cad_error_mm'] for h in hs]):>8} {sum(h['source'] == 'rim' for h in hs):8d}")
    if ins:
        print("\ninsertion (the hole's own depth; baseline: the seed's 1 + 7 mm, judged at 7 mm)")
        print(f"{'family':13} {'holes':>5} {'refused@30mm':>12} {'hand refused':>12} {'inserted':>8} {'depth mm':>8} "
              f"{'baseline counted':>16} {'baseline really':>15} {'keyed+shaped in/holes':>21} {'hand touched':>12}")
        for fam in fams:
            rs = [r for r in ins if r["family"] == fam]
            if not rs:
                continue
            base_c = sum(bool(r.get("baseline_counted")) for r in rs)
            base_r = sum(bool(r.get("baseline_really")) for r in rs)
            print(f"{fam:13} {len(rs):5d} {sum(r['refused_default_grasp'] is not None for r in rs):12d} "
                  f"{sum(bool(r.get('hand_refused')) for r in rs):12d} "
                  f"{sum(r['inserted'] for r in rs):8d} {_fmt([r['depth_mm'] for r in rs if r['inserted']], '{:.1f}'):>8} "
                  f"{(f'{base_c}' if not a.no_baseline else '-'):>16} {(f'{base_r}' if not a.no_baseline else '-'):>15} "
                  f"{sum(r['inserted'] for r in rs if r['shape'] != 'round'):>13}/{sum(r['shape'] != 'round' for r in rs)} "
                  f"{sum(r.get('hand_overlap_mm3', 0.0) > HAND_TOUCH_MM3 for r in rs):12d}")
        n = len(ins)
        tried = [r for r in ins if not r.get("hand_refused")]
        print(f"all: {sum(r['inserted'] for r in tried)}/{len(tried)} inserted to the hole's depth where the hand "
              f"clears the part ({n - len(tried)} refused: the hand would touch it)"
              + ("" if a.no_baseline else f"; baseline {sum(bool(r.get('baseline_really')) for r in ins)}/{n} really, "
                                          f"{sum(bool(r.get('baseline_counted')) for r in ins)}/{n} counted"))
    print(f"\nwall {wall:.0f} s, CPU {cpu:.0f} s, load average {load0[0]:.2f} -> {load1[0]:.2f}, peak RSS {rss:.0f} MiB, "
          f"commit {cpu_clock.commit()}")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({
            "command": "benchmarks/parts.py " + " ".join(f"--{k.replace('_', '-')}={v}" for k, v in vars(a).items()),
            **cpu_clock.machine(), "wall_s": wall, "cpu_s": cpu, "load_average": [load0, load1], "peak_rss_mib": rss,
            "localize": loc, "insert": ins}, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
