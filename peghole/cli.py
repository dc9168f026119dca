"""peghole's command line (typer). Heavy modules are imported inside the commands."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Vision-guided peg-in-hole assembly: scan, localize holes against CAD, insert compliantly.")


def _version(value: bool) -> None:
    if value:
        from peghole import __version__

        typer.echo(f"peghole {__version__}")
        raise typer.Exit()


@app.callback()
def main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                      help="print the version and exit")) -> None:
    """peghole: vision-guided peg-in-hole assembly."""


class Light(str, Enum):
    normal = "normal"
    dim = "dim"
    bright = "bright"


class World(str, Enum):
    nominal = "nominal"
    hard = "hard"


class OursOrSeed(str, Enum):
    """--controller, --registration: peghole's method or seed 000's as published."""

    ours = "ours"
    seed = "seed"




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
    max_offset_mm: float | None = typer.Option(None, help="placement offset range (+-, mm; default 150)"),
    max_yaw_deg: float | None = typer.Option(None, help="placement yaw range about the table normal (+-, deg; "
                                                        "default 20)"),
    fabrication_mm: float | None = typer.Option(None, help="max hole deviation of the real part from its CAD "
                                                           "(mm; default 1.5)"),
    light: Light | None = typer.Option(None, help="lighting: depth noise and dropouts"),
    placement: str | None = typer.Option(None, help="nominal: near the nominal pose (+-offset, +-yaw); anywhere: "
                                                    "any yaw within +-offset, no pose prior for the localizer"),
    distractors: int | None = typer.Option(None, help="other objects on the table (boxes, cylinders)"),
    faces: str | None = typer.Option(None, help="with --placement anywhere: own (the part on its own resting face) or "
                                                "any_stable (any stable face, drawn by its probability; all tried)"),
    resting_face: str | None = typer.Option(None, "--resting-face", help="the face the part lies on: top, bottom, +x, "
                                            "..., or a stable pose index (default: the part's own)"),
    hand_eye_error_mm: float | None = typer.Option(None, help="RMS translation error of the believed hand-eye (mm)"),
    hand_eye_error_deg: float | None = typer.Option(None, help="RMS rotation error of the believed hand-eye (deg)"),
    world: World | None = typer.Option(None, help="simulated world: nominal, or hard (D435 flying pixels, IR "
                                                  "shadows, bias, temporal noise, dropouts; tilted table and part)"),
    registration: OursOrSeed | None = typer.Option(None, help="simulated scan: ours (default) or seed (seed 000's "
                                                     "Algorithm 1 as published; sets the whole perception section)"),
    config: Path | None = typer.Option(None, help="YAML config (LocalizeJob); CLI options override it"),
    json_path: Path | None = typer.Option(None, "--json", help="write the result as JSON (- for stdout)"),
    out: Path | None = typer.Option(None, "--out", "--save", help="the run folder: clouds (PLY), effective config "
                                                                  "and result (default runs/localize-<seed>; with "
                                                                  "--cloud/--views only when given)"),
    force: bool = typer.Option(False, "--force", help="replace the run folder if it holds an earlier run"),
) -> None:
    """Scan a randomly placed part in simulation and localize every hole in the base frame; or, with
    --cloud/--views, find the part in a recorded scan (pose, support, RMS, overlap, verdict; exit
    status 1 when it is not found) and localize its holes."""
    if cloud is not None or not views.lstrip("-").isdigit():
        from peghole.localize_cli import localize_file_command

        if registration is not None:
            from peghole.cli_common import fail
            from peghole.errors import ConfigError

            fail(ConfigError("--registration is an option of the simulated scan; for a recorded scan set the "
                             "perception section in --config"))

        localize_file_command(workpiece, cloud, None if views.isdigit() else Path(views), units, roi, intrinsics,
                              seed, config, json_path, out, force)
        return
    from peghole.run_cli import run_command

    if seed < 0:
        from peghole.cli_common import fail
        from peghole.errors import ConfigError

        fail(ConfigError(f"--seed {seed}: a seed is a non-negative integer"))
    options = {"--registration": None if registration is None else registration.value,  # first: the rest on top
               "--workpiece": workpiece, "--views": int(views), "--light": None if light is None else light.value,
               "--max-offset-mm": max_offset_mm, "--max-yaw-deg": max_yaw_deg, "--fabrication-mm": fabrication_mm,
               "--hand-eye-error-mm": hand_eye_error_mm, "--hand-eye-error-deg": hand_eye_error_deg,
               "--placement": placement, "--distractors": distractors, "--faces": faces, "--resting-face": resting_face,
               "--world": None if world is None else world.value}
    run_command("localize", seed, config, out, json_path, [], options, {}, force)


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
    pattern: Pattern | None = typer.Option(None, help="search pattern: spiral or Lissajous (default: the "
                                                      "controller's; ours: spiral, the more reliable here)"),
    controller: OursOrSeed | None = typer.Option(None, help="ours (default) or seed: seed 000's controller as "
                                                          "published (Table 1 gains, eq. 19, approach through eq. 13)"),
    seed: int = typer.Option(0, min=0, help="random seed: error directions, grasp, sensor noise"),
    config: Path | None = typer.Option(None, "--config", help="an insert-cell config YAML"),
    json_path: Path | None = typer.Option(None, "--json", help="write success, search_s, depth_mm, peak_force_n, "
                                                              "failure_reason (and more) as JSON (- for stdout)"),
    out: Path | None = typer.Option(None, "--out", help="the run folder: config, result, force/time, search-path "
                                                         "and depth/time plots (default runs/insert-<seed>)"),
    force: bool = typer.Option(False, "--force", help="replace the run folder if it holds an earlier run"),
) -> None:
    """One compliant insertion in the simulated workcell into a hole whose estimate is off (the
    insert cell of `peghole run --cell insert`). Exit status 1 when the peg was not inserted."""
    from peghole.run_cli import run_command

    options = {"--controller": None if controller is None else controller.value,  # first: the rest on top
               "--workpiece": workpiece, "--hole": hole, "--position-error-mm": position_error_mm,
               "--axis-error-deg": axis_error_deg, "--clearance-mm": clearance_mm,
               "--pattern": None if pattern is None else pattern.value}
    run_command("insert", seed, config, out, json_path, [], options, {}, force)


@app.command()
def run(
    cell: str = typer.Option("arm", help="the cell: arm (the FR3 eye-in-hand cell), insert (one insertion), gantry "
                                         "(the 2D cell), plug (the eye-to-hand plug cell), localize (perception alone)"),
    seed: int = typer.Option(0, min=0, help="trial seed (placement, fabrication, grasp, friction, noise)"),
    config: Path | None = typer.Option(None, "--config", help="the cell's config YAML (see config.yaml of a run)"),
    out: Path | None = typer.Option(None, "--out", help="the run folder (default runs/<cell>-<seed>; arm: "
                                                         "runs/cycle-<seed>)"),
    json_path: Path | None = typer.Option(None, "--json", help="write the report as JSON (- for stdout)"),
    sets: list[str] = typer.Option([], "--set", help="FIELD=VALUE: any config field, e.g. skill.search.pattern=lissajous"),
    workpiece: str | None = typer.Option(None, help="arm, insert, localize: built-in part (panel, plate) or a part "
                                                    "YAML/STEP file"),
    clearance_mm: float | None = typer.Option(None, "--clearance-mm", help="arm, insert, plug: diametral clearance, mm"),
    light: Light | None = typer.Option(None, help="arm, localize: light preset of the depth camera"),
    views: int | None = typer.Option(None, help="arm, localize: number of scan views"),
    hand_eye: str | None = typer.Option(None, "--hand-eye", help="arm: assumed (the true mount off by 1 mm / 0.3°), "
                                        "calibrate (a simulated calibration run first) or file"),
    calibration: Path | None = typer.Option(None, "--calibration", help="arm: hand-eye file from `peghole calibrate "
                                            "hand-eye` (with --hand-eye file)"),
    robot: str = typer.Option("sim", "--robot", help="arm: sim (the MuJoCo cell) or franka://HOST (a real FR3 "
                              "through franky; needs --calibration and --camera)"),
    camera: str | None = typer.Option(None, "--camera", help="arm on a real robot: realsense, realsense:SERIAL "
                                      "or bag:PATH (a recorded scan)"),
    rerun: bool = typer.Option(False, "--rerun", help="every cell: also write a Rerun recording <cell>.rrd into the "
                               "run folder (needs rerun-sdk: pip install -e '.[viz]'); `peghole view RUN_DIR` opens it"),
    video: Path | None = typer.Option(None, "--video", help="arm, insert: film the simulated workcell into this .mp4 "
                                      "(MuJoCo offscreen through EGL, 30 frames per simulated second)"),
    hole: str | None = typer.Option(None, help="insert: hole name (default: the part's first hole)"),
    position_error_mm: float | None = typer.Option(None, help="insert: the hole estimate is off by this, mm"),
    axis_error_deg: float | None = typer.Option(None, help="insert: the estimated axis is tilted by this, deg"),
    pattern: Pattern | None = typer.Option(None, help="insert: search pattern"),
    controller: OursOrSeed | None = typer.Option(None, help="arm, insert: ours or seed (seed 000's controller as "
                                                          "published; sets the whole skill section)"),
    registration: OursOrSeed | None = typer.Option(None, help="arm, localize: ours or seed (seed 000's Algorithm 1 "
                                                     "as published; sets the whole perception section); plug: "
                                                     "seed 002's pose pipeline as published"),
    renderer: str | None = typer.Option(None, "--renderer", help="gantry: the cameras' images ray cast (raycast, "
                                        "every machine) or by MuJoCo's OpenGL renderer (mujoco, needs EGL)"),
    segmenter: str | None = typer.Option(None, help="plug: attention_unet (ours), unet, oktay_attention_unet, "
                                         "r2unet, deeplabv3plus or geometric"),
    placement: str | None = typer.Option(None, help="arm, localize: nominal (near the nominal pose) or anywhere (any "
                                                    "yaw, no pose prior; the arm: within +-15 cm)"),
    distractors: int | None = typer.Option(None, help="arm, localize (with --placement anywhere): other objects on "
                                                      "the table"),
    faces: str | None = typer.Option(None, help="localize, with --placement anywhere: own or any_stable (any stable face)"),
    world: World | None = typer.Option(None, help="arm, localize: simulated world, nominal or hard (issue #18); "
                                       "plug: hard is a D435's noise and artifacts"),
    resting_face: str | None = typer.Option(None, "--resting-face", help="arm, localize: the face the part lies on: top, "
                                            "bottom, +x, ..., or a stable pose index (default: the part's own)"),
    force: bool = typer.Option(False, "--force", help="replace the run folder if it holds an earlier run"),
) -> None:
    """Run one trial of a cell (in simulation unless --robot says otherwise). Exit status 0: it did
    what was asked (every peg inserted, every hole localized); 1: it did not; 2: bad input."""
    from peghole.run_cli import run_command

    options = {"--controller": None if controller is None else controller.value,  # first: the rest on top
               "--registration": None if registration is None else registration.value,
               "--workpiece": workpiece, "--clearance-mm": clearance_mm, "--light": None if light is None else light.value,
               "--views": views, "--hand-eye": hand_eye, "--hole": hole, "--position-error-mm": position_error_mm,
               "--axis-error-deg": axis_error_deg, "--pattern": None if pattern is None else pattern.value,
               "--renderer": renderer, "--segmenter": segmenter, "--placement": placement, "--distractors": distractors,
               "--calibration": None if calibration is None else str(calibration), "--faces": faces,
               "--resting-face": resting_face, "--world": None if world is None else world.value}
    if calibration is not None and hand_eye is None:
        options["--hand-eye"] = "file"
    run_command(cell, seed, config, out, json_path, sets, options, {"--robot": robot, "--camera": camera, "--rerun": rerun,
                                                           "--video": video},
                force)


def _register_subcommands() -> None:
    """Commands that live with their stage; their modules import heavy libraries lazily."""
    from peghole.cad.cli import cad_app
    from peghole.calibration.cli import calibrate_app
    from peghole.campaign.cli import campaign_command

    app.command("campaign")(campaign_command)
    app.add_typer(calibrate_app, name="calibrate", help="Camera intrinsics and hand-eye calibration.")
    app.add_typer(cad_app, name="cad", help="Workpieces: inspect a STEP/IGES part and write its holes YAML; write a zoo part.")
    from peghole.segment_cli import dataset_app, segment_app  # depth segmentation of the plug cell

    app.add_typer(segment_app, name="segment", help="Depth segmentation of workpiece B: train, eval, predict.")
    app.add_typer(dataset_app, name="dataset", help="Rendered data sets (segmentation).")
    from peghole.doctor import doctor_command  # issue #8: environment and hardware checks

    app.command("doctor")(doctor_command)
    from peghole.reconstruct_cli import reconstruct_command  # recorded views: the multiway result itself

    app.command("reconstruct")(reconstruct_command)
    from peghole.view_cli import view_command  # opens a run folder's Rerun recording

    app.command("view")(view_command)


_register_subcommands()

if __name__ == "__main__":
    app()
