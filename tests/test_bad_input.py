"""Bad input, as a careless user gives it: every case must exit 2 (or 1 where a check fails)
with one message that names the problem, and leave every file that was on disk as it was.

Each case runs in its own folder holding an earlier run (``runs/old``: a complete run folder) and
a few input files; the folder's files and their contents are compared before and after."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from peghole.cli import app

OK_YAML = "seed: 0\n"


def _files(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
        elif p.is_dir():
            out[str(p.relative_to(root)) + "/"] = "dir"
    return out


@pytest.fixture
def place(tmp_path, monkeypatch):
    """A working folder with an earlier run, a file, a folder and some input files."""
    monkeypatch.chdir(tmp_path)
    old = tmp_path / "runs" / "old"
    old.mkdir(parents=True)
    (old / "metrics.json").write_text('{"inserted": 3}\n')
    (old / "COMPLETE").write_text("{}\n")
    (tmp_path / "a_file.txt").write_text("not a folder\n")
    (tmp_path / "a_dir").mkdir()
    (tmp_path / "bad.yaml").write_text("a: [1, 2\n")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    (tmp_path / "empty.ply").write_text("")
    (tmp_path / "notes.txt").write_text("hello\n")
    (tmp_path / "views").mkdir()
    _part_yamls(tmp_path / "parts")
    return tmp_path


def _part_yamls(folder: Path) -> None:
    """The plate as a user's part YAML, and copies with one careless annotation each."""
    import yaml

    from peghole.cad import load_workpiece
    from peghole.cad.loader import save_yaml

    folder.mkdir()
    good = yaml.safe_load(save_yaml(load_workpiece("plate"), folder / "plate.yaml", units="mm").read_text())

    def variant(name: str, **p2) -> None:
        doc = yaml.safe_load(yaml.safe_dump(good))
        doc["holes"][1].update(p2)
        (folder / f"{name}.yaml").write_text(yaml.safe_dump(doc))

    variant("axis_into_material", axis=[0.0, 0.0, -1.0])
    variant("diameter_500", diameter=500.0)
    variant("diameter_wrong", diameter=14.0)
    variant("diameter_inf", diameter=float("inf"))
    variant("depth_negative", depth=-1.0)
    variant("axis_not_unit", axis=[0.0, 0.0, 2.0])
    variant("square_not_square", shape="square", size=[10.0, 8.0])
    variant("round_with_size", size=[10.0, 10.0])
    variant("centre_off", center=[10.0, 30.0, 40.0])
    (folder / "resting_lid.yaml").write_text(yaml.safe_dump(good | {"resting_face": "lid"}))
    (folder / "resting_both.yaml").write_text(yaml.safe_dump(good | {"resting_face": "top", "rest_normal": [0, 0, 1]}))


def _cfg(place: Path, name: str, text: str) -> str:
    p = place / "cfg" / name
    p.parent.mkdir(exist_ok=True)
    p.write_text(text)
    return str(p)


