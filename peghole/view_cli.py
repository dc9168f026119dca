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


def _server_binary(viewer: list[str]) -> list[str]:
    """rerun's own executable (``rerun_cli/rerun``), not the Python launcher on the PATH, so that the
    server is peghole's child and ends with it; the launcher where the wheel has none."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun")
        return [str(exe)] if exe.is_file() and os.access(exe, os.X_OK) else viewer
    except ImportError:
        return viewer


def web_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The address a browser opens: the web viewer, told where the recording is served."""
    from urllib.parse import quote

    return f"http://{host}:{web_port}/?url={quote(f'rerun+http://{host}:{grpc_port}/proxy', safe='')}"


def serve_web(viewer: list[str], path: Path, web_port: int, grpc_port: int, log) -> subprocess.Popen:
    """Start rerun's web viewer on ``web_port`` and the recording's gRPC server on ``grpc_port``
    (analytics off: a cell PC is often offline), its log into the open file ``log``."""
    env = dict(os.environ, RERUN_ANALYTICS="false")
    return subprocess.Popen([*viewer, "--serve-web", "--web-viewer-port", str(web_port), "--port", str(grpc_port),
                             str(path)], stdout=subprocess.DEVNULL, stderr=log, env=env, preexec_fn=_die_with_parent)


def _die_with_parent() -> None:
    """In the server's process before it starts (Linux): SIGTERM it when peghole ends, even by
    SIGKILL, so that no server is left running."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def ports_in_use(*ports: int) -> list[int]:
    """The ``ports`` another program holds here (rerun's web server may move off a taken port
    without saying so: check before starting it)."""
    import socket

    taken = []
    for p in ports:
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a closed connection's TIME_WAIT is no holder
            try:
                s.bind(("0.0.0.0", p))
            except OSError:
                taken.append(p)
    return taken


def _last_error(log) -> str:
    log.seek(0)
    lines = re.sub(r"\x1b\[[0-9;]*m", "", log.read().decode(errors="replace")).strip().splitlines()
    return lines[-1] if lines else "no message"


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
        import tempfile

        if taken := ports_in_use(port, port + 1):
            fail(ConfigError(f"--web needs ports {port}/{port + 1} (the viewer, the recording); "
                             f"{', '.join(map(str, taken))} is in use by another program: choose another --port"))
        with tempfile.TemporaryFile() as log:
            proc = serve_web(_server_binary(viewer), path, port, port + 1, log)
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
            fail(ConfigError(f"the Rerun web viewer stopped (exit {proc.returncode}) on ports {port}/{port + 1}: "
                             f"{_last_error(log)}; choose another --port"))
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
