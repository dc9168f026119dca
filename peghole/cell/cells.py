"""Each cell's job module behind the one cell interface of ``cell.registry``: run(config, seed,
progress), its campaign record, its JSON summary, its terminal table, its run folder.

The job modules keep their own cores (``cycle.run_cycle``, ``insert_job.run_insert``,
``gantry_job.run_gantry``, ``plug_job.run_plug``, ``localize_job.run_localize``); this module
only adapts them, and imports each only when its cell runs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from peghole.cell.registry import hole_result
from peghole.cell.report import close_look_line, json_number

# --------------------------------------------------------------------------- arm: the FR3 cycle


def arm_run(job, seed: int, progress=None, hardware=None):
    from peghole.cell.cycle import run_cycle

    return run_cycle(job.model_copy(update={"seed": seed}, deep=True), progress, hardware=hardware)


def arm_summary(result) -> dict:
    return result.metrics()


def arm_record(result) -> dict:
    m = result.metrics()
    holes = [hole_result(h["name"], h["inserted"], localized=h["localized"], inserted=h["inserted"],
                         error_mm=h["error_mm"], plane_error_mm=h["plane_error_mm"],
                         axis_error_deg=h["axis_error_deg"], search_s=h["search_s"],
                         yaw_error_deg=json_number(h["yaw_error_deg"]),
                         failure_reason=h["failure_reason"], source=h["source"], depth_mm=h["depth_mm"],
                         peak_force_n=h["peak_force_n"], grasp_offset_mm=h["grasp_offset_mm"],
                         arrival_mm=json_number(h.get("arrival_mm")),
                         center_m=h["center_m"], axis=h["axis"], sigma_mm=json_number(h.get("sigma_mm")),
                         true_center_m=h.get("true_center_m"), true_axis=h.get("true_axis"))
             for h in m["holes"]]
    t = m["timings_s"]
    out = {"holes": holes, "draws": m["draws"],
           "detail": {"robot_s": t["robot"], "robot_total_s": t["robot_total"],
                      "robot_to_first_peg_s": t["robot_to_first_peg"], "next_best_view": m["next_best_view"],
                      "close_look": m["close_look"], "pose": m["pose"]},
           "timings_s": dict(t["compute"])}
    if m["pose"] is not None:  # the pose the cycle acted on (after the next-best view, when one was taken)
        out["pose"] = {k: m["pose"][k] for k in ("pose_found", "ambiguous", "margin")}
    return out


def arm_show(result, console) -> None:
    from peghole.cell.cycle_report import print_summary

    print_summary(result, console)


def arm_write(result, job, folder: Path) -> list[Path]:
    from peghole.cell.cycle_report import write_run_folder

    return write_run_folder(result, folder)


def arm_success(result) -> bool:
    return all(h.inserted for h in result.holes)


def arm_hole_names(job) -> list[str]:
    from peghole.cad import load_workpiece

    return [h.name for h in load_workpiece(job.scene.workpiece).holes]


# --------------------------------------------------------------------------- insert: one insertion


def first_hole(workpiece: str) -> str:
    from peghole.cad import load_workpiece

    return load_workpiece(workpiece).holes[0].name


def insert_run(job, seed: int, progress=None):
    from peghole.cell.insert_job import run_insert

    if progress:
        progress("building the workcell")
    return run_insert(job.model_copy(update={"seed": seed}, deep=True), progress)


def insert_summary(result) -> dict:
    return result.summary()


def insert_record(result) -> dict:
    r = result
    hole = hole_result(r.hole, r.success, inserted=r.success, search_s=r.search_s, failure_reason=r.failure_reason,
                       depth_mm=json_number(r.depth_mm), peak_force_n=json_number(r.peak_force_n),
                       peak_true_force_n=json_number(r.peak_true_force_n), position_error_mm=json_number(r.position_error_mm),
                       axis_error_deg_given=json_number(r.axis_error_deg))
    return {"holes": [hole], "draws": {}, "detail": {"real_time_factor": json_number(r.real_time_factor),
                                                     "contact_cpu_real_time_factor": json_number(r.contact_cpu_real_time_factor)},
            "timings_s": {"sim": r.sim_s, "wall": r.wall_s, "cpu": r.cpu_s}}


def insert_show(r, console) -> None:
    from rich.table import Table

    yaw = f", yaw {r.yaw_error_deg:g}° ({r.shape})" if getattr(r, "shape", "round") != "round" else ""
    table = Table(title=f"{r.hole}: estimate off by {r.position_error_mm:g} mm and {r.axis_error_deg:g}°{yaw}")
    for col in ("phase", "start (s)", "end (s)", "note"):
        table.add_column(col)
    for p in r.timeline:
        table.add_row(p["phase"], f"{p['t_start_s']:.3f}", f"{p['t_end_s']:.3f}", p["note"])
    console.print(table)
    search = f"{r.search_s:.2f} s" if r.search_s == r.search_s else "-"
    console.print(f"search {search}; peak contact force {r.peak_force_n:.1f} N estimated, {r.peak_true_force_n:.1f} N "
                  f"true; final depth {r.depth_mm:.2f} mm (controller {r.depth_estimated_mm:.2f} mm); "
                  f"real-time factor {r.real_time_factor:.1f}")
    console.print("[bold green]inserted[/]" if r.success else f"[bold red]failed:[/] {r.failure_reason}")


def insert_write(result, job, folder: Path) -> list[Path]:
    from peghole.cell.insert_job import write_json, write_plots

    out = _write_config(job, folder)
    write_json(result, folder / "result.json")
    out.append(folder / "result.json")
    if result.traces:
        out += write_plots(result, folder)
    return out


# --------------------------------------------------------------------------- gantry: the 2D cell


def gantry_run(cfg, seed: int, progress=None):
    from peghole.cell.gantry_calibrate import calibrated_cell
    from peghole.cell.gantry_job import run_gantry
    from peghole.cell.gantry_vision import learned_templates

    say = progress or (lambda s: None)
    cfg = cfg.model_copy(update={"seed": seed})
    cell_json = cfg.model_copy(update={"seed": 0, "missing": ()}).model_dump_json()  # run_gantry's cache key
    say("calibrating the top and side cameras")
    calibrated_cell(cell_json)  # cached per process: run_gantry finds them done
    say("learning the templates")
    learned_templates(cell_json)
    say("rendering, matching, picking and inserting")
    return run_gantry(cfg)


def gantry_summary(rep: dict) -> dict:
    from peghole.cell.gantry_report import jsonable

    return json.loads(json.dumps(rep, default=jsonable))


def gantry_record(rep: dict) -> dict:
    objects = {o["name"]: o for o in rep["objects"]}
    holes = []
    for p in rep["pegs"]:
        peg, hole = objects[f"peg_{p['shape']}"], objects[f"hole_{p['shape']}"]
        holes.append(hole_result(f"peg_{p['shape']}", p["inserted"], localized=peg["found"] and hole["found"],
                                 inserted=p["inserted"], error_mm=peg["position_error_mm"],
                                 plane_error_mm=peg["position_error_mm"], failure_reason=p["error"],
                                 angle_error_deg=json_number(peg.get("angle_error_deg")),
                                 hole_error_mm=json_number(hole.get("position_error_mm"))))
    return {"holes": holes, "draws": {}, "detail": {"n_commands": rep["n_commands"]},
            "timings_s": {"match": rep["match_time_s"], "wall": rep["wall_s"]}}


def gantry_show(rep: dict, console) -> None:
    from peghole.cell.gantry_report import format_report

    console.print(format_report(rep), markup=False, highlight=False)


def gantry_write(rep: dict, cfg, folder: Path) -> list[Path]:
    """config.yaml and gantry_matches.png (the matches over the undistorted top image); the report
    itself is report.json (cell.report), written for every cell."""
    from peghole.cell.overlays import draw_gantry_matches

    out = _write_config(cfg, folder)
    out.append(draw_gantry_matches(cfg, rep, folder / "gantry_matches.png"))
    return out


# --------------------------------------------------------------------------- plug: the eye-to-hand cell


def plug_run(job, seed: int, progress=None):
    from peghole.cell.plug_job import run_plug

    stages = {"calibrate": "calibrating the camera to the robot (eye-to-hand)",
              "segment": "rendering the depth image, segmenting it, estimating B's pose", "insert": "inserting A into B"}
    step = (lambda s: progress(stages.get(s, s))) if progress else None
    return run_plug(job.model_copy(update={"seed": seed}, deep=True), step)


def plug_record(rep: dict) -> dict:
    ins = rep.get("insertion") or {}
    hole = hole_result("bore", bool(rep.get("success", False)), localized=True, inserted=rep.get("success"),
                       error_mm=rep["hole_error_mm"], axis_error_deg=rep["axis_error_deg"],
                       search_s=ins.get("search_s"), failure_reason=ins.get("failure_reason"),
                       pose_error_mm=json_number(rep["pose_translation_error_mm"]),
                       pose_error_deg=json_number(rep["pose_rotation_error_deg"]), mask_dice=json_number(rep["mask_dice"]))
    key = {k: ins[k] for k in ("key_aligned", "key_misalignment_deg", "wrist_turn_deg") if k in ins}
    return {"holes": [hole], "draws": {}, "detail": {"segmenter": rep["segmenter"], "key_error_deg": rep.get("key_error_deg"),
                                                    **key},
            "timings_s": dict(rep["timings_s"])}


def plug_show(rep: dict, console) -> None:
    from peghole.cell.plug_job import format_report

    console.print(format_report(rep), markup=False, highlight=False)


def plug_write(rep: dict, job, folder: Path) -> list[Path]:
    """config.yaml and plug_segmentation.png (the mask against the truth, B at the estimated and
    the true pose); the report itself is report.json (cell.report)."""
    from peghole.cell.overlays import draw_plug

    out = _write_config(job, folder)
    out.append(draw_plug(job, rep, folder / "plug_segmentation.png"))
    return out


# --------------------------------------------------------------------------- localize: perception alone


def localize_run(job, seed: int, progress=None):
    from peghole.cell.localize_job import localize_trial

    return localize_trial(job.model_copy(update={"seed": seed}, deep=True), progress)


def localize_summary(run) -> dict:
    return run.report


def localize_success(run) -> bool:
    """Every hole localized on a pose that is found and not ambiguous."""
    reg = run.report["registration"]
    return reg["pose_found"] and not reg["ambiguous"] and all(h["localized"] for h in run.report["holes"])


def localize_record(run) -> dict:
    report, workpiece = run.report, run.workpiece  # the CAD the trial loaded
    T_true, T_nom = np.array(report["T_base_part_true"]), run.scan.T_base_part_nominal
    holes = []
    for h in report["holes"]:
        cad_true = workpiece.hole(h["name"]).transformed(T_true)  # the CAD hole where the part lies
        truth, axis = np.array(h["truth_m"]), cad_true.axis
        d = np.array(h["estimate_m"]) - truth
        plane = d - (d @ axis) * axis
        holes.append(hole_result(
            h["name"], h["localized"], localized=h["localized"], error_mm=h["error_mm"] if h["localized"] else None,
            plane_error_mm=float(np.linalg.norm(plane)) * 1e3 if h["localized"] else None,
            axis_error_deg=h["axis_error_deg"], failure_reason=None if h["localized"] else (h["note"] or "not localized"),
            center_m=h["estimate_m"], axis=h["axis_estimate"], source=h["source"], cad_error_mm=json_number(h["cad_error_mm"]), confidence=json_number(h["confidence"]),
            sigma_mm=json_number(h.get("sigma_mm")), yaw_sigma_deg=json_number(h.get("yaw_sigma_deg")),
            fabrication_mm=json_number(float(np.linalg.norm(truth - cad_true.center)) * 1e3), note=h["note"]))
    dxy = (T_true[:2, 3] - T_nom[:2, 3]) * 1e3
    dyaw = np.degrees(np.arctan2(T_true[1, 0], T_true[0, 0]) - np.arctan2(T_nom[1, 0], T_nom[0, 0]))
    return {
        "holes": holes,
        "draws": {"light": report["config"]["camera"]["light"], "offset_mm": [json_number(v, 2) for v in dxy],
                  "yaw_deg": json_number((dyaw + 180.0) % 360.0 - 180.0, 2)},
        "pose": {k: report["registration"][k] for k in ("pose_found", "ambiguous", "margin")},
        "detail": {"workpiece": report["workpiece"], "registration": report["registration"],
                   "views_used": report["views_used"], "close_look": report.get("close_look"),
                   "T_base_part_true": report["T_base_part_true"],
                   "T_base_part_estimated": report["T_base_part_estimated"]},
        "timings_s": dict(report["timings_s"]),
    }


def localize_show(run, console) -> None:
    from rich.table import Table

    report = run.report
    table = Table(title=f"{report['workpiece']}: holes in the base frame (seed {report['seed']})")
    for col in ("hole", "estimate (mm)", "truth (mm)", "error (mm)", "CAD only (mm)", "axis (deg)", "source", "conf."):
        table.add_column(col, justify="right")
    for h in report["holes"]:
        fmt = lambda v: " ".join(f"{x * 1e3:7.1f}" for x in v)  # noqa: E731
        table.add_row(h["name"], fmt(h["estimate_m"]), fmt(h["truth_m"]),
                      f"{h['error_mm']:.2f}" if h["localized"] else "not localized",
                      f"{h['cad_error_mm']:.2f}", f"{h['axis_error_deg']:.3f}", h["source"], f"{h['confidence']:.2f}")
    console.print(table)
    cp = report["config"]["camera_pose"]
    he, pv = cp["hand_eye"], cp["per_view"]
    console.print(f"simulated camera-pose error: hand-eye {he['translation_m'] * 1e3:.1f} mm / {he['rotation_deg']:.2f} deg "
                  f"(shared, {he['spread']}), robot {pv['translation_m'] * 1e3:.1f} mm / {pv['rotation_deg']:.2f} deg per "
                  f"view; registration fitness {report['registration']['fitness']:.2f}, "
                  f"rmse {report['registration']['rmse_mm']:.2f} mm")
    line = close_look_line(report.get("close_look"), "the wide scan's")
    if line:
        console.print(line)
    console.print("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in report["timings_s"].items()))


def localize_write(run, job, folder: Path) -> list[Path]:
    from peghole.cell.localize_job import save_localization

    return save_localization(run, folder)


def localize_hole_names(job) -> list[str]:
    from peghole.cad import load_workpiece

    return [h.name for h in load_workpiece(job.scene.workpiece).holes]


# ---------------------------------------------------------------------------


def _write_config(cfg, folder: Path) -> list[Path]:
    from peghole.config import write_config

    folder.mkdir(parents=True, exist_ok=True)
    return [write_config(cfg, folder / "config.yaml")]
