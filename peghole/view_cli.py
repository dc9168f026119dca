"""`peghole view RUN_DIR`: open a run's Rerun recording (the ``.rrd`` that ``peghole run
--rerun`` wrote) in the Rerun viewer; where there is no display, say how to open it elsewhere.
``--web`` serves it to a browser instead: rerun's own web viewer (bundled in rerun-sdk) over HTTP
and the recording over gRPC, until Ctrl-C — for a headless cell PC opened from a laptop."""

from __future__ import annotations

import os
import re
import shutil
import signal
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


def web_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The address a browser opens: the web viewer, told where the recording is served."""
    from urllib.parse import quote

    return f"http://{host}:{web_port}/?url={quote(f'rerun+http://{host}:{grpc_port}/proxy', safe='')}"


def serve_web(viewer: list[str], path: Path, web_port: int, grpc_port: int) -> subprocess.Popen:
    """Start rerun's web viewer on ``web_port`` and the recording's gRPC server on ``grpc_port``
    (analytics off: a cell PC is often offline)."""
    env = dict(os.environ, RERUN_ANALYTICS="false")
    return subprocess.Popen([*viewer, "--serve-web", "--web-viewer-port", str(web_port), "--port", str(grpc_port),
                             str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)


def view_command(
    run_dir: Path = typer.Argument(..., help="a run folder written with --rerun (or its .rrd file)"),
    web: bool = typer.Option(False, "--web", help="serve the recording to a browser (rerun's web viewer) "
                                                  "instead of opening the desktop viewer; Ctrl-C stops it"),
    port: int = typer.Option(9090, min=1, max=65535, help="--web: HTTP port of the web viewer "
                                                          "(the recording is served on the next port)"),
) -> None:
    """Open a run's Rerun recording in the Rerun viewer (3D cell, cameras, forces over time)."""
    from rich.console import Console

    from peghole.cli_common import fail
    from peghole.errors import ConfigError, PegholeError

    console = Console()
    try:
        path = find_recording(run_dir)
    except PegholeError as e:
        fail(e)
    viewer = _viewer()
    if web:
        if viewer is None:
            fail(ConfigError("--web needs rerun-sdk: pip install -e '.[viz]' (rerun-sdk==0.41.0)"))
        proc = serve_web(viewer, path, port, port + 1)
        signal.signal(signal.SIGTERM, signal.default_int_handler)  # a kill stops the server too
        try:
            proc.wait(timeout=2.0)  # a port in use or a bad file ends it at once
        except subprocess.TimeoutExpired:
            console.print(f"serving {path}: open {web_url(port, port + 1)} in a browser (Ctrl-C stops it)",
                          highlight=False, soft_wrap=True)
            try:
                proc.wait()
            except KeyboardInterrupt:
                proc.terminate()
                proc.wait(timeout=10)
            return
        err = re.sub(r"\x1b\[[0-9;]*m", "", (proc.stderr.read() or b"").decode(errors="replace")).strip().splitlines()
        fail(ConfigError(f"the Rerun web viewer did not start on ports {port}/{port + 1}: "
                         f"{err[-1] if err else 'exit ' + str(proc.returncode)}; choose another --port"))
    display = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    if viewer is None or not display:
        why = "rerun-sdk is not installed here" if viewer is None else "there is no display here"
        console.print(f"{path} ({path.stat().st_size / 1e6:.1f} MB): {why}. Open it on a machine with a display: "
                      f"`rerun {path}` (pip install -e '.[viz]', i.e. rerun-sdk==0.41.0), or in a browser: "
                      f"`peghole view {run_dir} --web`", highlight=False, soft_wrap=True)
        return
    subprocess.Popen([*viewer, str(path)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                     start_new_session=True)
    console.print(f"opened {path} in the Rerun viewer", highlight=False)