# (id, args (may use {d} for the working folder), exit code, words the message must hold)
CASES: list[tuple[str, list[str], int, list[str]]] = [
    # --- peghole run: cells and their options
    ("unknown-cell", ["run", "--cell", "nope"], 2, ["unknown cell 'nope'", "arm"]),
    ("gantry-views", ["run", "--cell", "gantry", "--views", "4"], 2, ["--views is not an option of the gantry cell"]),
    ("gantry-registration", ["run", "--cell", "gantry", "--registration", "seed"], 2,
     ["--registration is not an option of the gantry cell"]),
    ("registration-theirs", ["localize", "--registration", "theirs"], 2, ["'theirs' is not one of"]),
    ("registration-recorded", ["localize", "--cloud", "empty.ply", "--registration", "seed"], 2,
     ["--registration is an option of the simulated scan"]),
    ("gantry-workpiece", ["run", "--cell", "gantry", "--workpiece", "plate"], 2, ["--workpiece is not an option"]),
    ("gantry-light", ["run", "--cell", "gantry", "--light", "dim"], 2, ["--light is not an option"]),
    ("gantry-clearance", ["run", "--cell", "gantry", "--clearance-mm", "0.2"], 2, ["--clearance-mm is not an option"]),
    ("gantry-hand-eye", ["run", "--cell", "gantry", "--hand-eye", "calibrate"], 2, ["--hand-eye is not an option"]),
    ("gantry-segmenter", ["run", "--cell", "gantry", "--segmenter", "unet"], 2, ["--segmenter is not an option"]),
    ("plug-robot", ["run", "--cell", "plug", "--robot", "franka://10.0.0.2"], 2, ["--robot is not an option of the plug"]),
    ("plug-camera", ["run", "--cell", "plug", "--camera", "realsense"], 2, ["--camera is not an option of the plug"]),
    ("plug-video", ["run", "--cell", "plug", "--video", "{d}/run.mp4"], 2, ["--video is not an option of the plug"]),
    ("plug-views", ["run", "--cell", "plug", "--views", "3"], 2, ["--views is not an option of the plug"]),
    ("plug-workpiece", ["run", "--cell", "plug", "--workpiece", "panel"], 2, ["--workpiece is not an option"]),
    ("plug-renderer", ["run", "--cell", "plug", "--renderer", "mujoco"], 2, ["--renderer is not an option"]),
    ("localize-hand-eye", ["run", "--cell", "localize", "--hand-eye", "file"], 2, ["--hand-eye is not an option"]),
    ("localize-pattern", ["run", "--cell", "localize", "--pattern", "spiral"], 2, ["--pattern is not an option"]),
    ("localize-robot", ["run", "--cell", "localize", "--robot", "franka://x"], 2, ["--robot is not an option"]),
    ("insert-renderer", ["run", "--cell", "insert", "--renderer", "mujoco"], 2, ["--renderer is not an option"]),
    ("insert-views", ["run", "--cell", "insert", "--views", "8"], 2, ["--views is not an option of the insert"]),
    ("insert-light", ["run", "--cell", "insert", "--light", "dim"], 2, ["--light is not an option"]),
    ("arm-segmenter", ["run", "--segmenter", "unet"], 2, ["--segmenter is not an option of the arm"]),
    ("arm-renderer", ["run", "--renderer", "raycast"], 2, ["--renderer is not an option of the arm"]),
    ("arm-hole", ["run", "--hole", "h1"], 2, ["--hole is not an option of the arm"]),
    ("arm-anywhere-too-far", ["run", "--placement", "anywhere", "--set", "scene.max_offset_m=0.25"], 2,
     ["scene.max_offset_m", "0.25", "at most 0.15"]),
    ("arm-config-distractors", ["run", "--config", "CFG:arm_distractors.yaml"], 2,
     ["scene.distractors", "placement: anywhere"]),
    ("arm-config-faces", ["run", "--config", "CFG:arm_faces.yaml"], 2, ["scene.faces", "not run by the arm cell"]),
    ("arm-position-error", ["run", "--position-error-mm", "2"], 2, ["--position-error-mm is not an option"]),
    ("arm-pattern", ["run", "--pattern", "spiral"], 2, ["--pattern is not an option of the arm"]),
    ("run-seed-negative", ["run", "--seed", "-1"], 2, ["--seed"]),
    ("run-seed-text", ["run", "--seed", "abc"], 2, ["--seed"]),
    ("arm-views-0", ["run", "--views", "0"], 2, ["scan.n_views"]),
    ("arm-views-1000", ["run", "--views", "1000"], 2, ["scan.n_views"]),
    ("arm-clearance-negative", ["run", "--clearance-mm", "-1"], 2, ["workcell.clearance_m"]),
    ("arm-clearance-huge", ["run", "--clearance-mm", "10"], 2, ["clearance_m"]),
    ("arm-hand-eye-mode", ["run", "--hand-eye", "guess"], 2, ["hand_eye.mode"]),
    ("arm-light-enum", ["run", "--light", "dark"], 2, ["--light"]),
    ("insert-pattern-enum", ["run", "--cell", "insert", "--pattern", "zigzag"], 2, ["--pattern"]),
    ("gantry-renderer-value", ["run", "--cell", "gantry", "--renderer", "vulkan"], 2, ["renderer"]),
    ("plug-segmenter-value", ["run", "--cell", "plug", "--segmenter", "resnet"], 2, ["segmenter"]),
    ("insert-position-error-big", ["run", "--cell", "insert", "--position-error-mm", "50"], 2, ["position_error_m"]),
    ("insert-position-error-neg", ["run", "--cell", "insert", "--position-error-mm", "-1"], 2, ["position_error_m"]),
    ("insert-axis-error-big", ["run", "--cell", "insert", "--axis-error-deg", "30"], 2, ["axis_error_deg"]),
    ("insert-unknown-hole", ["run", "--cell", "insert", "--hole", "zz"], 2, ["zz"]),
    # the stated uncertainty needs a search longer than the maximum: refused before any motion, with the numbers
    ("insert-sigma-too-big", ["run", "--cell", "insert", "--set", "position_sigma_m=0.009"], 2,
     ["stated uncertainty 9.0 mm needs a", "s search", "max 90 s", "skill.search.max_search_s"]),
    ("insert-sigma-negative", ["run", "--cell", "insert", "--set", "position_sigma_m=-0.001"], 2, ["position_sigma_m"]),
    ("insert-unknown-workpiece", ["run", "--cell", "insert", "--workpiece", "{d}/missing.yaml"], 2, ["missing.yaml"]),
    # --- configs
    ("config-missing", ["run", "--config", "{d}/missing.yaml"], 2, ["missing.yaml", "not found"]),
    ("config-not-yaml", ["run", "--config", "{d}/bad.yaml"], 2, ["bad.yaml", "not valid YAML"]),
    ("config-a-list", ["run", "--config", "{d}/list.yaml"], 2, ["expected a mapping"]),
    ("config-a-folder", ["run", "--config", "{d}/a_dir"], 2, ["a_dir"]),
    ("set-unknown-field", ["run", "--set", "nope=1"], 2, ["no config field 'nope'"]),
    ("set-unknown-section", ["run", "--set", "skill.nope.x=1"], 2, ["no config section 'nope'"]),
    ("set-no-equals", ["run", "--set", "skill"], 2, ["FIELD=VALUE"]),
    ("set-bad-value", ["run", "--set", "workcell.clearance_m=abc"], 2, ["workcell.clearance_m"]),
    ("set-bad-nested", ["run", "--cell", "insert", "--set", "skill.search.pattern=zigzag"], 2, ["skill.search.pattern"]),
    ("set-gantry-frozen-field", ["run", "--cell", "gantry", "--set", "calib_views=2"], 2, ["calib_views"]),
    # --- output paths
    ("out-is-a-file", ["run", "--cell", "insert", "--out", "{d}/a_file.txt"], 2, ["a file is in the way"]),
    ("out-under-a-file", ["run", "--cell", "insert", "--out", "{d}/a_file.txt/run"], 2, ["is a file, not a folder"]),
    ("out-holds-a-run", ["run", "--cell", "insert", "--out", "{d}/runs/old"], 2, ["already holds a complete run", "--force"]),
    ("json-is-a-folder", ["run", "--cell", "insert", "--json", "{d}/a_dir"], 2, ["is a folder"]),
    ("json-under-a-file", ["run", "--cell", "insert", "--json", "{d}/a_file.txt/r.json"], 2, ["is a file, not a folder"]),
    ("insert-json-folder", ["insert", "--json", "{d}/a_dir"], 2, ["is a folder"]),
    ("localize-json-folder", ["localize", "--json", "{d}/a_dir"], 2, ["is a folder"]),
    ("localize-out-file", ["localize", "--out", "{d}/a_file.txt"], 2, ["a file is in the way"]),
    ("localize-save-holds-run", ["localize", "--save", "{d}/runs/old"], 2, ["already holds"]),
    # --- real hardware options on the arm cell
    ("robot-without-camera", ["run", "--robot", "franka://10.0.0.2"], 2, ["needs --camera"]),
    ("robot-without-calibration", ["run", "--robot", "franka://10.0.0.2", "--camera", "realsense"], 2,
     ["calibration file"]),
    ("camera-on-the-sim", ["run", "--camera", "realsense"], 2, ["--camera is for a real cell"]),
    ("robot-calibration-missing", ["run", "--robot", "franka://10.0.0.2", "--camera", "realsense", "--calibration",
                                   "{d}/missing.yaml"], 2, ["missing.yaml"]),
    ("video-not-mp4", ["run", "--cell", "insert", "--video", "{d}/run.avi"], 2, ["--video", ".mp4"]),
    ("video-no-folder", ["run", "--cell", "insert", "--video", "{d}/nowhere/run.mp4"], 2, ["--video", "does not exist"]),
    ("view-no-recording", ["view", "{d}"], 2, ["no Rerun recording", "--rerun"]),
    ("view-missing-folder", ["view", "{d}/nope"], 2, ["nope", "no such run folder"]),
    # --- a user's part YAML with one careless annotation
    ("part-axis-into-material", ["localize", "--workpiece", "{d}/parts/axis_into_material.yaml"], 2,
     ["hole 'p2'", "points into the material", "[-0.0, -0.0, 1.0]"]),
    ("part-diameter-500", ["localize", "--workpiece", "{d}/parts/diameter_500.yaml"], 2,
     ["hole 'p2'", "larger than the whole part"]),
    ("part-diameter-wrong", ["localize", "--workpiece", "{d}/parts/diameter_wrong.yaml"], 2,
     ["hole 'p2'", "bore there measures 10"]),
    ("part-diameter-inf", ["localize", "--workpiece", "{d}/parts/diameter_inf.yaml"], 2, ["diameter"]),
    ("part-depth-negative", ["localize", "--workpiece", "{d}/parts/depth_negative.yaml"], 2, ["depth"]),
    ("part-axis-not-unit", ["localize", "--workpiece", "{d}/parts/axis_not_unit.yaml"], 2, ["has length 2"]),
    ("part-square-not-square", ["localize", "--workpiece", "{d}/parts/square_not_square.yaml"], 2,
     ["hole 'p2'", "shape square but size 10 x 8 mm", "shape: rect"]),
    ("part-round-with-size", ["localize", "--workpiece", "{d}/parts/round_with_size.yaml"], 2,
     ["hole 'p2'", "size given for a round hole", "shape: square"]),
    ("part-centre-off", ["localize", "--workpiece", "{d}/parts/centre_off.yaml"], 2, ["from the mesh surface"]),
    ("part-resting-face-unknown", ["localize", "--workpiece", "{d}/parts/resting_lid.yaml"], 2,
     ["'lid' is not a face", "stable pose index"]),
    ("part-resting-face-and-normal", ["localize", "--workpiece", "{d}/parts/resting_both.yaml"], 2,
     ["resting_face or rest_normal, not both"]),
    ("localize-faces-without-anywhere", ["localize", "--config", "CFG:faces_nominal.yaml"], 2,
     ["faces: any_stable", "placement: anywhere"]),
    ("localize-scene-face-impossible", ["run", "--cell", "localize", "--set", "scene.resting_face=+q"], 2,
     ["'+q' is not a face"]),
    ("part-insert-axis-into-material", ["insert", "--workpiece", "{d}/parts/axis_into_material.yaml"], 2,
     ["points into the material"]),
    ("part-arm-diameter-500", ["run", "--workpiece", "{d}/parts/diameter_500.yaml"], 2, ["larger than the whole part"]),
    # --- peghole insert
    ("insert-neg-error", ["insert", "--position-error-mm", "-1"], 2, ["position_error_m"]),
    ("insert-zero-clearance", ["insert", "--clearance-mm", "0"], 2, ["clearance_m"]),
    ("insert-seed-negative", ["insert", "--seed", "-3"], 2, ["--seed"]),
    ("insert-missing-part", ["insert", "--workpiece", "{d}/nope.yaml"], 2, ["nope.yaml"]),
    ("insert-unknown-hole-cmd", ["insert", "--hole", "zz"], 2, ["zz"]),
    ("insert-config-missing", ["insert", "--config", "{d}/missing.yaml"], 2, ["missing.yaml"]),
    ("insert-config-unknown-key", ["insert", "--config", "CFG:insert_unknown.yaml"], 2, ["colour", "Extra inputs"]),
    ("insert-config-old-key", ["insert", "--config", "CFG:insert_old.yaml"], 2, ["clearance_mm", "Extra inputs"]),
    # --- peghole localize (simulated)
    ("localize-views-0", ["localize", "--views", "0"], 2, ["scan.n_views"]),
    ("localize-views-1000", ["localize", "--views", "1000"], 2, ["scan.n_views"]),
    ("localize-views-negative", ["localize", "--views", "-3"], 2, ["scan.n_views"]),
    ("localize-fabrication-negative", ["localize", "--fabrication-mm", "-1"], 2, ["scene.fabrication_m"]),
    ("localize-fabrication-huge", ["localize", "--fabrication-mm", "50"], 2, ["scene.fabrication_m"]),
    ("localize-yaw-720", ["localize", "--max-yaw-deg", "720"], 2, ["scene.max_yaw_deg"]),
    ("localize-offset-negative", ["localize", "--max-offset-mm", "-5"], 2, ["scene.max_offset_m"]),
    ("localize-seed-negative", ["localize", "--seed", "-1"], 2, ["seed"]),
    ("localize-hand-eye-negative", ["localize", "--hand-eye-error-mm", "-1"], 2, ["camera_pose.hand_eye"]),
    ("localize-hand-eye-huge", ["localize", "--hand-eye-error-deg", "90"], 2, ["camera_pose.hand_eye.rotation_deg"]),
    ("localize-missing-part", ["localize", "--workpiece", "{d}/missing.yaml"], 2, ["missing.yaml"]),
    ("localize-config-missing", ["localize", "--config", "{d}/missing.yaml"], 2, ["missing.yaml"]),
    ("localize-config-old-key", ["localize", "--config", "CFG:localize_old.yaml"], 2, ["shared_error_m"]),
    ("localize-config-tilt-is-gone", ["localize", "--config", "CFG:localize_tilt.yaml"], 2, ["max_tilt_deg"]),
    ("localize-light-enum", ["localize", "--light", "dark"], 2, ["--light"]),
    ("localize-placement-value", ["localize", "--placement", "everywhere"], 2, ["scene.placement"]),
    ("localize-distractors-many", ["localize", "--distractors", "20"], 2, ["scene.distractors"]),
    ("gantry-placement", ["run", "--cell", "gantry", "--placement", "anywhere"], 2, ["--placement is not an option"]),
    # --- peghole localize on recorded data
    ("cloud-missing", ["localize", "--cloud", "{d}/missing.ply", "--workpiece", "plate"], 2, ["missing.ply"]),
    ("cloud-empty", ["localize", "--cloud", "{d}/empty.ply", "--workpiece", "plate"], 2, ["empty.ply"]),
    ("cloud-not-a-cloud", ["localize", "--cloud", "{d}/notes.txt", "--workpiece", "plate"], 2, ["notes.txt"]),
    ("views-without-poses", ["localize", "--views", "{d}/views", "--workpiece", "plate"], 2, ["poses.yaml"]),
    ("views-missing-folder", ["localize", "--views", "{d}/nope", "--workpiece", "plate"], 2, ["nope"]),
    # --- campaigns
    ("campaign-resume-nothing", ["campaign", "--resume", "--out", "{d}/nothing"], 2, ["holds no campaign"]),
    ("campaign-unknown-kind", ["campaign", "--kind", "nope", "--out", "{d}/c"], 2, ["unknown trial kind 'nope'"]),
    ("campaign-kind-cycle", ["campaign", "--kind", "cycle", "--out", "{d}/c"], 2, ["kind: arm"]),
    ("campaign-zero-trials", ["campaign", "--trials", "0", "--out", "{d}/c"], 2, ["trials"]),
    ("campaign-config-missing", ["campaign", "--config", "{d}/missing.yaml", "--out", "{d}/c"], 2, ["missing.yaml"]),
    ("campaign-trial-seed", ["campaign", "--config", "CFG:campaign_seed.yaml", "--out", "{d}/c"], 2, ["trial.seed"]),
    ("campaign-trial-unknown", ["campaign", "--config", "CFG:campaign_unknown.yaml", "--out", "{d}/c"], 2,
     ["colour"]),
    ("campaign-seed-negative", ["campaign", "--seed", "-1", "--out", "{d}/c"], 2, ["seed"]),
    # --- cad
    ("cad-inspect-missing", ["cad", "inspect", "{d}/missing.step"], 2, ["missing.step"]),
    ("cad-inspect-not-step", ["cad", "inspect", "{d}/notes.txt"], 2, ["notes.txt"]),
    ("cad-inspect-json-folder", ["cad", "inspect", "{d}/missing.step", "--json", "{d}/a_dir"], 2, ["is a folder"]),
    # --- doctor: a failed check is exit 1
    ("doctor-calibration-missing", ["doctor", "--calibration", "{d}/missing.yaml"], 1, ["missing.yaml"]),
]

