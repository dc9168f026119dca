"""The examples run as a user runs them (a fresh interpreter, the script's own command line), and
every shipped job YAML loads into its cell's config."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from peghole.config import load_config

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize("name,model", [
    ("arm_plate.yaml", "arm"), ("insert_lissajous.yaml", "insert"), ("localize_panel_dim.yaml", "localize"),
    ("campaign_localize_plate.yaml", "campaign")])
def test_job_yamls_load(name, model):
    from peghole.campaign.config import CampaignConfig
    from peghole.cell.registry import load

    cls = CampaignConfig if model == "campaign" else load(model).config
    cfg = load_config(EXAMPLES / "jobs" / name, cls)
    if model == "arm":
        assert cfg.scene.workpiece == "plate" and cfg.workcell.clearance_m == 0.0003
    if model == "insert":
        assert cfg.skill.search.pattern == "lissajous" and cfg.position_error_m == 0.002
    if model == "localize":
        assert cfg.camera_pose.hand_eye.translation_m == 0.002
    if model == "campaign":
        assert cfg.kind == "localize" and cfg.trial["scan"]["n_views"] == 4


def test_every_job_yaml_is_tested():
    tested = {"arm_plate.yaml", "insert_lissajous.yaml", "localize_panel_dim.yaml", "campaign_localize_plate.yaml"}
    assert {p.name for p in (EXAMPLES / "jobs").glob("*.yaml")} == tested


def _run(script: str, *args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_example_one_insertion():
    r = _run("one_insertion.py", "--seed", "0")
    assert r.returncode == 0, r.stdout + r.stderr
    assert '"inserted": true' in r.stdout and "depth" in r.stdout


@pytest.mark.slow
def test_example_localize_a_scan(tmp_path):
    r = _run("localize_a_scan.py", "--out", str(tmp_path))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "found: True" in r.stdout and r.stdout.count("centre") == 3


@pytest.mark.slow
def test_example_campaign_on_ray(tmp_path):
    pytest.importorskip("ray")
    r = _run("campaign_on_ray.py", "--trials", "2", "--out", str(tmp_path / "c"))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 trials: 6/6 holes localized" in r.stdout and (tmp_path / "c" / "report.html").exists()
