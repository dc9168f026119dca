"""peghole campaign: kill and resume, Ray vs local, dying workers, bad config, the report in Chromium."""

import json
import os
import shutil
import subprocess
import sys
import time
from html.parser import HTMLParser
from pathlib import Path

import pytest
import typer
import yaml
from typer.testing import CliRunner

from peghole.campaign.cli import campaign_command
from peghole.campaign.config import CampaignConfig
from peghole.campaign.runner import run_campaign
from peghole.campaign.store import TrialStore, strip_timing
from peghole.config import load_config
from peghole.errors import ConfigError
from conftest import time_budget

# Small localize trials: the plate, 320x240 depth images, 4 views (~1-4 s each).
SMALL = {"scene": {"workpiece": "plate"}, "camera": {"width": 320, "height": 240}, "scan": {"n_views": 4}}
ROOT = Path(__file__).resolve().parents[1]


def _cli():
    app = typer.Typer(add_completion=False)
    app.command()(campaign_command)
    return app


def _write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted campaign of 3 localize trials on 2 workers."""
    out = tmp_path_factory.mktemp("reference")
    records = run_campaign(CampaignConfig(kind="localize", trials=3, trial=SMALL), out, workers=2)
    return out, records


@pytest.mark.slow
def test_uninterrupted_campaign(reference):
    out, records = reference
    assert [r["trial"] for r in records] == [0, 1, 2] and [r["seed"] for r in records] == [0, 1, 2]
    ok = [r for r in records if r["status"] == "ok"]
    assert ok, [r["failure_reason"] for r in records]  # the comparisons below need real results
    for r in ok:
        assert [h["name"] for h in r["holes"]] == ["p1", "p2", "p3"]
        assert r["draws"]["light"] in ("normal", "dim", "bright")
        for h in r["holes"]:
            assert h["search_s"] is None  # localize has no search phase
            if h["success"]:
                assert 0 <= h["plane_error_mm"] <= h["error_mm"] + 1e-9 < 20
        # peak resident memory is measured per trial and stays far below 2 GB
        assert r["resources"]["peak_rss_scope"] == "trial"
        assert 50 < r["resources"]["peak_rss_mb"] < 2048
        assert r["resources"]["cpus"] == 1
    for name in ("campaign.yaml", "trials.jsonl", "table2.csv", "fig11_position_error.png", "report.html"):
        assert (out / name).is_file(), name


@pytest.mark.slow
def test_kill_after_first_trial_and_resume_equals_uninterrupted(reference, tmp_path):
    import psutil

    cfg_path = _write(tmp_path / "c.yaml", {"kind": "localize", "trials": 3, "trial": SMALL})
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "peghole.campaign.cli", "--config", str(cfg_path), "--workers", "2",
                             "--out", str(out)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    wait_s = time_budget(120.0)
    store, deadline, workers = TrialStore(out), time.monotonic() + wait_s, set()
    while not store.read():
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline, f"no trial finished within {wait_s:.0f} s"
        workers |= {p.pid for p in psutil.Process(proc.pid).children(recursive=True)}
        time.sleep(0.05)
    proc.kill()  # SIGKILL: no chance to clean up
    proc.wait()
    before = (out / "trials.jsonl").read_bytes()
    n_before = len(store.read())
    assert 1 <= n_before < 3  # the campaign really was interrupted
    # the workers die with the campaign (they would otherwise run on and append nothing)
    assert len(workers) >= 2
    gone_by = time.monotonic() + time_budget(10.0)
    while any(psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE for p in workers):
        assert time.monotonic() < gone_by, "campaign workers outlived the killed campaign"
        time.sleep(0.1)

    r = CliRunner().invoke(_cli(), ["--out", str(out), "--resume", "--workers", "2"])
    assert r.exit_code == 0, r.output
    after = (out / "trials.jsonl").read_bytes()
    assert after.startswith(before)  # append-only: nothing stored was rewritten
    lines = [json.loads(x) for x in after.splitlines()]
    assert sorted(x["trial"] for x in lines) == [0, 1, 2]  # exactly 3 results, none run twice
    assert len(lines) - n_before == 3 - n_before  # the resume ran only the missing trials
    resumed = sorted(lines, key=lambda x: x["trial"])
    assert [strip_timing(x) for x in resumed] == [strip_timing(x) for x in reference[1]]


@pytest.mark.slow
def test_ray_local_cluster_equals_local_backend(reference, tmp_path):
    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.fail("the Ray backend test needs Ray: .venv/bin/pip install 'ray==2.60.0'")
    records = run_campaign(CampaignConfig(kind="localize", trials=2, trial=SMALL), tmp_path / "ray", workers=2,
                           backend="ray", report=False)
    assert [r["resources"]["backend"] for r in records] == ["ray", "ray"]
    assert all(r["resources"]["cpus"] == 1 for r in records if r["status"] in ("ok", "error"))
    assert [strip_timing(r) for r in records] == [strip_timing(r) for r in reference[1][:2]]


@pytest.mark.slow
def test_ray_refuses_workers_that_run_other_code(tmp_path, monkeypatch):
    pytest.importorskip("ray", reason="covered by the failing Ray test above")
    import peghole.campaign.execute as execute

    monkeypatch.setattr(execute, "_CODE", ("0123456789abcdef", "/elsewhere/peghole"))
    with pytest.raises(ConfigError, match="Ray workers import peghole from"):
        run_campaign(CampaignConfig(kind="probe", trials=1), tmp_path / "c", workers=1, backend="ray")
    assert not (tmp_path / "c" / "trials.jsonl").exists()


def _probe_campaign(out: Path, **kw) -> list[dict]:
    cfg = CampaignConfig(kind="probe", trials=6, trial_timeout_s=2.0,
                         trial={"exit_seeds": [1], "segfault_seeds": [2], "raise_seeds": [3], "hang_seeds": [4],
                                "unreachable": ["h2"]})
    return run_campaign(cfg, out, workers=2, **kw)


@pytest.mark.slow
def test_dying_worker_is_reported_and_the_campaign_goes_on(tmp_path):
    records = _probe_campaign(tmp_path / "probe")
    assert [r["status"] for r in records] == ["ok", "crashed", "crashed", "error", "timeout", "ok"]
    reasons = [r["failure_reason"] or "" for r in records]
    assert "exited with code 3" in reasons[1]
    assert "SIGSEGV" in reasons[2]
    assert "PegholeError" in reasons[3] and "seed 3" in reasons[3]
    assert "timeout" in reasons[4]
    for r in records[1:5]:  # every hole of a lost trial is marked failed, with the trial's reason
        assert [h["name"] for h in r["holes"]] == ["h1", "h2", "h3"]
        assert all(not h["success"] and r["failure_reason"] in h["failure_reason"] for h in r["holes"])
    for r in (records[0], records[5]):  # an unreachable hole is reported and skipped, the others done
        h = {h["name"]: h for h in r["holes"]}
        assert not h["h2"]["success"] and "unreachable" in h["h2"]["failure_reason"]
        assert h["h1"]["search_s"] is not None and h["h3"]["error_mm"] is not None
    assert len(TrialStore(tmp_path / "probe").read()) == 6


def test_torn_last_line_is_discarded_on_resume(tmp_path):
    out = tmp_path / "torn"
    cfg = CampaignConfig(kind="probe", trials=3)
    first = run_campaign(cfg, out, workers=1, report=False)
    path = out / "trials.jsonl"
    lines = path.read_bytes().splitlines(keepends=True)
    path.write_bytes(b"".join(lines[:2]) + lines[2][: len(lines[2]) // 2])  # killed mid-write
    assert len(TrialStore(out).read()) == 2
    again = run_campaign(cfg, out, workers=1, resume=True, report=False)
    assert [strip_timing(r) for r in again] == [strip_timing(r) for r in first]
    assert all(json.loads(x) for x in path.read_bytes().splitlines())  # every line whole again


def test_bad_config_is_rejected_naming_the_field(tmp_path):
    cases = {
        "trial.scene.max_ofset_m": {"kind": "localize", "trial": {"scene": {"max_ofset_m": 0.1}}},
        "trial.camera.width": {"trial": {"camera": {"width": 4}}},
        "trials": {"trials": 0},
        "trails": {"trails": 3},
        "kind": {"kind": "cycel"},
        "trial.seed": {"trial": {"seed": 3}},
    }
    for field, data in cases.items():
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            load_config(_write(tmp_path / "bad.yaml", data), CampaignConfig)
    r = CliRunner().invoke(_cli(), ["--config", str(_write(tmp_path / "bad.yaml", cases["trial.camera.width"])),
                                    "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "trial.camera.width" in r.output
    assert not (tmp_path / "o" / "trials.jsonl").exists()


@pytest.mark.slow
def test_resume_refuses_a_different_config_and_a_new_campaign_refuses_a_used_folder(tmp_path):
    out = tmp_path / "c"
    run_campaign(CampaignConfig(kind="probe", trials=2, seed=5), out, workers=1, report=False)
    with pytest.raises(ConfigError, match="seed"):
        run_campaign(CampaignConfig(kind="probe", trials=2, seed=6), out, resume=True)
    with pytest.raises(ConfigError, match="--resume"):
        run_campaign(CampaignConfig(kind="probe", trials=2, seed=5), out)
    # one campaign at a time per folder
    holder = TrialStore(out)
    holder.open(load_config(out / "campaign.yaml", CampaignConfig), resume=True)
    try:
        with pytest.raises(ConfigError, match="another campaign is running"):
            run_campaign(CampaignConfig(kind="probe", trials=2, seed=5), out, resume=True)
    finally:
        holder.close()
    # more trials on resume extends the campaign with the same seeds
    records = run_campaign(CampaignConfig(kind="probe", trials=3, seed=5), out, resume=True, workers=1, report=False)
    assert [r["seed"] for r in records] == [5, 6, 7]
    assert load_config(out / "campaign.yaml", CampaignConfig).trials == 3


# --- the report, rendered by headless Chromium ---

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# Added to a copy of the report: records each image's decoded size in the DOM once loaded.
MEASURE = ("<script>window.addEventListener('load', () => { for (const i of document.images) {"
           " i.setAttribute('data-w', i.naturalWidth); i.setAttribute('data-h', i.naturalHeight); }"
           " document.body.setAttribute('data-loaded', '1'); });</script>")


def _chromium() -> str:
    for name in (os.environ.get("PEGHOLE_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    pytest.fail("the report test renders report.html in headless Chromium, which is not installed: "
                "apt-get install -y chromium (or set PEGHOLE_CHROMIUM to a Chrome/Chromium binary)")


class _Dom(HTMLParser):
    def __init__(self):
        super().__init__()
        self.tables: dict[str, int] = {}  # id -> body rows
        self.images: dict[str, tuple[int, int]] = {}
        self.cells: list[str] = []
        self.loaded = False
        self._table = None
        self._in_body = self._in_td = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._table = a.get("id", "?")
            self.tables[self._table] = 0
        elif tag == "tbody":
            self._in_body = True
        elif tag == "tr" and self._in_body:
            self.tables[self._table] += 1
        elif tag == "td":
            self._in_td = True
        elif tag == "img":
            self.images[a.get("id", "?")] = (int(a.get("data-w", 0)), int(a.get("data-h", 0)))
        elif tag == "body":
            self.loaded = a.get("data-loaded") == "1"

    def handle_endtag(self, tag):
        if tag == "tbody":
            self._in_body = False
        elif tag == "td":
            self._in_td = False

    def handle_data(self, data):
        if self._in_td and self._table == "table2":
            self.cells.append(data.strip())


def _render(report: Path, tmp_path: Path) -> _Dom:
    page = tmp_path / f"render_{report.parent.name}.html"
    page.write_text(report.read_text(encoding="utf-8").replace("</body>", MEASURE + "</body>"), encoding="utf-8")
    r = subprocess.run([_chromium(), *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'chromium-profile'}",
                        "--virtual-time-budget=10000", "--dump-dom", page.as_uri()],
                       capture_output=True, text=True, timeout=time_budget(90.0))
    assert r.returncode == 0, r.stderr[-2000:]
    dom = _Dom()
    dom.feed(r.stdout)
    assert dom.loaded, "the page did not finish loading"
    return dom


@pytest.mark.slow
def test_report_renders_in_chromium(reference, tmp_path):
    # a campaign with search durations, failed holes and lost trials: every part of the report
    _probe_campaign(tmp_path / "probe")
    dom = _render(tmp_path / "probe" / "report.html", tmp_path)
    assert {"summary", "conditions", "table2", "failures", "resources"} <= set(dom.tables)
    assert dom.tables["table2"] == 6 and dom.tables["resources"] == 6
    assert dom.tables["failures"] == 4 + 2  # 4 lost trials + hole h2 unreachable in trials 0 and 5
    assert "–" in dom.cells and "crashed" in dom.cells and "timeout" in dom.cells
    for img in ("fig9_search_duration", "fig11_position_error"):
        w, h = dom.images.get(img, (0, 0))
        assert w > 100 and h > 100, f"{img} missing or not decoded: {dom.images}"
    # the localize campaign's report: Fig. 11 image, no search phase for Fig. 9
    dom = _render(reference[0] / "report.html", tmp_path)
    assert dom.tables["table2"] == 3
    assert min(dom.images.get("fig11_position_error", (0, 0))) > 100
    assert "fig9_search_duration" not in dom.images