CONFIGS = {
    "insert_unknown.yaml": "colour: red\n",
    "arm_distractors.yaml": "scene: {distractors: 2}\n",
    "arm_faces.yaml": "scene: {placement: anywhere, faces: any_stable}\n",
    "faces_nominal.yaml": "scene: {faces: any_stable}\n",
    "insert_old.yaml": "clearance_mm: 0.5\n",
    "localize_old.yaml": "scene: {shared_error_m: 0.001}\n",
    "localize_tilt.yaml": "scene: {max_tilt_deg: 10}\n",
    "campaign_seed.yaml": "kind: probe\ntrial: {seed: 3}\n",
    "campaign_unknown.yaml": "kind: probe\ntrial: {colour: red}\n",
}


def _args(args: list[str], place: Path) -> list[str]:
    out = []
    for a in args:
        if a.startswith("CFG:"):
            name = a[4:]
            a = _cfg(place, name, CONFIGS[name])
        out.append(a.replace("{d}", str(place)))
    return out


def test_there_are_at_least_a_hundred_cases():
    assert len(CASES) >= 100, len(CASES)
    assert len({c[0] for c in CASES}) == len(CASES)


SLOW_CASES = {"doctor-calibration-missing"}  # doctor imports every checked library (Ray, torch): ~5 s


