"""Run a campaign's trials on local worker processes or on a Ray cluster.

Both backends run the same ``execute.execute_trial`` on the same trial specs (kind, config,
seed), each worker restricted to ``threads_per_trial`` CPUs, so they give the same results.
Every finished trial goes to the store at once (``TrialStore.append``); a resumed campaign runs
only the trials the store does not hold.

Local backend: ``workers`` long-lived ``spawn`` processes, one trial at a time each, over a pipe.
The parent watches each worker's pipe and process sentinel, so a worker that dies (segfault,
OOM kill, ``os._exit``) is reported for the trial it was running, is replaced, and the campaign
goes on; a trial running past ``trial_timeout_s`` is killed and reported the same way. The
timeout runs from the worker's "started" message, sent once the worker has imported the trial
code: starting a fresh interpreter and importing peghole is the worker's cost, not the trial's,
and on a loaded machine it alone can take longer than a short timeout.

Ray backend: one actor per worker slot (``num_cpus = threads_per_trial``) on the cluster at
``ray_address``, or on a local cluster started for the campaign; a dead actor is reported for
its trial and replaced.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from collections import deque
from collections.abc import Callable
from multiprocessing.connection import wait
from pathlib import Path

from peghole.campaign.config import CampaignConfig
from peghole.campaign.execute import STARTED, THREAD_VARS, slot_cpus
from peghole.campaign.store import TrialStore
from peghole.errors import ConfigError

OnRecord = Callable[[dict], None]
#: With a trial timeout, a worker that has not begun its trial this long after it was handed over is killed.
START_LIMIT_S = 300.0


def trial_specs(cfg: CampaignConfig, skip: set[int] = frozenset()) -> list[dict]:
    return [{"trial": i, "seed": cfg.trial_seed(i), "kind": cfg.kind, "config": cfg.trial}
            for i in range(cfg.trials) if i not in skip]


def _death_reason(exitcode: int | None) -> str:
    if exitcode is None:
        return "worker process vanished"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        hint = " (out of memory?)" if -exitcode == signal.SIGKILL else ""
        return f"worker process died: killed by {name}{hint}"
    return f"worker process died: exited with code {exitcode}"


def _lost(spec: dict, status: str, reason: str, wall_s: float, pid: int | None, rss_seen_mb: float | None) -> dict:
    return {"trial": spec["trial"], "seed": spec["seed"], "kind": spec["kind"], "status": status,
            "failure_reason": reason, "holes": [],
            "resources": {"wall_s": wall_s, "peak_rss_mb": rss_seen_mb, "peak_rss_scope": "sampled", "pid": pid}}


# --- local processes ---

class _Slot:
    def __init__(self, index: int, threads: int):
        self.index, self.threads = index, threads
        self.proc = None
        self.conn = None
        self.spec: dict | None = None
        self.t0 = 0.0  # when the trial was handed over
        self.t_started: float | None = None  # when the worker began it (its "started" message)
        self.n_run = 0
        self.rss_seen_mb = 0.0

    def start(self, ctx) -> None:
        """Start the worker with this slot's CPUs: the parent's main thread takes them for the
        moment of the fork, so the child has them from its first instruction (before any import)."""
        from peghole.campaign.execute import local_worker_main

        parent_conn, child_conn = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=local_worker_main, args=(child_conn, os.getpid()), daemon=True,
                           name=f"peghole-campaign-worker-{self.index}")
        cpus = slot_cpus(self.index, self.threads)
        mask = os.sched_getaffinity(0)
        saved = {v: os.environ.get(v) for v in THREAD_VARS}
        try:
            os.sched_setaffinity(0, cpus)
            os.environ.update({v: str(len(cpus)) for v in THREAD_VARS})
            proc.start()
        finally:
            os.sched_setaffinity(0, mask)
            for v, old in saved.items():
                if old is None:
                    os.environ.pop(v, None)
                else:
                    os.environ[v] = old
        child_conn.close()
        self.proc, self.conn, self.n_run = proc, parent_conn, 0

    def alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive()

    def stop(self, kill: bool = False) -> None:
        if self.proc is None:
            return
        if not kill and self.proc.is_alive():
            try:
                self.conn.send(None)
            except OSError:
                pass
            self.proc.join(5.0)
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5.0)
        self.conn.close()
        self.proc = self.conn = None

    def sample_rss(self) -> None:
        try:
            import psutil

            self.rss_seen_mb = max(self.rss_seen_mb, psutil.Process(self.proc.pid).memory_info().rss / 2**20)
        except Exception:
            pass


def run_local(specs: list[dict], workers: int, threads: int, timeout_s: float | None, finish: OnRecord,
              max_trials_per_worker: int | None = None) -> None:
    ctx = mp.get_context("spawn")
    queue = deque(specs)
    slots = [_Slot(k, threads) for k in range(max(1, min(workers, len(specs))))]
    try:
        while queue or any(s.spec for s in slots):
            for s in slots:
                if s.spec is not None or not queue:
                    continue
                spec = queue.popleft()
                for _ in range(2):
                    if not s.alive() or (max_trials_per_worker and s.n_run >= max_trials_per_worker):
                        s.stop()
                        s.start(ctx)
                    try:
                        s.conn.send(spec)
                        break
                    except OSError:  # died between trials: start a fresh one and send again
                        s.stop(kill=True)
                else:
                    finish(_lost(spec, "crashed", "could not hand the trial to a fresh worker process", 0.0, None, None))
                    continue
                s.spec, s.t0, s.t_started, s.rss_seen_mb = spec, time.monotonic(), None, 0.0
                s.n_run += 1
            busy = [s for s in slots if s.spec is not None]
            wait([s.conn for s in busy] + [s.proc.sentinel for s in busy], timeout=1.0)
            for s in busy:
                rec = None
                s.sample_rss()
                try:
                    while rec is None and s.conn.poll():
                        msg = s.conn.recv()
                        if msg == STARTED:
                            s.t_started = time.monotonic()
                        else:
                            rec = msg
                except (EOFError, OSError):
                    s.proc.join(5.0)
                now = time.monotonic()
                elapsed = now - s.t0
                if rec is None and not s.alive():
                    s.proc.join(5.0)
                    rec = _lost(s.spec, "crashed", _death_reason(s.proc.exitcode), elapsed, s.proc.pid, s.rss_seen_mb or None)
                    s.stop(kill=True)
                elif rec is None and timeout_s is not None and s.t_started is not None and now - s.t_started > timeout_s:
                    pid = s.proc.pid
                    s.stop(kill=True)
                    rec = _lost(s.spec, "timeout", f"trial ran over the {timeout_s:g} s timeout and was killed",
                                elapsed, pid, s.rss_seen_mb or None)
                elif rec is None and timeout_s is not None and s.t_started is None and elapsed > START_LIMIT_S:
                    pid = s.proc.pid
                    s.stop(kill=True)
                    rec = _lost(s.spec, "timeout", f"the worker did not start the trial within {START_LIMIT_S:g} s "
                                "(stuck importing the trial code?) and was killed", elapsed, pid, s.rss_seen_mb or None)
                if rec is not None:
                    s.spec = None
                    finish(rec)
    finally:
        for s in slots:
            s.stop(kill=s.spec is not None)


# --- Ray ---

def run_ray(specs: list[dict], workers: int | None, threads: int, timeout_s: float | None, finish: OnRecord,
            address: str | None = None) -> None:
    try:
        import ray
    except ImportError as e:
        raise ConfigError("--backend ray needs Ray: pip install 'ray==2.60.0'") from e
    from peghole.campaign.execute import RayTrialWorker, code_fingerprint

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    env = {v: str(threads) for v in THREAD_VARS}
    code, package_dir = code_fingerprint()
    started_here = not ray.is_initialized()
    if started_here:
        if not address:  # a local cluster's workers import the very package this process runs
            env["PYTHONPATH"] = os.pathsep.join(p for p in (str(Path(package_dir).parent), os.environ.get("PYTHONPATH")) if p)
        kw = dict(runtime_env={"env_vars": env}, include_dashboard=False, log_to_driver=False,
                  logging_level="ERROR", configure_logging=True)
        if address:
            ray.init(address=address, **kw)
        else:
            n = workers or max(1, (os.cpu_count() or 1) // threads)
            ray.init(num_cpus=n * threads, object_store_memory=128 * 2**20, **kw)
    try:
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1)) // threads)
        Actor = ray.remote(num_cpus=threads, max_restarts=0, max_task_retries=0)(RayTrialWorker)
        n_slots = max(1, min(workers, len(specs)))
        actors = {k: Actor.remote(k, threads) for k in range(n_slots)}
        try:
            codes = ray.get([a.code.remote() for a in actors.values()])
        except ray.exceptions.RayError as e:
            raise ConfigError("Ray workers could not start: " + _first_line(e)) from e
        for theirs, where in codes:
            # A local cluster must import the same package; a remote one must hold the same code.
            if (where != package_dir) if not address else (theirs != code):
                raise ConfigError(f"Ray workers import peghole from {where} (code {theirs}), this campaign runs "
                                  f"{package_dir} (code {code}): their results would not be this code's; install "
                                  "the same peghole on every node")
        queue = deque(specs)
        running: dict = {}  # object ref -> (slot, spec, t0)
        while queue or running:
            idle = [k for k in actors if k not in {v[0] for v in running.values()}]
            for k in idle:
                if not queue:
                    break
                spec = queue.popleft()
                running[actors[k].run.remote(spec)] = (k, spec, time.monotonic())
            ready, _ = ray.wait(list(running), num_returns=1, timeout=1.0)
            for ref in ready:
                k, spec, t0 = running.pop(ref)
                try:
                    rec = ray.get(ref)
                except ray.exceptions.RayActorError as e:
                    rec = _lost(spec, "crashed", "worker process died (Ray: " + _first_line(e) + ")", time.monotonic() - t0, None, None)
                    actors[k] = Actor.remote(k, threads)
                except ray.exceptions.RayError as e:
                    rec = _lost(spec, "crashed", "Ray failed the trial: " + _first_line(e), time.monotonic() - t0, None, None)
                    ray.kill(actors[k])
                    actors[k] = Actor.remote(k, threads)
                finish(rec)
            if timeout_s is not None:
                now = time.monotonic()
                for ref, (k, spec, t0) in list(running.items()):
                    if now - t0 > timeout_s:
                        running.pop(ref)
                        ray.kill(actors[k])
                        actors[k] = Actor.remote(k, threads)
                        finish(_lost(spec, "timeout", f"trial ran over the {timeout_s:g} s timeout and was killed",
                                     now - t0, None, None))
    finally:
        if started_here:
            ray.shutdown()


def _first_line(e: Exception) -> str:
    """The useful part of a Ray error: the exit type and detail when Ray gives them."""
    text = " ".join(str(e).split())
    if "Worker exit type:" in text:
        return text[text.index("Worker exit type:"):].split(" Some common causes")[0]
    return text[:300] or type(e).__name__


# --- the campaign ---

def run_campaign(cfg: CampaignConfig, out: str | Path, *, workers: int | None = None, resume: bool = False,
                 backend: str = "local", ray_address: str | None = None, on_record: OnRecord | None = None,
                 max_trials_per_worker: int | None = None, report: bool = True) -> list[dict]:
    """Run (or resume) the campaign into folder ``out``; returns every trial record, by trial.

    ``on_record`` is called with each newly finished trial after it is stored. With ``report``
    the folder also gets the Table-2-like table, the figures and ``report.html``.
    """
    if backend not in ("local", "ray"):
        raise ConfigError(f"backend {backend!r}: use 'local' or 'ray'")
    if workers is not None and workers < 1:
        raise ConfigError(f"workers = {workers}: need at least 1")
    store = TrialStore(out)
    try:
        cfg = store.open(cfg, resume)
        records = _run(store, cfg, workers, backend, ray_address, on_record, max_trials_per_worker)
    finally:
        store.close()
    if report:
        from peghole.campaign.report import write_report

        write_report(out, cfg, records)
    return records


def _run(store: TrialStore, cfg: CampaignConfig, workers: int | None, backend: str, ray_address: str | None,
         on_record: OnRecord | None, max_trials_per_worker: int | None) -> list[dict]:
    specs = trial_specs(cfg, store.done())
    hole_names: dict[str, list[str]] = {}

    def finish(rec: dict) -> None:
        if rec["status"] != "ok" and not rec["holes"]:
            rec["holes"] = _failed_holes(cfg, rec, hole_names)
        if "draws" not in rec:  # a worker that died: what its seed had drawn
            rec["draws"] = _draws(cfg, rec)
        rec["resources"]["backend"] = backend
        store.append(rec)
        if on_record is not None:
            on_record(rec)

    if specs:
        if backend == "local":
            n = workers or max(1, (os.cpu_count() or 1) // cfg.threads_per_trial)
            run_local(specs, n, cfg.threads_per_trial, cfg.trial_timeout_s, finish, max_trials_per_worker)
        else:
            run_ray(specs, workers, cfg.threads_per_trial, cfg.trial_timeout_s, finish, ray_address)
    return sorted((r for r in store.read() if r["trial"] < cfg.trials), key=lambda r: r["trial"])


def _draws(cfg: CampaignConfig, rec: dict) -> dict:
    from peghole.campaign.trials import TRIALS

    try:
        return TRIALS[cfg.kind].draws(cfg.trial_config(rec["seed"]), rec["seed"])
    except Exception:
        return {}


def _failed_holes(cfg: CampaignConfig, rec: dict, cache: dict) -> list[dict]:
    """Every hole of a trial that did not run to the end, failed with the trial's reason."""
    from peghole.campaign.trials import TRIALS, hole_result

    if "names" not in cache:
        try:
            cache["names"] = TRIALS[cfg.kind].hole_names(cfg.trial_config(rec["seed"]))
        except Exception:
            cache["names"] = []
    return [hole_result(n, False, failure_reason=f"trial {rec['status']}: {rec['failure_reason']}") for n in cache["names"]]
