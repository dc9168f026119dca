"""The whole gantry cell on the ray-cast path (what CI runs): calibration, vision, insertion."""

import json

import numpy as np
import pytest

from peghole.cell.gantry_job import GantryCellConfig, gantry_command, run_gantry


@pytest.fixture(scope="module")
def report():
    return run_gantry(GantryCellConfig(seed=2))


def test_calibration_of_both_cameras(report):
    cal = report["calibration"]
    for cam in ("top", "side"):
        assert cal[cam]["rms_px"] < 0.2
        assert cal[cam]["plane_error_mm_max"] < 0.2
    assert abs(cal["top"]["dist"][0] - (-0.12)) < 0.02  # k1 of the true lens


def test_cell_finds_everything_and_inserts_every_peg(report):
    objs = report["objects"]
    assert len(objs) == 8 and all(o["found"] for o in objs)
    assert max(o["position_error_mm"] for o in objs) < 0.3
    assert max(o["px_error"] for o in objs) < 0.6
    assert max(o["angle_error_deg"] for o in objs if o["angle_defined"]) < 0.6
    assert all(abs(o["height_mm"] - 35.0) < 2.0 for o in objs if o["name"].startswith("peg"))
    assert all(p["inserted"] for p in report["pegs"])
    assert sum(report["pulse_totals"].values()) > 0


def test_missing_object_reports_not_found_not_a_wrong_match():
    rep = run_gantry(GantryCellConfig(seed=2, missing=("peg_hex",)))
    row = next(o for o in rep["objects"] if o["name"] == "peg_hex")
    assert row["found"] is False and row["best_score"] < 0.6 and row["inserted"] is False
    peg = next(p for p in rep["pegs"] if p["shape"] == "hex")
    assert "not found" in peg["error"] and "best score" in peg["error"]
    assert next(p for p in rep["pegs"] if p["shape"] == "square")["inserted"]


def test_command_writes_json(tmp_path, capsys):
    path = tmp_path / "g.json"
    gantry_command(seed=2, json_path=path)
    data = json.loads(path.read_text())
    row = data["objects"][0]
    assert {"name", "position_error_mm", "angle_error_deg", "inserted"} <= set(row)
    assert "pulses sent" in capsys.readouterr().out