@pytest.mark.parametrize("name,args,code,words",
                         [pytest.param(*c, marks=pytest.mark.slow) if c[0] in SLOW_CASES else c for c in CASES],
                         ids=[c[0] for c in CASES])
def test_bad_input_is_one_clear_line_and_changes_nothing(place, name, args, code, words):
    args = _args(args, place)
    before = _files(place)
    r = CliRunner().invoke(app, args)
    out = r.output
    assert r.exit_code == code, f"exit {r.exit_code}, expected {code}:\n{out}"
    assert "Traceback" not in out and not isinstance(r.exception, (AssertionError, TypeError, KeyError)), out
    text = " ".join(out.split())  # rich folds long lines
    for w in words:
        assert w in text, f"{w!r} not in:\n{out}"
    after = _files(place)
    after = {k: v for k, v in after.items() if not k.startswith("cfg")}
    before = {k: v for k, v in before.items() if not k.startswith("cfg")}
    assert after == before, f"files changed: {set(after.items()) ^ set(before.items())}"


# ------------------------------------------------------------------ the run folder itself


def test_run_folder_is_whole_or_absent(tmp_path):
    from peghole.cell.run_folder import MARKER, RunFolder

    out = tmp_path / "run"
    with RunFolder(out) as staging:
        (staging / "a.txt").write_text("1")
    assert (out / "a.txt").read_text() == "1" and (out / MARKER).exists()
    # a second run without force is refused; with force it replaces the folder whole
    with pytest.raises(Exception, match="already holds a complete run"):
        RunFolder(out).claim()
    with RunFolder(out, force=True) as staging:
        (staging / "b.txt").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "b.txt"]  # no old file beside the new
    # a run that fails while writing leaves the earlier run untouched and no staging behind
    with pytest.raises(RuntimeError):
        with RunFolder(out, force=True) as staging:
            (staging / "c.txt").write_text("3")
            raise RuntimeError("killed")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "b.txt"]
    assert not list(tmp_path.glob(".run.*"))


