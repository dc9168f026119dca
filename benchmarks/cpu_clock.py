"""What every benchmark reports about its run: ``report_at_exit()`` prints, when the script
ends, the wall seconds, the CPU seconds of this process and of its finished worker processes
(``os.times``: user + system), and the load average, on stderr (stdout may carry JSON);
``machine()`` is the commit (``+dirty`` with uncommitted changes), CPU model, cores and Python
that go into every benchmark's JSON."""

from __future__ import annotations

import atexit
import os
import platform
import subprocess
import sys
import time
from pathlib import Path


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def commit() -> str:
    """The short commit of the checkout the benchmark runs from, ``+dirty`` if tracked files changed."""
    root = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine() -> dict:
    return {"commit": commit(), "cpu": cpu_model(), "cpu_count": os.cpu_count(), "python": platform.python_version()}


def report_at_exit(name: str | None = None) -> None:
    wall0, t0, load0 = time.perf_counter(), os.times(), os.getloadavg()
    label = name or os.path.basename(sys.argv[0])

    def report() -> None:
        t1 = os.times()
        own = (t1.user - t0.user) + (t1.system - t0.system)
        kids = (t1.children_user - t0.children_user) + (t1.children_system - t0.children_system)
        load1 = os.getloadavg()
        print(f"[{label}: {time.perf_counter() - wall0:.1f} s wall, {own:.1f} s CPU in this process"
              + (f" + {kids:.1f} s in workers" if kids > 0 else "")
              + f", load average {load0[0]:.2f} -> {load1[0]:.2f} on {os.cpu_count()} cores]", file=sys.stderr)

    atexit.register(report)
