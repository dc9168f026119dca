"""`peghole view RUN_DIR`: open a run's Rerun recording (the ``.rrd`` that ``peghole run
--rerun`` wrote) in the Rerun viewer; where there is no display, say how to open it elsewhere."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import typer


def find_recording(run_dir: Path) -> Path:
    """The .rrd of a run folder (or the file itself); refuses a folder without one."""
    from peghole.errors import ConfigError

    if run_dir.is_file():
        if run_dir.suffix != ".rrd":
            raise ConfigError(f"{run_dir} is not a Rerun recording (.rrd); give a run folder or its .rrd file")
        return run_dir
    if not run_dir.is_dir():
        raise ConfigError(f"{run_dir}: no such run folder")
    found = sorted(run_dir.glob("*.rrd"))
    if not found:
        raise ConfigError(f"{run_dir} holds no Rerun recording: run the cell with --rerun, e.g. "
                          f"`peghole run --cell insert --rerun --out {run_dir} --force`")
    if len(found) > 1:
        raise ConfigError(f"{run_dir} holds {len(found)} recordings ({', '.join(p.name for p in found)}): give one")
    return found[0]


def _viewer() -> list[str] | None:
    """The command that starts the Rerun viewer here, or None (rerun-sdk not installed)."""
    exe = shutil.which("rerun") or (str(Path(sys.executable).with_name("rerun"))
                                    if Path(sys.executable).with_name("rerun").exists() else None)
    return [exe] if exe else None


def view_command(
    run_dir: Path = typer.Argument(..., help="a run folder written with --rerun (or its .rrd file)"),
) -> None:
    """Open a run's Rerun recording in the Rerun viewer (3D cell, cameras, forces over time)."""
    from rich.console import Console

    from peghole.cli_common import fail
    from peghole.errors import PegholeError

    console = Console()
    try:
        path = find_recording(run_dir)
    except PegholeError as e:
        fail(e)
    viewer = _viewer()
    display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    if viewer is None or not display:
        why = "rerun-sdk is not installed here" if viewer is None else "there is no display here"
        console.print(f"{path} ({path.stat().st_size / 1e6:.1f} MB): {why}. Open it on a machine with a display: "
                      f"`rerun {path}` (pip install -e '.[viz]', i.e. rerun-sdk==0.41.0), or in a browser: "
                      f"`rerun --web-viewer {path}`", highlight=False, soft_wrap=True)
        return
    subprocess.Popen([*viewer, str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                     start_new_session=True)
    console.print(f"opened {path} in the Rerun viewer", highlight=False)
