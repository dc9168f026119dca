"""What runs inside a campaign worker (a local process or a Ray actor): one trial, its faults
caught, its peak memory measured. Only the standard library is imported here at module level,
so that a worker restricts its CPUs before numpy or open3d size their thread pools.

Why the CPU restriction: Open3D's parallel loops (ICP, normals, pose graph) size themselves from
the CPUs the process may use and ignore ``OMP_NUM_THREADS``; with more than one thread their
reductions differ in the last bits from run to run (and a tie between registration hypotheses
can then go either way). A worker restricted to one CPU gives bit-identical results for the
same config and seed, in any order, on either backend.
"""

from __future__ import annotations

import math
import os
import socket
import sys
import time
import traceback

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")
STARTED = "started"  # a local worker's message when it begins a trial (the trial timeout runs from it)


def slot_cpus(slot: int, threads: int) -> set[int]:
    """The CPUs of worker ``slot`` when each worker gets ``threads`` of them (wrapping around)."""
    avail = sorted(os.sched_getaffinity(0))
    n = min(threads, len(avail))
    start = (slot * n) % len(avail)
    return {avail[(start + i) % len(avail)] for i in range(n)}


def pin_process(cpus: set[int]) -> None:
    """Restrict every thread of this process to ``cpus`` and size the thread pools to match
    (effective for libraries imported afterwards)."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
        except OSError:
            pass  # a thread that just ended
    for var in THREAD_VARS:
        os.environ[var] = str(len(cpus))


def reset_peak_rss() -> bool:
    """Reset this process's peak resident set (Linux ``clear_refs`` 5); False where unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def vm_hwm_mb(pid: int | str = "self") -> float:
    """Peak resident memory of a process (its VmHWM, MiB: since the last reset or exec - unlike
    ru_maxrss it does not carry the size of the process that forked it); 0 when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def peak_rss_mb() -> float:
    """Peak resident memory of this process since the last reset (or since it started), MiB."""
    hwm = vm_hwm_mb()
    if hwm:
        return hwm
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_measured(cmd: list[str], env: dict | None = None, cwd: str | None = None,
                 timeout_s: float = 900) -> dict:
    """Run a command: its exit code, wall time, CPU time (wait4), peak RSS (its own VmHWM, polled
    every 20 ms) and everything it printed (stdout + stderr). Killed past ``timeout_s``."""
    import subprocess
    import tempfile

    t0 = time.perf_counter()
    peak = 0.0
    with tempfile.TemporaryFile() as log:
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=cwd)
        deadline = time.time() + timeout_s
        while True:
            peak = max(peak, vm_hwm_mb(p.pid))
            pid, status, ru = os.wait4(p.pid, os.WNOHANG)
            if pid:
                break
            if time.time() > deadline:
                p.kill()
            time.sleep(0.02)
        log.seek(0)
        out = log.read().decode(errors="replace")
    return {"rc": os.waitstatus_to_exitcode(status), "wall_s": time.perf_counter() - t0,
            "cpu_s": ru.ru_utime + ru.ru_stime, "peak_rss_mb": peak, "output": out}


def provenance(repo: str | os.PathLike) -> dict:
    """Where a measured figure comes from: the git commit of ``repo`` (short, ``+dirty`` when
    tracked files differ from it), the CPU model, the core count and the load average now — the
    header every benchmark's JSON carries."""
    import platform
    import subprocess
    from pathlib import Path

    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor())
    git = ["git", "-C", str(repo)]
    commit = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    dirty = bool(subprocess.run(git + ["status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True).stdout.strip())
    return {"commit": commit + ("+dirty" if dirty else ""), "cpu": cpu, "cores": os.cpu_count(),
            "loadavg_start": os.getloadavg()}


_CODE: tuple[str, str] | None = None


def code_fingerprint() -> tuple[str, str]:
    """(sha1 of the peghole package's .py and .yaml files, the package's folder) of the code this
    process imports, without importing it: results are comparable only between equal fingerprints."""
    global _CODE
    if _CODE is None:
        import hashlib
        import importlib.util
        from pathlib import Path

        root = Path(importlib.util.find_spec("peghole").origin).parent
        h = hashlib.sha1()
        for f in sorted(p for p in root.rglob("*") if p.suffix in (".py", ".yaml") and "__pycache__" not in p.parts):
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
        _CODE = (h.hexdigest()[:16], str(root))
    return _CODE


def _json_safe(x):
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if x is None or isinstance(x, (bool, int, str)):
        return x
    if hasattr(x, "tolist"):  # numpy scalars and arrays
        return _json_safe(x.tolist())
    raise TypeError(f"a trial result holds a {type(x).__name__}, which is not JSON: return lists, numbers, strings")


def _checked(out: object) -> dict:
    if not isinstance(out, dict) or not isinstance(out.get("holes"), list):
        raise TypeError("a trial function must return a dict with a 'holes' list (see peghole.campaign.trials)")
    for h in out["holes"]:
        if not isinstance(h, dict) or "name" not in h or "success" not in h:
            raise TypeError("each hole of a trial result needs 'name' and 'success' (use trials.hole_result)")
    return _json_safe(out)


def execute_trial(spec: dict) -> dict:
    """Run one trial. ``spec``: ``trial`` (index), ``seed``, ``kind``, ``config`` (the kind's
    config as a dict, without its seed). Never raises for a failing trial: the record's
    ``status`` is "ok" or "error" (with ``failure_reason`` and ``traceback``). The garbage of the
    worker's last trial is collected and the heap trimmed first (``cell.heap.release``), so a
    trial's peak is its own, not its own on top of what the last one left."""
    from peghole.cell.heap import release

    release()
    scope = "trial" if reset_peak_rss() else "process"
    t0 = time.perf_counter()
    rec: dict = {"trial": spec["trial"], "seed": spec["seed"], "kind": spec["kind"], "status": "ok",
                 "failure_reason": None}
    try:
        from peghole.campaign.trials import TRIALS

        kind = TRIALS[spec["kind"]]
        data = dict(spec["config"])
        if "seed" in kind.config.model_fields:
            data["seed"] = spec["seed"]
        cfg = kind.config.model_validate(data)
        rec["draws"] = _json_safe(kind.draws(cfg, spec["seed"]))
        out = _checked(kind.run(cfg, spec["seed"]))
        rec.update(holes=out["holes"], draws=rec["draws"] | out.get("draws", {}), detail=out.get("detail", {}),
                   timings_s=out.get("timings_s", {}))
    except Exception as e:  # the trial failed; the campaign goes on
        rec.update(status="error", failure_reason=f"{type(e).__name__}: {e}", holes=[],
                   traceback=traceback.format_exc(limit=-6))
    rec["resources"] = {"wall_s": time.perf_counter() - t0, "peak_rss_mb": peak_rss_mb(), "peak_rss_scope": scope,
                        "pid": os.getpid(), "host": socket.gethostname(),
                        "cpus": len(os.sched_getaffinity(0)), "code": code_fingerprint()[0]}
    return rec


def _die_with_parent(parent_pid: int) -> None:
    """Linux: get SIGKILL when the parent (the campaign) dies, even by SIGKILL."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:
        os._exit(0)


def local_worker_main(conn, parent_pid: int) -> None:
    """A local worker process: trial specs in, records out, until ``None`` or the pipe closes.
    Its CPUs are set by the parent before it starts (inherited affinity and thread variables)."""
    _die_with_parent(parent_pid)
    while True:
        try:
            spec = conn.recv()
        except (EOFError, OSError):
            return
        if spec is None:
            return
        import peghole.campaign.trials  # noqa: F401  (the worker's start-up, before the trial's clock)

        code_fingerprint()
        conn.send(STARTED)
        rec = execute_trial(spec)
        sys.stdout.flush()
        conn.send(rec)


class RayTrialWorker:
    """A Ray actor (``ray.remote(RayTrialWorker)``): pins itself to its slot's CPUs, then runs trials."""

    def __init__(self, slot: int, threads: int):
        pin_process(slot_cpus(slot, threads))
        self.heavy_before_pin = sorted(m for m in ("open3d", "numpy") if m in sys.modules)

    def code(self) -> tuple[str, str]:
        return code_fingerprint()

    def run(self, spec: dict) -> dict:
        rec = execute_trial(spec)
        rec["resources"]["imported_before_pin"] = self.heavy_before_pin
        return rec
