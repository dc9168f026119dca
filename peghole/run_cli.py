"""`peghole run --cell X`: any cell of ``cell.registry`` — its config, the options it has (any
other is refused by name), live progress, its table, its run folder, its JSON, and an exit code
that says whether it did what was asked (0 done, 1 not done, 2 bad input)."""

from __future__ import annotations

import contextlib
import json
import sys
import time
from pathlib import Path
from typing import Any

import typer

# options that are not config fields, per cell: what the arm cell runs on and what else a run writes
_RUNTIME = {"arm": ("--robot", "--camera", "--rerun", "--video"), "insert": ("--rerun", "--video")}


def run_command(cell: str, seed: int, config: Path | None, out: Path | None, json_path: Path | None,
                sets: list[str], options: dict[str, Any], runtime: dict[str, Any], force: bool = False) -> None:
    """``options``: the given cell options (name -> value, None = not given); ``runtime``: the
    given --robot/--camera/--rerun/--video (``_RUNTIME``: --rerun every cell). Every input and output path is
    checked before the work; the run folder is claimed, written whole and marked complete
    (``cell.run_folder``)."""
    from rich.console import Console

    from peghole.cell.registry import load
    from peghole.cell.run_folder import RunFolder, check_output_file, write_text_atomic
    from peghole.cli_common import fail
    from peghole.config import load_config, parse_set
    from peghole.errors import PegholeError

    console = Console(stderr=json_path is not None and str(json_path) == "-")  # stdout is the JSON then
    run_folder = None
    try:
        c = load(cell)
        given = {k: v for k, v in options.items() if v is not None}
        extra = [k for k, v in runtime.items() if v not in (None, False, "sim")
                 and k not in _RUNTIME.get(c.name, ("--rerun",))]
        if extra:
            raise _refuse(extra[0], c)
        base = load_config(config, c.config) if config else None
        cfg = c.configure(base, given, dict(parse_set(s) for s in sets))
        folder = out or Path(c.default_folder.format(cell=c.name, seed=seed))
        check_output_file(json_path)
        video = runtime.get("--video")
        if runtime.get("--rerun"):
            from peghole.cell.recording import require_rerun, tracking

            require_rerun()
        if video:
            from peghole.cell.video import check_video_path, filming

            check_output_file(video)
            check_video_path(video)
        run_folder = RunFolder(folder, force).claim()
        hardware = None
        if c.name == "arm":
            from peghole.cell.cycle_cli import _open_hardware

            hardware = _open_hardware(runtime.get("--robot") or "sim", runtime.get("--camera"), cfg)
        t0 = time.perf_counter()
        try:
            with contextlib.ExitStack() as watch:  # the video and the recording's joint track watch the workcell
                if video:
                    if hardware is not None:
                        raise _refuse_video()
                    watch.enter_context(filming(video))
                track = watch.enter_context(tracking()) if runtime.get("--rerun") and hardware is None else None
                result = _run_with_progress(c, cfg, seed, console, hardware)
        finally:
            for device in hardware or ():
                device.close()
    except (PegholeError, ValueError) as e:
        if run_folder is not None:
            run_folder.abort()
        fail(e)
    except ModuleNotFoundError as e:  # an optional part of peghole that is not installed
        if run_folder is not None:
            run_folder.abort()
        fail(_missing_extra(e, cell))
    except BaseException:  # Ctrl-C, a crash: nothing half-written stays behind
        if run_folder is not None:
            run_folder.abort()
        raise
    c.show(result, console)
    try:
        from peghole.cell.report import build_report

        files = c.write(result, cfg, run_folder.staging)
        if runtime.get("--rerun"):
            from peghole.cell.recording import write_recording

            files.append(write_recording(c.name, result, cfg.model_copy(update={"seed": seed}),
                                         run_folder.staging / f"{c.name}.rrd", track=track))
        doc = json.dumps(build_report(c, result, seed).to_json(), indent=2)
        files.append(write_text_atomic(run_folder.staging / "report.json", doc))
        run_folder.commit({"cell": c.name, "seed": seed, "success": bool(c.success(result)), "files": len(files)})
    except BaseException:
        run_folder.abort()
        raise
    console.print(f"run folder: {folder} ({len(files)} files); wall time {time.perf_counter() - t0:.0f} s"
                  + (f"; video {video}" if video else "") + ("; `peghole view` opens the recording" if runtime.get("--rerun") else ""))
    if json_path:
        if str(json_path) == "-":
            sys.stdout.write(doc + "\n")
        else:
            write_text_atomic(json_path, doc)
    if not c.success(result):
        raise typer.Exit(code=1)


def _refuse(option: str, cell):
    from peghole.errors import ConfigError

    have = ", ".join(sorted(cell.options)) or "none"
    return ConfigError(f"{option} is not an option of the {cell.name} cell (its options: {have})")


def _refuse_video():
    from peghole.errors import ConfigError

    return ConfigError("--video films the simulated workcell; a real cell (--robot franka://...) has none to film")


def _run_with_progress(c, cfg, seed: int, console, hardware):
    """The cell run with its current stage shown: a live status line on a terminal, one plain
    line per stage otherwise."""
    t0 = time.perf_counter()
    kwargs = {"hardware": hardware} if c.name == "arm" else {}
    if not console.is_terminal:
        def plain(stage: str) -> None:
            print(f"[{time.perf_counter() - t0:6.1f} s] {stage}", file=sys.stderr, flush=True)

        return c.run(cfg, seed, plain, **kwargs)
    with console.status("starting") as status:
        def live(stage: str) -> None:
            status.update(f"[{time.perf_counter() - t0:5.1f} s] {stage}")
            if ":" in stage and not stage.startswith("localize"):
                console.log(stage)

        return c.run(cfg, seed, live, **kwargs)


_EXTRAS = {"mujoco": "sim", "pinocchio": "sim", "franky_sim": "sim", "torch": "seg", "rerun": "viz",
           "franky": "hw", "pyrealsense2": "hw", "OCP": "cad", "ray": "ray"}


def _missing_extra(e: ModuleNotFoundError, cell: str):
    """A ConfigError naming the extra that brings the missing library (or the error itself)."""
    from peghole.errors import ConfigError

    top = (e.name or "").split(".")[0]
    if top not in _EXTRAS:
        raise e
    extra = _EXTRAS[top]
    return ConfigError(f"the {cell} cell needs {top}, which is not installed: pip install -e '.[{extra}]' "
                       f"(the core install is perception alone)")
