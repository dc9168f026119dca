import json

import pytest
from typer.testing import CliRunner

from peghole.cli import app
from peghole.config import LocalizeJob, load_config, write_config


@pytest.mark.slow
def test_localize_cli_writes_json_and_save_folder(tmp_path):
    out = tmp_path / "loc.json"
    r = CliRunner().invoke(app, ["localize", "--workpiece", "plate", "--seed", "1", "--hand-eye-error-mm", "0",
                                 "--hand-eye-error-deg", "0", "--json", str(out), "--save", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert rep["schema"] == "peghole.report/1" and rep["cell"] == "localize" and rep["success"] is True
    assert [h["name"] for h in rep["holes"]] == ["p1", "p2", "p3"]
    for h in rep["holes"]:
        assert h["localized"] and h["error_mm"] < 3.0 and h["axis_error_deg"] < 0.5
        assert len(h["center_m"]) == 3 and abs(sum(a * a for a in h["axis"]) - 1.0) < 1e-5  # 6 digits
    assert set(rep["timings_s"]) >= {"preprocess", "reconstruct", "register", "holes", "total"}
    saved = {p.name for p in (tmp_path / "run").iterdir()}
    assert {"config.yaml", "reconstruction.ply", "result.json", "report.json", "COMPLETE",
            "cad_at_estimated_pose.ply"} <= saved
    # the effective config written next to the result loads back as the same job
    job = load_config(tmp_path / "run" / "config.yaml", LocalizeJob)
    assert job.seed == 1 and job.scene.workpiece == "plate" and job.camera_pose.hand_eye.translation_m == 0.0


def test_localize_cli_bad_workpiece_is_a_clear_error(tmp_path):
    r = CliRunner().invoke(app, ["localize", "--workpiece", str(tmp_path / "missing.yaml")])
    assert r.exit_code == 2
    assert "missing.yaml" in r.output


def test_config_roundtrip_and_unknown_key(tmp_path):
    job = LocalizeJob()
    job.perception.reconstruct.anchor = "fit"
    p = write_config(job, tmp_path / "c.yaml")
    assert load_config(p, LocalizeJob) == job
    (tmp_path / "bad.yaml").write_text("scene:\n  max_ofset_m: 0.1\n")
    import pytest

    from peghole.errors import ConfigError

    with pytest.raises(ConfigError, match="max_ofset_m"):
        load_config(tmp_path / "bad.yaml", LocalizeJob)


@pytest.mark.slow
def test_run_arm_cycle_writes_the_run_folder(tmp_path):
    """`peghole run` on a reduced plate cycle: the table, the timeline and the run folder."""
    cfg = tmp_path / "cycle.yaml"
    cfg.write_text("scene: {workpiece: plate}\nscan: {n_views: 4}\ncamera: {width: 320, height: 240}\n"
                   "perception: {localize: {ransac_iterations: 20000}}\n")
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["run", "--config", str(cfg), "--out", str(out), "--seed", "1"])
    assert r.exit_code == 0, r.output
    assert "inserted" in r.output and "timeline" in r.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["inserted"] == m["holes_total"] == 3
    assert {"name", "inserted", "error_mm", "axis_error_deg", "search_s", "failure_reason"} <= set(m["holes"][0])
    assert m["timings_s"]["robot"]["scan"] > 0 and "perception" in m["timings_s"]["compute"]
    assert (out / "config.yaml").is_file() and (out / "timeline.png").is_file()


def test_run_arm_rejects_a_bad_config_naming_the_field(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("motion: {speed_factr: 0.5}\n")
    r = CliRunner().invoke(app, ["run", "--config", str(cfg)])
    assert r.exit_code == 2 and "speed_factr" in r.output


def test_help_lists_every_command_without_heavy_imports():
    import subprocess
    import sys

    code = ("import sys, peghole.cli; heavy = [m for m in ('open3d', 'mujoco', 'pinocchio', 'cv2', 'trimesh', 'torch') "
            "if m in sys.modules]; print(heavy)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "[]"
    out = CliRunner().invoke(app, ["--help"]).output
    for cmd in ("localize", "run", "campaign", "calibrate", "cad"):
        assert cmd in out


def test_run_on_a_real_robot_checks_its_inputs_before_connecting(tmp_path):
    """`peghole run --robot franka://HOST` needs a camera and a hand-eye calibration file; each
    missing piece is named before anything connects."""
    r = CliRunner().invoke(app, ["run", "--robot", "franka://127.0.0.1"])
    assert r.exit_code == 2 and "--camera" in r.output
    r = CliRunner().invoke(app, ["run", "--robot", "franka://127.0.0.1", "--camera", "realsense"])
    assert r.exit_code == 2 and "--calibration" in " ".join(r.output.split())
    r = CliRunner().invoke(app, ["run", "--robot", "franka://127.0.0.1", "--camera", "realsense",
                                 "--calibration", str(tmp_path / "none.yaml")])
    out = " ".join(r.output.split())
    assert r.exit_code == 2 and "none.yaml not found" in out
    r = CliRunner().invoke(app, ["run", "--camera", "realsense"])
    assert r.exit_code == 2 and "real cell" in " ".join(r.output.split())


@pytest.mark.slow
def test_localize_anywhere_beside_other_objects(tmp_path):
    """`--placement anywhere --distractors 3`: any yaw, no pose prior, three boxes/cylinders on the
    table; the JSON says the pose was found, not ambiguous, with its margin."""
    out = tmp_path / "any.json"
    r = CliRunner().invoke(app, ["localize", "--workpiece", "plate", "--placement", "anywhere", "--max-offset-mm", "250",
                                 "--distractors", "3", "--seed", "1", "--json", str(out), "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert rep["pose"]["pose_found"] and not rep["pose"]["ambiguous"] and rep["pose"]["margin"] > 0.05
    assert all(h["localized"] and h["error_mm"] < 3.0 for h in rep["holes"])