def test_run_folder_lock_refuses_a_live_owner_and_takes_a_dead_ones(tmp_path):
    import subprocess
    import sys

    from peghole.cell.run_folder import RunFolder

    out = tmp_path / "run"
    lock = tmp_path / ".run.lock"
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock.write_text(str(sleeper.pid))
        with pytest.raises(Exception, match=f"being written by another run \\(pid {sleeper.pid}\\)"):
            RunFolder(out).claim()
    finally:
        sleeper.kill()
        sleeper.wait()
    # the owner is dead now: its lock is stale and taken over
    with RunFolder(out) as staging:
        (staging / "x").write_text("x")
    assert (out / "x").exists() and not lock.exists()


def _cli(*args: str, **kw):
    import subprocess
    import sys

    # Ctrl-C as a terminal delivers it: a shell without job control starts background jobs with
    # SIGINT ignored, and Python then never raises KeyboardInterrupt (CI launched that way lost it)
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
            "from peghole.cli import app; sys.argv = ['peghole', *sys.argv[1:]]; app()")
    return subprocess.Popen([sys.executable, "-c", code, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **kw)


QUICK_INSERT = ["insert", "--workpiece", "plate", "--hole", "p2", "--position-error-mm", "1"]


def _wait_for(path_glob, root: Path, proc, timeout_s: float = 600.0):
    import time

    t0 = time.monotonic()
    while not list(root.glob(path_glob)):
        if proc.poll() is not None:
            raise AssertionError(f"the run ended before {path_glob} appeared:\n{proc.stdout.read()}")
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"{path_glob} did not appear")
        time.sleep(0.05)


