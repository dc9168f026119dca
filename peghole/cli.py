"""peghole's command line (typer). Heavy modules are imported inside the commands."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path

import typer

from peghole.cli_common import fail as _fail

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Vision-guided peg-in-hole assembly: scan, localize holes against CAD, insert compliantly.")


@app.callback()
def main() -> None:
    """peghole: vision-guided peg-in-hole assembly."""


class Light(str, Enum):
    normal = "normal"
    dim = "dim"
    bright = "bright"




@app.command()
def localize(
    workpiece: str = typer.Option("panel", help="built-in part (panel, plate), a part YAML file or a STEP/IGES file"
                                  " (with --cloud/--views also a bare mesh file: pose only)"),
    seed: int = typer.Option(0, help="random seed: placement, fabrication, noise, registration"),
    views: str = typer.Option("8", help="number of simulated scan views, or a folder of recorded views "
                                        "(poses.yaml: per view a cloud file and T_base_cam in metres)"),
    cloud: Path | None = typer.Option(None, help="a recorded scan instead of a simulated one: PLY, PCD, XYZ, NPY "
                                                 "or a depth PNG with --intrinsics"),
    units: str | None = typer.Option(None, help="units of the recorded scan: mm or m (default m; views: poses.yaml)"),
    roi: str | None = typer.Option(None, help="recorded scan: region of interest xmin,xmax,ymin,ymax,zmin,zmax "
                                              "in the scan's units"),
    intrinsics: Path | None = typer.Option(None, help="depth-image intrinsics: YAML with fx, fy, cx, cy, width, "
                                                      "height, or a peghole calibration file"),
    max_offset_mm: float = typer.Option(150.0, help="placement offset range (+-, mm)"),
    max_tilt_deg: float = typer.Option(20.0, help="placement rotation range (+-, deg)"),
    fabrication_mm: float = typer.Option(1.5, help="max hole deviation of the real part from its CAD (mm)"),
    light: Light = typer.Option(Light.normal, help="lighting: depth noise and dropouts"),
    hand_eye_error_mm: float | None = typer.Option(None, help="RMS translation error of the believed hand-eye (mm)"),
    hand_eye_error_deg: float | None = typer.Option(None, help="RMS rotation error of the believed hand-eye (deg)"),
    config: Path | None = typer.Option(None, help="YAML config (LocalizeJob); CLI options override it"),
    json_path: Path | None = typer.Option(None, "--json", help="write the result as JSON"),
    save: Path | None = typer.Option(None, help="folder for clouds (PLY), effective config and result"),
) -> None:
    """Scan a randomly placed part in simulation and localize every hole in the base frame; or, with
    --cloud/--views, find the part in a recorded scan (pose, support, RMS, overlap, verdict; exit
    status 1 when it is not found) and localize its holes."""
    if cloud is not None or not views.isdigit():
        from peghole.cell.localize_file_job import localize_file_command

        localize_file_command(workpiece, cloud, None if views.isdigit() else Path(views), units, roi, intrinsics,
                              seed, config, json_path)
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from peghole.cell.localize_job import run_localize
    from peghole.config import LocalizeJob, load_config
    from peghole.errors import PegholeError

    console = Console()
    try:
        job = load_config(config, LocalizeJob) if config else LocalizeJob()
        job.seed = seed
        job.scene.workpiece = workpiece
        job.scan.n_views = int(views)
        job.scene.max_offset_m = max_offset_mm * 1e-3
        job.scene.max_tilt_deg = max_tilt_deg
        job.scene.fabrication_m = fabrication_mm * 1e-3
        job.camera.light = light.value
        if hand_eye_error_mm is not None:
            job.scene.shared_error_m = hand_eye_error_mm * 1e-3
        if hand_eye_error_deg is not None:
            job.scene.shared_error_deg = hand_eye_error_deg
        labels = {"scan": "simulating the scan", "preprocess": "preprocessing views",
                  "reconstruct": "multiway reconstruction", "register": "registering to the CAD",
                  "holes": "measuring the holes"}
        with Progress(SpinnerColumn(), TextColumn("{task.description:<28}"), BarColumn(), TimeElapsedColumn(),
                      console=console, transient=True) as bar:
            task = bar.add_task("starting", total=len(labels))
            order = list(labels)

            def step(stage: str) -> None:
                bar.update(task, description=labels.get(stage, stage), completed=order.index(stage) if stage in order else 0)

            report = run_localize(job, step, save)
    except PegholeError as e:
        _fail(e)
    table = Table(title=f"{report['workpiece']}: holes in the base frame (seed {seed})")
    for col in ("hole", "estimate (mm)", "truth (mm)", "error (mm)", "CAD only (mm)", "axis (deg)", "source", "conf."):
        table.add_column(col, justify="right")
    for h in report["holes"]:
        fmt = lambda v: " ".join(f"{x * 1e3:7.1f}" for x in v)  # noqa: E731
        table.add_row(h["name"], fmt(h["estimate_m"]), fmt(h["truth_m"]),
                      f"{h['error_mm']:.2f}" if h["localized"] else "not localized",
                      f"{h['cad_error_mm']:.2f}", f"{h['axis_error_deg']:.3f}", h["source"], f"{h['confidence']:.2f}")
    console.print(table)
    sc = job.scene
    console.print(f"simulated camera-pose error: hand-eye {sc.shared_error_m * 1e3:.1f} mm / {sc.shared_error_deg:.2f} deg "
                  f"(shared), robot {sc.view_error_m * 1e3:.1f} mm / {sc.view_error_deg:.2f} deg per view; "
                  f"registration fitness {report['registration']['fitness']:.2f}, rmse {report['registration']['rmse_mm']:.2f} mm")
    t = report["timings_s"]
    console.print("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items()))
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report, indent=2))
        console.print(f"wrote {json_path}")


class Pattern(str, Enum):
    lissajous = "lissajous"
    spiral = "spiral"


@app.command()
def insert(
    workpiece: str = typer.Option("panel", help="built-in part (panel, plate), a part YAML file or a STEP/IGES file"),
    hole: str | None = typer.Option(None, help="hole name (default: the part's first hole)"),
    position_error_mm: float = typer.Option(3.0, help="the hole estimate is off by this, in the entry plane (mm)"),
    axis_error_deg: float = typer.Option(1.0, help="the estimated axis is tilted by this (deg)"),
    clearance_mm: float = typer.Option(0.5, help="diametral peg-hole clearance (mm)"),
    pattern: Pattern = typer.Option(Pattern.spiral, help="search pattern: spiral (default, the more reliable here) or Lissajous (eq. 19)"),
    seed: int = typer.Option(0, help="random seed: error directions, grasp, sensor noise"),
    json_path: Path | None = typer.Option(None, "--json", help="write success, search_s, depth_mm, peak_force_n, "
                                                              "failure_reason (and more) as JSON"),
    plot: Path | None = typer.Option(None, help="folder for force/time, search-path and depth/time plots"),
) -> None:
    """One compliant insertion in the simulated workcell into a hole whose estimate is off."""
    from rich.console import Console
    from rich.table import Table

    from peghole.cell.insert_job import InsertJob, run_insert, write_json, write_plots
    from peghole.errors import PegholeError

    console = Console()
    try:
        job = InsertJob(workpiece=workpiece, hole=hole, position_error_mm=position_error_mm,
                        axis_error_deg=axis_error_deg, clearance_mm=clearance_mm, pattern=pattern.value, seed=seed,
                        record=plot is not None)
        with console.status("simulating the insertion"):
            r = run_insert(job)
    except (PegholeError, ValueError) as e:
        _fail(e)
    table = Table(title=f"{workpiece} / {r.hole}: {pattern.value} search, estimate off by {position_error_mm:g} mm "
                        f"and {axis_error_deg:g}°, clearance {clearance_mm:g} mm")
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
    if json_path:
        write_json(r, json_path)
        console.print(f"wrote {json_path}")
    if plot:
        for f in write_plots(r, plot):
            console.print(f"wrote {f}")


class Cell(str, Enum):
    arm = "arm"
    gantry = "gantry"
    plug = "plug"  # seed 002's eye-to-hand plug cell (peghole.cell.plug_job)


@app.command()
def run(
    cell: Cell = typer.Option(Cell.arm, help="arm: the FR3 eye-in-hand cell (seed 000); gantry: the 2D cell "
                                             "(seed 001); plug: the eye-to-hand plug cell (seed 002)"),
    seed: int = typer.Option(0, help="trial seed (placement, fabrication, grasp, friction, noise)"),
    workpiece: str | None = typer.Option(None, help="arm: built-in part (panel, plate) or a part YAML/STEP file"),
    config: Path | None = typer.Option(None, "--config", help="arm: a CycleJob YAML (see config.yaml of a run)"),
    out: Path | None = typer.Option(None, "--out", help="the run folder (arm: default runs/cycle-<seed>; "
                                     "plug: default runs/plug-<seed>, report.json + config.yaml)"),
    clearance_mm: float | None = typer.Option(None, "--clearance-mm", help="arm: diametral clearance, mm"),
    light: Light | None = typer.Option(None, help="arm: light preset of the depth camera"),
    views: int | None = typer.Option(None, help="arm: number of scan views"),
    rerun: bool = typer.Option(False, "--rerun", help="arm: also write a Rerun recording (needs rerun-sdk)"),
    hand_eye: str | None = typer.Option(None, "--hand-eye", help="arm: assumed (the true mount off by 1 mm / 0.3°), "
                                        "calibrate (a simulated calibration run first) or file"),
    calibration: Path | None = typer.Option(None, "--calibration", help="arm: hand-eye file from `peghole calibrate "
                                            "hand-eye` (implies --hand-eye file)"),
    robot: str = typer.Option("sim", "--robot", help="arm: sim (the MuJoCo cell) or franka://HOST (a real FR3 "
                              "through franky; needs --calibration and --camera)"),
    camera: str | None = typer.Option(None, "--camera", help="arm on a real robot: realsense, realsense:SERIAL "
                                      "or bag:PATH (a recorded scan)"),
    json_path: Path | None = typer.Option(None, "--json", help="write the report as JSON"),
    renderer: str = typer.Option("raycast", "--renderer", help="gantry cell: the cameras' images ray cast (raycast, "
                                 "every machine) or by MuJoCo's OpenGL renderer (mujoco, needs EGL)"),
) -> None:
    """Run one whole assembly cycle (in simulation unless --robot says otherwise)."""
    from peghole.errors import PegholeError

    if cell is Cell.plug:  # seed 002's plug cell (plug_command reports its own errors)
        from peghole.cell.plug_job import plug_command
        return plug_command(seed=seed, json_path=json_path, out=out)
    if cell is Cell.arm:
        from peghole.cell.cycle_cli import cycle_command

        try:
            return cycle_command(seed=seed, workpiece=workpiece, config=config, out=out, clearance_mm=clearance_mm,
                                 light=None if light is None else light.value, views=views, rerun=rerun,
                                 json_path=json_path, hand_eye=hand_eye, calibration=calibration,
                                 robot=robot, camera=camera)
        except (PegholeError, ValueError) as e:
            _fail(e)
    from peghole.cell.gantry_job import gantry_command

    try:
        gantry_command(seed=seed, json_path=json_path, renderer=renderer)
    except PegholeError as e:
        _fail(e)


def _register_subcommands() -> None:
    """Commands that live with their stage; their modules import heavy libraries lazily."""
    from peghole.cad.cli import cad_app
    from peghole.calibration.cli import calibrate_app
    from peghole.campaign.cli import campaign_command

    app.command("campaign")(campaign_command)
    app.add_typer(calibrate_app, name="calibrate", help="Camera intrinsics and hand-eye calibration.")
    app.add_typer(cad_app, name="cad", help="Workpieces: inspect a STEP/IGES part and write its holes YAML.")
    from peghole.segment_cli import dataset_app, segment_app  # seed 002: depth segmentation

    app.add_typer(segment_app, name="segment", help="Depth segmentation of workpiece B: train, eval, predict.")
    app.add_typer(dataset_app, name="dataset", help="Rendered data sets (segmentation).")
    from peghole.doctor import doctor_command  # issue #8: environment and hardware checks

    app.command("doctor")(doctor_command)
    from peghole.reconstruct_cli import reconstruct_command; app.command("reconstruct")(reconstruct_command)  # noqa: E702, issue #24


_register_subcommands()

if __name__ == "__main__":
    app()
