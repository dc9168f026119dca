"""The whole gantry cell on the ray-cast path (what CI runs): calibration, vision, insertion."""

import json

import numpy as np
import pytest

from peghole.cell.gantry_config import GantryCellConfig
from peghole.cell.gantry_job import run_gantry


@pytest.fixture(scope="module")
def report():
    return run_gantry(GantryCellConfig(seed=2))


@pytest.mark.slow
def test_calibration_of_both_cameras(report):
    cal = report["calibration"]
    for cam in ("top", "side"):
        assert cal[cam]["rms_px"] < 0.2
        assert cal[cam]["plane_error_mm_max"] < 0.2
    assert abs(cal["top"]["dist"][0] - (-0.12)) < 0.02  # k1 of the true lens


@pytest.mark.slow
def test_cell_finds_everything_and_inserts_every_peg(report):
    objs = report["objects"]
    assert len(objs) == 8 and all(o["found"] for o in objs)
    assert max(o["position_error_mm"] for o in objs) < 0.2  # the targets
    assert max(o["px_error"] for o in objs) < 0.3
    assert max(o["angle_error_deg"] for o in objs if o["angle_defined"]) < 0.3
    assert all(abs(o["height_mm"] - 35.0) < 2.0 for o in objs if o["name"].startswith("peg"))
    assert all(p["inserted"] for p in report["pegs"])
    assert sum(report["pulse_totals"].values()) > 0


@pytest.mark.slow
def test_missing_object_reports_not_found_not_a_wrong_match():
    rep = run_gantry(GantryCellConfig(seed=2, missing=("peg_hex",)))
    row = next(o for o in rep["objects"] if o["name"] == "peg_hex")
    assert row["found"] is False and row["best_score"] < 0.6 and row["inserted"] is False
    peg = next(p for p in rep["pegs"] if p["shape"] == "hex")
    assert "not found" in peg["error"] and "best score" in peg["error"]
    assert next(p for p in rep["pegs"] if p["shape"] == "square")["inserted"]


@pytest.mark.slow
def test_command_writes_json_and_the_run_folder(tmp_path):
    from typer.testing import CliRunner

    from peghole.cli import app

    path = tmp_path / "g.json"
    r = CliRunner().invoke(app, ["run", "--cell", "gantry", "--seed", "2", "--json", str(path), "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    rep = json.loads(path.read_text())
    assert rep["schema"] == "peghole.report/1" and rep["cell"] == "gantry"
    assert [h["name"] for h in rep["holes"]] == ["peg_round", "peg_square", "peg_hex", "peg_keyed"]
    assert all(h["inserted"] and h["error_mm"] < 0.2 for h in rep["holes"])
    row = rep["detail"]["objects"][0]
    assert {"name", "position_error_mm", "angle_error_deg", "inserted"} <= set(row)
    assert "pulses sent" in r.output
    assert {"config.yaml", "report.json"} <= {f.name for f in (tmp_path / "run").iterdir()}


def test_an_option_the_gantry_cell_does_not_have_is_refused():
    from typer.testing import CliRunner

    from peghole.cli import app

    r = CliRunner().invoke(app, ["run", "--cell", "gantry", "--views", "4"])
    assert r.exit_code == 2 and "--views is not an option of the gantry cell" in r.output


@pytest.mark.slow
@pytest.mark.parametrize("seed, name", [(4, "peg_keyed"), (1, "hole_hex")])
def test_render_refinement_corrects_the_keyed_and_hex_parts(seed, name):
    """NCC alone (the template learned on the optical axis, no walls) errs by 0.46° on these
    parts; the views rendered at their poses bring them, and every part, under 0.1° / 0.3°."""
    err = {}
    for refine in ("none", "render"):
        rep = run_gantry(GantryCellConfig(seed=seed, refine=refine))
        err[refine] = {o["name"]: o["angle_error_deg"] for o in rep["objects"] if o["angle_defined"]}
    assert err["none"][name] > 0.4
    assert err["render"][name] < 0.1
    assert max(err["render"].values()) < 0.3


@pytest.mark.slow
def test_the_cell_on_mujocos_renderer():
    """Where EGL is present, the whole cell on MuJoCo's OpenGL images (templates learned from
    them too): every peg inserted, the issue's targets met."""
    from peghole.sensors.mujoco_gray import gl_unavailable

    reason = gl_unavailable()
    if reason is not None:
        pytest.skip(reason)
    rep = run_gantry(GantryCellConfig(seed=2, renderer="mujoco"))
    objs = rep["objects"]
    assert all(o["found"] for o in objs) and all(p["inserted"] for p in rep["pegs"])
    assert max(o["position_error_mm"] for o in objs) < 0.2 and max(o["px_error"] for o in objs) < 0.3
    assert max(o["angle_error_deg"] for o in objs if o["angle_defined"]) < 0.3


@pytest.mark.slow
def test_a_peg_hidden_in_the_side_view_keeps_its_model_height():
    """Seed 29: the round peg stands behind another peg as the side camera sees it; the silhouette's
    top edge would read 36.6 mm and move the peg 0.37 mm through the top camera's ray."""
    from peghole.cell.gantry_calibrate import calibrated_cell
    from peghole.cell.gantry_vision import hidden_in_side

    rep = run_gantry(GantryCellConfig(seed=29))
    peg = next(o for o in rep["objects"] if o["name"] == "peg_round")
    assert peg["height_from"] == "model" and peg["position_error_mm"] < 0.1
    assert any(o["height_from"] == "side camera" for o in rep["objects"] if o["name"].startswith("peg"))
    cfg = GantryCellConfig()
    _, side, _ = calibrated_cell(cfg.model_dump_json())
    near, far = np.array([0.20, 0.10]), np.array([0.205, 0.22])  # the side camera looks along +y
    assert hidden_in_side(side, far, [near], cfg.scene)
    assert not hidden_in_side(side, near, [far], cfg.scene)
    assert not hidden_in_side(side, far, [near + [0.08, 0.0]], cfg.scene)  # beside it, not in front