@pytest.mark.slow
def test_two_runs_into_one_folder_at_once(tmp_path):
    """The second run is refused before it starts; the folder holds the first run alone."""
    out = tmp_path / "run"
    first = _cli(*QUICK_INSERT, "--out", str(out))
    try:
        _wait_for(".run.lock", tmp_path, first)
        second = _cli(*QUICK_INSERT, "--out", str(out), "--seed", "1")
        out2, _ = second.communicate(timeout=300)
        assert second.returncode == 2 and "being written by another run" in " ".join(out2.split())
        first.communicate(timeout=900)
    finally:
        first.kill()
    assert first.returncode in (0, 1)
    assert (out / "COMPLETE").exists() and '"seed": 0' in (out / "COMPLETE").read_text()


@pytest.mark.slow
@pytest.mark.parametrize("how", ["interrupt", "kill"])
def test_a_run_killed_while_working_leaves_nothing_that_looks_complete(tmp_path, how):
    import signal

    import threading

    out = tmp_path / "run"
    proc = _cli(*QUICK_INSERT, "--out", str(out))
    _wait_for(".run.staging-*", tmp_path, proc)
    # the signal goes in once the skill runs (its first phase printed): the work is under way
    lines, working = [], threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if "insert: approach" in line:
                working.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    for _ in range(6000):  # at most 10 min
        if working.wait(0.1):
            break
        assert proc.poll() is None, "the run ended before its skill started:\n" + "".join(lines)
    assert working.is_set(), "".join(lines)
    proc.send_signal(signal.SIGINT if how == "interrupt" else signal.SIGKILL)
    proc.wait(timeout=120)
    reader.join(10)
    assert not out.exists(), "".join(lines)
    if how == "interrupt":  # Ctrl-C cleans up after itself
        assert not list(tmp_path.glob(".run.*"))
    # the next run into the folder is not blocked by the dead run's lock or staging folder
    r = _cli(*QUICK_INSERT, "--out", str(out), "--position-error-mm", "0.5")
    r.communicate(timeout=900)
    assert r.returncode in (0, 1) and (out / "COMPLETE").exists()
    assert not list(tmp_path.glob(".run.staging-*"))


