"""``peghole campaign``: the command function; peghole.cli registers it
(``app.command("campaign")(campaign_command)``)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path

import typer

from peghole.cli_common import fail


class Backend(str, Enum):
    local = "local"
    ray = "ray"


def campaign_command(
    trials: int | None = typer.Option(None, help="number of trials (default: the config's, else 35)"),
    workers: int | None = typer.Option(None, help="trials run at once (default: CPUs / threads_per_trial)"),
    config: Path | None = typer.Option(None, help="campaign YAML (kind, trials, seed, trial: the kind's config)"),
    out: Path = typer.Option(Path("campaign"), help="output folder: campaign.yaml, trials.jsonl, report.html"),
    resume: bool = typer.Option(False, "--resume", help="continue the campaign stored in --out; runs only missing trials"),
    backend: Backend = typer.Option(Backend.local, help="local processes or a Ray cluster"),
    ray_address: str | None = typer.Option(None, help="Ray cluster address (e.g. auto, ray://host:10001); "
                                                      "default: a local cluster for this campaign"),
    seed: int | None = typer.Option(None, help="trial i runs with seed + i (default: the config's, else 0)"),
    kind: str | None = typer.Option(None, help="trial kind: a cell (arm, insert, gantry, plug, localize) or probe (default: the config's, else arm)"),
) -> None:
    """Run many randomized trials of a cell (placement, light, fabrication ...) and report them:
    success rate, per-hole position errors and search times, their distributions, report.html.
    Each trial is stored as soon as it finishes; a killed campaign continues with --resume."""
    import os
    import shutil
    import tempfile

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from peghole.campaign import stages
    from peghole.campaign.config import CampaignConfig
    from peghole.campaign.report import summarize
    from peghole.campaign.runner import run_campaign
    from peghole.campaign.store import TrialStore
    from peghole.config import load_config
    from peghole.errors import ConfigError, PegholeError

    console, err = Console(), Console(stderr=True)
    stage_dir = None
    try:
        if resume and TrialStore(out).stored_config() is None:
            raise ConfigError(f"--resume: {out} holds no campaign (no campaign.yaml); start one without --resume")
        if config is not None:
            cfg = load_config(config, CampaignConfig)
        elif resume and (stored := TrialStore(out).stored_config()) is not None:
            cfg = stored
        else:
            cfg = CampaignConfig()
        overrides = {k: v for k, v in (("trials", trials), ("seed", seed), ("kind", kind)) if v is not None}
        if overrides:
            data = cfg.model_dump(mode="json") | overrides
            if "kind" in overrides and overrides["kind"] != cfg.kind and config is None:
                data["trial"] = {}  # the default trial config belongs to the default kind
            cfg = CampaignConfig.model_validate(data)
        done = len(TrialStore(out).done()) if resume else 0
        stage_dir = Path(tempfile.mkdtemp(prefix="peghole-stages-"))  # each running trial's stage (campaign.stages)
        os.environ[stages.ENV] = str(stage_dir)
        plain = not console.is_terminal
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   _StageColumn(stage_dir))
        with _PlainStages(stage_dir, plain) as watcher, Progress(*columns, console=console, transient=True, disable=plain) as bar:
            task = bar.add_task(f"{cfg.kind} trials", total=cfg.trials, completed=min(done, cfg.trials))

            def on_record(r: dict) -> None:
                watcher.drain(r["seed"])  # its last stages, before its file goes
                stages.finished(stage_dir, r["seed"])
                ok = sum(h["success"] for h in r["holes"])
                res = r.get("resources", {})
                line = (f"trial {r['trial']:3d} (seed {r['seed']}): {r['status']}, {ok}/{len(r['holes'])} holes, "
                        f"{res.get('wall_s', 0):.1f} s, peak {res.get('peak_rss_mb') or 0:.0f} MiB")
                if r["status"] != "ok":
                    line = f"[red]{line}: {r['failure_reason']}[/]"
                bar.console.print(line)
                bar.advance(task)

            records = run_campaign(cfg, out, workers=workers, resume=resume, backend=backend.value,
                                   ray_address=ray_address, on_record=on_record)
    except PegholeError as e:
        fail(e)
    except KeyboardInterrupt:
        err.print(f"interrupted: {len(TrialStore(out).done())} trial(s) are stored in {out}; "
                  "continue with --resume")
        raise typer.Exit(code=130)
    except ValueError as e:  # pydantic's ValidationError for a bad override
        from pydantic import ValidationError

        from peghole.config import validation_message

        fail(ValueError(validation_message(e)) if isinstance(e, ValidationError) else e)
    finally:
        if stage_dir is not None:
            os.environ.pop(stages.ENV, None)
            shutil.rmtree(stage_dir, ignore_errors=True)
    s = summarize(records)
    rate = "–" if s["success_rate"] is None else f"{100 * s['success_rate']:.1f} %"
    e = s["position_error_mm"]
    console.print(f"{s['trials']} trials: success rate {rate} ({s['holes_succeeded']}/{s['holes']} holes)"
                  + (f", position error mean {e['mean']:.2f} mm (max {e['max']:.2f})" if e else ""))
    if len(s["code_versions"]) > 1:
        err.print(f"[yellow]warning:[/] the trials ran with {len(s['code_versions'])} different versions of the "
                  "peghole code (edited between run and resume?); their results may not be comparable")
    console.print(f"report: {out / 'report.html'}")


def _StageColumn(folder: Path):
    """A progress column: the stage of each running trial ("seed 3: scan · seed 4: p1: insert")."""
    from rich.progress import ProgressColumn
    from rich.text import Text

    from peghole.campaign.stages import running

    class StageColumn(ProgressColumn):
        def render(self, task) -> Text:
            now = running(folder)
            return Text(" · ".join(f"seed {k}: {v}" for k, v in sorted(now.items()))[:100], style="dim")

    return StageColumn()


class _PlainStages:
    """Without a terminal: one plain line (stderr) for each stage a running trial reaches.

    Polled twice a second; ``drain`` prints what a trial reached since the last poll before its
    stage file goes (a trial that ends between two polls still shows all its stages).
    """

    def __init__(self, folder: Path, active: bool) -> None:
        import threading
        import time

        self.folder, self.active, self.stop = folder, active, threading.Event()
        self.lock, self.printed, self.t0 = threading.Lock(), {}, time.perf_counter()
        self.thread = threading.Thread(target=self._watch, daemon=True)

    def _print_new(self, seed: int | None = None) -> None:
        import sys
        import time

        from peghole.campaign.stages import history

        with self.lock:
            for s, lines in sorted(history(self.folder, seed).items()):
                for stage in lines[self.printed.get(s, 0):]:
                    print(f"[{time.perf_counter() - self.t0:6.1f} s] trial seed {s}: {stage}", file=sys.stderr, flush=True)
                self.printed[s] = max(self.printed.get(s, 0), len(lines))

    def _watch(self) -> None:
        while not self.stop.wait(0.5):
            self._print_new()

    def drain(self, seed: int) -> None:
        if self.active:
            self._print_new(seed)

    def __enter__(self):
        if self.active:
            self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        if self.active:
            self.thread.join(2.0)


if __name__ == "__main__":  # python -m peghole.campaign.cli ... (peghole campaign once registered)
    typer.run(campaign_command)
