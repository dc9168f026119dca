"""CPU time beside wall time for every benchmark: ``report_at_exit()`` prints, when the script
ends, the wall seconds, the CPU seconds of this process and of its finished worker processes
(``os.times``: user + system), and the load average, on stderr (stdout may carry JSON)."""

from __future__ import annotations

import atexit
import os
import sys
import time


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