def test_the_default_run_folder_is_claimed_too(place):
    """Without --out a rerun of the same cell and seed would overwrite runs/<cell>-<seed>: refused."""
    (place / "runs" / "insert-0").mkdir()
    (place / "runs" / "insert-0" / "result.json").write_text("{}")
    before = _files(place)
    r = CliRunner().invoke(app, ["insert"])
    assert r.exit_code == 2 and "already holds files" in " ".join(r.output.split())
    assert _files(place) == before
    assert os.path.exists(place / "runs" / "insert-0" / "result.json")


def test_a_choice_of_off_given_through_yaml_is_the_word_not_a_boolean():
    """YAML reads a bare off as False: ``--set scan.close_look=off`` and
    ``--set perception.localize.holes.view_bias=off`` take "off", in a YAML file and on assignment;
    a boolean field stays a boolean and a bool where no option is a word is still refused."""
    import pydantic
    import yaml

    from peghole.config import HoleMeasureConfig, LocalizeJob, ScanPlanConfig, parse_set

    path, value = parse_set("perception.localize.holes.view_bias=off")
    assert value is False
    assert HoleMeasureConfig(view_bias=value).view_bias == "off"
    assert ScanPlanConfig.model_validate(yaml.safe_load("close_look: off")).close_look == "off"
    job = LocalizeJob()
    job.scan.close_look = False
    assert job.scan.close_look == "off"
    assert HoleMeasureConfig(enabled=False).enabled is False
    with pytest.raises(pydantic.ValidationError):
        HoleMeasureConfig(view_bias=True)  # "on" is not an option
