"""What a user sees (issue #21): the force/time plot holds its peaks and shows the force
components, the gantry and plug overlays are the trial's own images, a Rerun recording per cell
(written in rerun's strict mode, read back by rerun's own reader), `peghole view`, the video of
an insertion, and the campaign report without paper numbers or dict reprs in headless Chromium."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from peghole.cli import app

rr = pytest.importorskip("rerun", reason="the recording tests need rerun-sdk (pip install -e '.[viz]')")
RERUN = Path(sys.executable).with_name("rerun")


def read_recording(path: Path) -> dict[str, dict]:
    """rerun's own reader (`rerun rrd verify`, `rerun rrd print`): entity path -> {"columns": set of
    Archetype:field, "rows": rows logged}."""
    v = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert v.returncode == 0, v.stderr[-2000:]
    p = subprocess.run([str(RERUN), "rrd", "print", str(path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    out: dict[str, dict] = defaultdict(lambda: {"columns": set(), "rows": 0})
    for m in re.finditer(r"with (\d+) rows .*? - (/\S*) - data columns: \[([^\]]*)\]", p.stdout):
        e = out[m.group(2)]
        e["rows"] += int(m.group(1))
        e["columns"] |= set(m.group(3).split())
    assert out, p.stdout[:2000]
    return dict(out)


def archetypes(rec: dict, prefix: str) -> set[str]:
    return {c.split(":")[0] for k, e in rec.items() if k.startswith(prefix) for c in e["columns"]}


# --------------------------------------------------------------------------- one insertion, filmed


@pytest.fixture(scope="module")
def insertion(tmp_path_factory):
    """One insertion from above the hole (record=True), filmed where EGL is present."""
    from peghole.cell.insert_job import InsertJob, run_insert
    from peghole.cell.video import filming, video_unavailable

    out = tmp_path_factory.mktemp("insert")
    job = InsertJob(start="above", seed=0)
    video = out / "run.mp4" if video_unavailable() is None else None
    with filming(video) as filmer:
        result = run_insert(job)
    return job, result, out, video, (filmer.frames if filmer else None)


@pytest.mark.slow
def test_force_traces_hold_the_components_and_the_plot_the_peaks(insertion):
    from peghole.cell.insert_job import _limits, write_plots

    job, r, out, _, _ = insertion
    tr = r.traces
    assert r.success, r.failure_reason
    # the estimated components are the observer's wrench: their norm is |f̂| of the skill's log
    np.testing.assert_allclose(np.linalg.norm(tr["f_est_xyz"], axis=1), tr["f_est_abs"], rtol=1e-9, atol=1e-9)
    # the true components (MuJoCo's contact forces, summed) agree with the true |f| (the joint-space
    # constraint forces mapped to the tip) where there is real contact
    f_sum = np.linalg.norm(tr["f_true_xyz"], axis=1)
    pressed = tr["f_true"] > 2.0
    assert pressed.sum() > 200
    assert np.median(np.abs(f_sum[pressed] - tr["f_true"][pressed]) / tr["f_true"][pressed]) < 0.05
    # pushing into the part: the contact force on the robot points out of the hole (+axis), as estimated
    axis = tr["T_base_hole"][:3, 2]
    assert np.median(tr["f_true_xyz"][pressed] @ axis) > 1.0 and np.median(tr["f_est_xyz"][pressed] @ axis) > 1.0
    # the axes hold every sample: the printed peaks are inside them (no percentile clipping)
    lo, hi = _limits(tr["f_true"], tr["f_est_abs"], tr["f_est_n"])
    assert hi > r.peak_true_force_n and hi > r.peak_force_n and lo < tr["f_est_n"].min()
    files = write_plots(r, out / "plots")
    assert [f.name for f in files] == ["force_time.png", "search_path.png", "depth_time.png"]
    assert all(f.stat().st_size > 20_000 for f in files)


@pytest.mark.slow
def test_video_frames_match_the_simulated_duration(insertion, tmp_path):
    import cv2

    from peghole.cell.video import check_video_path, video_unavailable
    from peghole.errors import ConfigError

    with pytest.raises(ConfigError, match=r"\.mp4"):
        check_video_path(tmp_path / "run.avi")
    reason = video_unavailable()
    if reason is not None:  # the refusal names why, then there is nothing to film here
        with pytest.raises(ConfigError, match="EGL"):
            check_video_path(tmp_path / "run.mp4")
        pytest.skip(reason)
    _, r, _, video, frames = insertion
    cap = cv2.VideoCapture(str(video))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(30.0)
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (960, 480)
    assert n == frames and abs(n - r.sim_s * 30.0) <= 1.5, (n, frames, r.sim_s)  # 30 frames per simulated second
    ok, first = cap.read()
    assert ok and first.std() > 5.0  # a picture, not a blank frame
    assert not (video.parent / f".{video.name}.part.mp4").exists()


@pytest.mark.slow
def test_insert_recording_has_the_robot_the_part_and_the_forces(insertion, tmp_path):
    from peghole.cell.recording import write_recording

    job, r, _, _, _ = insertion
    path = write_recording("insert", r, job, tmp_path / "insert.rrd", strict=True)
    rec = read_recording(path)
    assert {"Mesh3D", "Transform3D"} <= archetypes(rec, "/world/part_true")
    links = [k for k in rec if k.startswith("/world/robot/geom_") and not k.endswith("/mesh")]
    assert len(links) >= 8  # the arm's links, the hand, the fingers
    n_frames = int(r.sim_s * 30) - 2
    assert all(rec[k]["rows"] >= n_frames for k in links)  # one pose per frame (30 per simulated second)
    assert "LineStrips3D" in archetypes(rec, "/world/insertion/tip_path")
    assert "Arrows3D" in archetypes(rec, "/world/insertion/hole_estimated")
    for name in ("true_abs", "estimated_abs", "estimated_Fz", "true_Fz"):
        assert rec[f"/forces/insertion/{name}"]["rows"] >= n_frames, name


# --------------------------------------------------------------------------- gantry, plug


@pytest.mark.slow
def test_gantry_overlay_and_recording(tmp_path):
    from peghole.cell.gantry_config import GantryCellConfig
    from peghole.cell.gantry_job import run_gantry
    from peghole.cell.overlays import draw_gantry_matches, gantry_outlines, gantry_views
    from peghole.cell.recording import write_recording

    cfg = GantryCellConfig(seed=2, refine="none")
    rep = run_gantry(cfg)
    views = gantry_views(cfg.model_copy(update={"seed": 0}), rep)  # the run's seed is the report's
    items = gantry_outlines(cfg, rep, views)
    found = [it for it in items if it["found"]]
    assert len(found) >= 6
    for it in found:  # the found outline lies on the true one in the image the matcher saw
        d = np.linalg.norm(it["estimate"]["centre_px"] - it["truth"]["centre_px"])
        assert d < 3.0, (it["name"], d)
        e, t = it["estimate"]["outline_px"], it["truth"]["outline_px"]  # up to the shape's symmetry: nearest vertices
        assert np.linalg.norm(e[:, None] - t[None], axis=2).min(axis=1).max() < 3.0, it["name"]
    png = draw_gantry_matches(cfg, rep, tmp_path / "gantry_matches.png", views)
    assert png.stat().st_size > 50_000
    rec = read_recording(write_recording("gantry", rep, cfg, tmp_path / "gantry.rrd", strict=True))
    assert "Image" in archetypes(rec, "/top/undistorted") and "Image" in archetypes(rec, "/top/raw")
    assert len([k for k in rec if k.startswith("/top/undistorted/found/") and k.endswith("/centre")]) == len(found)


@pytest.mark.slow
def test_plug_overlay_is_the_trials_mask_and_recording(tmp_path):
    from peghole.cell.overlays import draw_plug, plug_views
    from peghole.cell.plug_job import PlugJob, run_plug
    from peghole.cell.recording import write_recording
    from peghole.perception.segment.metrics import confusion, dice

    job = PlugJob(seed=1, segmenter="geometric", calibration="error", insert=False)
    rep = run_plug(job)
    v = plug_views(job.model_copy(update={"seed": 0}), rep)  # the run's seed is the report's
    assert dice(*confusion(v.mask, v.label > 0)) == pytest.approx(rep["mask_dice"], abs=1e-12)  # the same images
    dt = np.linalg.norm(v.T_cam_part_true[:3, 3] - v.T_cam_part_estimated[:3, 3]) * 1e3
    assert dt == pytest.approx(rep["pose_translation_error_mm"], abs=1e-6)
    assert draw_plug(job, rep, tmp_path / "plug_segmentation.png", v).stat().st_size > 50_000
    rec = read_recording(write_recording("plug", rep, job, tmp_path / "plug.rrd", strict=True))
    assert {"Pinhole", "Transform3D"} <= archetypes(rec, "/world/camera")
    assert "DepthImage" in archetypes(rec, "/world/camera/depth")
    assert "SegmentationImage" in archetypes(rec, "/world/camera/segmentation")
    assert "Mesh3D" in archetypes(rec, "/world/part_estimated") and "Mesh3D" in archetypes(rec, "/world/part_true")


# --------------------------------------------------------------------------- the command line: run --rerun, view


SMALL_LOCALIZE = ["--set", "scene.workpiece=plate", "--set", "camera.width=320", "--set", "camera.height=240",
                  "--set", "scan.n_views=4"]


def test_run_rerun_writes_the_recording_and_view_says_how_to_open_it(tmp_path, monkeypatch):
    out = tmp_path / "loc"
    r = CliRunner().invoke(app, ["run", "--cell", "localize", "--rerun", "--out", str(out), *SMALL_LOCALIZE])
    assert r.exit_code in (0, 1), r.output
    rec = read_recording(out / "localize.rrd")
    assert len([k for k in rec if re.fullmatch(r"/world/scan_views/\d+", k)]) == 4
    assert {"Pinhole", "Transform3D"} <= archetypes(rec, "/world/scan_views/0")
    assert "DepthImage" in archetypes(rec, "/world/scan_views/0/depth")
    assert "Mesh3D" in archetypes(rec, "/world/part_true") and "Mesh3D" in archetypes(rec, "/world/part_estimated")
    report = json.loads((out / "report.json").read_text())
    assert len([k for k in rec if k.endswith("/estimated") and k.startswith("/world/holes/")]) == len(report["holes"])
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    v = CliRunner().invoke(app, ["view", str(out)])
    assert v.exit_code == 0, v.output
    assert f"rerun {out / 'localize.rrd'}" in " ".join(v.output.split()) and "no display" in v.output


@pytest.mark.slow
def test_arm_cycle_recording(tmp_path):
    cfg = tmp_path / "cycle.yaml"
    cfg.write_text("scene: {workpiece: plate}\nscan: {n_views: 4}\ncamera: {width: 320, height: 240}\n"
                   "perception: {localize: {ransac_iterations: 20000}}\n")
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["run", "--config", str(cfg), "--out", str(out), "--seed", "1", "--rerun"])
    assert r.exit_code == 0, r.output
    rec = read_recording(out / "arm.rrd")
    views = json.loads((out / "report.json").read_text())["draws"]["views"]  # the scan poses reached
    assert 3 <= views <= 4 and len([k for k in rec if re.fullmatch(r"/world/scan_views/\d+", k)]) == views
    assert "DepthImage" in archetypes(rec, "/world/scan_views/0/depth")
    assert "Mesh3D" in archetypes(rec, "/world/part_estimated") and "Mesh3D" in archetypes(rec, "/world/part_true")
    assert "Points3D" in archetypes(rec, "/world/reconstruction")
    for hole in ("p1", "p2", "p3"):
        assert "LineStrips3D" in archetypes(rec, f"/world/insertions/{hole}/tip_path")
        assert rec[f"/forces/insertions/{hole}/true_abs"]["rows"] > 30
    links = [k for k in rec if k.startswith("/world/robot/geom_") and not k.endswith("/mesh")]
    assert len(links) >= 8
    robot_s = json.loads((out / "metrics.json").read_text())["timings_s"]["robot_total"]
    assert robot_s > 20 and all(rec[k]["rows"] >= 30 * robot_s - 5 for k in links)  # the whole run, not only insertions


# --------------------------------------------------------------------------- the campaign report in Chromium


def _records():
    """Three independent trials of an arm-like kind: nested draws, one failed hole."""
    recs = []
    for i in range(3):
        holes = [{"name": n, "success": not (i == 1 and n == "h2"), "search_s": 1.0 + i + 0.1 * k,
                  "error_mm": 2.0 + k, "plane_error_mm": 1.5 + k, "failure_reason": None if i != 1 else "jammed"}
                 for k, n in enumerate(("h1", "h2"))]
        recs.append({"trial": i, "seed": i, "status": "ok", "failure_reason": None, "holes": holes,
                     "draws": {"light": "dim", "offset_mm": [1.5, -2.0], "hand_eye": {"source": "assumed", "error_mm": 1.0}},
                     "timings_s": {"total": 10.0 + i}, "resources": {"wall_s": 12.0, "peak_rss_mb": 400.0}})
    return recs


def test_campaign_report_reads_without_the_papers_in_chromium(tmp_path):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_campaign import _render

    from peghole.campaign.config import CampaignConfig
    from peghole.campaign.report import table2, write_report

    header, rows = table2(_records())
    assert "hand_eye source" in header and "hand_eye error_mm" in header
    assert rows[0][header.index("hand_eye source")] == "assumed" and rows[0][header.index("hand_eye error_mm")] == "1"
    assert rows[0][header.index("offset_mm")] == "1.5 -2"
    report = write_report(tmp_path / "c", CampaignConfig(kind="probe", trials=3), _records())
    text = report.read_text()
    headings = re.findall(r"<h[12][^>]*>(.*?)</h[12]>", text)
    assert headings and not any(re.search(r"Table \d|Fig\. ?\d", h) for h in headings), headings
    assert "{'" not in text and "{&#x27;" not in text  # no dict reprs anywhere
    assert 'id="reference"' in text  # the one reference to the seed paper, in small print
    dom = _render(report, tmp_path)
    assert dom.tables["table2"] == 3
    assert "assumed" in dom.cells and not any(c.startswith("{") for c in dom.cells)
    for img in ("fig9_search_duration", "fig11_position_error"):
        w, h = dom.images.get(img, (0, 0))
        assert w > 100 and h > 100, dom.images


def test_campaign_summary_gives_the_arrival_offset_where_the_cell_measures_it(tmp_path):
    from peghole.campaign.config import CampaignConfig
    from peghole.campaign.report import summarize, write_report

    recs = _records()
    assert summarize(recs)["arrival_mm"] is None  # a cell without it (localize, plug): no row
    row = "true tip off the true hole axis at the standoff"
    assert row not in write_report(tmp_path / "a", CampaignConfig(kind="probe", trials=3), recs).read_text()
    for i, r in enumerate(recs):
        for k, h in enumerate(r["holes"]):
            h["arrival_mm"] = 0.5 + i + 0.25 * k  # 0.5 ... 2.75 mm; every hole, failed ones too
    a = summarize(recs)["arrival_mm"]
    assert (a["mean"], a["min"], a["max"]) == pytest.approx((1.625, 0.5, 2.75))
    text = write_report(tmp_path / "b", CampaignConfig(kind="probe", trials=3), recs).read_text()
    assert row in text and "1.62 / 0.50 / 2.75" in text


# --------------------------------------------------------------------------- progress


def test_a_trials_stages_are_kept_in_order_until_it_finishes(tmp_path, monkeypatch):
    """The stage file holds every stage so far (one line each): a watcher that polls misses none."""
    from peghole.campaign import stages

    monkeypatch.delenv(stages.ENV, raising=False)
    assert stages.reporter(3) is None  # no campaign listening: nothing written
    monkeypatch.setenv(stages.ENV, str(tmp_path))
    report = stages.reporter(3)
    for st in ("scan", "p1: search\n(2 s)", "p1: insert"):
        report(st)
    assert stages.history(tmp_path) == {3: ["scan", "p1: search (2 s)", "p1: insert"]}
    assert stages.running(tmp_path) == {3: "p1: insert"}
    stages.finished(tmp_path, 3)
    assert stages.running(tmp_path) == {} and list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_campaign_prints_the_stage_of_running_trials(tmp_path):
    """Piped (no terminal): a plain line per stage of each running trial, beside the finished ones."""
    cfg = tmp_path / "c.yaml"
    cfg.write_text("kind: localize\ntrials: 2\ntrial:\n  scene: {workpiece: plate}\n  camera: {width: 320, height: 240}\n"
                   "  scan: {n_views: 4}\n")
    r = subprocess.run([sys.executable, "-m", "peghole.cli", "campaign", "--config", str(cfg), "--out",
                        str(tmp_path / "c"), "--workers", "2"], capture_output=True, text=True, timeout=900,
                       env=os.environ | {"PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    assert r.returncode == 0, r.stderr[-3000:]
    staged = re.findall(r"trial seed (\d+): (\S.*)", r.stderr)
    assert {s for s, _ in staged} == {"0", "1"}, r.stderr[-3000:]
    # polled, but drained when a trial ends: a fast trial on a loaded machine still shows every stage, in order
    for seed in ("0", "1"):
        seq = [stage for s, stage in staged if s == seed]
        assert seq == ["scan", "preprocess", "reconstruct", "register", "holes"], (seed, seq)
    assert "trial   0 (seed 0)" in r.stdout and "trial   1 (seed 1)" in r.stdout


# --------------------------------------------------------------------------- the web viewer


def _free_ports(n: int) -> list[int]:
    import socket

    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


@pytest.mark.slow
def test_web_viewer_serves_the_run_and_ends_with_view(tmp_path):
    """`peghole view RUN --web` serves rerun's web viewer (its page and its wasm) over HTTP and the
    recording over gRPC on the next port; terminating `peghole view` ends the server too."""
    import socket
    import time
    import urllib.request

    import psutil

    sys.path.insert(0, str(Path(__file__).parent))
    from conftest import time_budget

    rr.init("peghole_web_test", spawn=False)
    rr.save(str(tmp_path / "t.rrd"))
    rr.log("points", rr.Points3D(np.zeros((3, 3))))
    rr.disconnect()
    (port,) = _free_ports(1)
    serve = subprocess.Popen([sys.executable, "-m", "peghole.cli", "view", str(tmp_path / "t.rrd"), "--web",
                              "--port", str(port)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = serve.stdout.readline()
        assert "serving" in line and f"127.0.0.1:{port}" in line, line + serve.stderr.read()
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=time_budget(30.0))
        assert page.status == 200 and "Rerun Viewer" in page.read().decode()
        wasm = urllib.request.urlopen(f"http://127.0.0.1:{port}/re_viewer_bg.wasm", timeout=time_budget(60.0))
        assert wasm.headers["Content-Type"] == "application/wasm" and len(wasm.read()) > 1_000_000
        with socket.create_connection(("127.0.0.1", port + 1), timeout=time_budget(10.0)):
            pass  # the recording's gRPC server listens
    finally:
        serve.terminate()
        serve.wait(timeout=30)
    end = time.monotonic() + time_budget(10.0)
    while (left := [p.pid for p in psutil.process_iter(["cmdline"]) if str(port) in " ".join(p.info["cmdline"] or [])]) \
            and time.monotonic() < end:
        time.sleep(0.2)
    assert not left, f"the web viewer's server outlived `peghole view` (pids {left})"


@pytest.mark.slow
def test_web_viewer_on_a_port_in_use_is_refused(tmp_path):
    """A port another program holds: exit 2 within the start-up wait, naming the ports and the fix."""
    import socket

    rr.init("peghole_port_test", spawn=False)
    rr.save(str(tmp_path / "t.rrd"))
    rr.log("points", rr.Points3D(np.zeros((3, 3))))
    rr.disconnect()
    with socket.socket() as holder:
        holder.bind(("0.0.0.0", 0))
        holder.listen()
        port = holder.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "peghole.cli", "view", str(tmp_path / "t.rrd"), "--web",
                            "--port", str(port)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    assert f"{port}/{port + 1}" in r.stderr and "another --port" in " ".join(r.stderr.split())
