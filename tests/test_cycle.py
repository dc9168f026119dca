"""The whole assembly cycle (issue #4): a reduced cycle on `plate` inserts every peg, with the
camera poses from the arm's kinematics and a believed hand-eye transform that is off."""

from __future__ import annotations

import json

import numpy as np
import pytest

from peghole import spatial
from peghole.cell.cycle import believed_hand_eye, run_cycle
from peghole.cell.cycle_arms import grasp_from_rack
from peghole.cell.cycle_config import CycleJob
from peghole.config import PoseError
from peghole.errors import ConfigError
from peghole.robots.fr3 import T_FLANGE_HAND_TCP


def small_job(**kw) -> CycleJob:
    job = CycleJob(scene={"workpiece": "plate"}, seed=kw.pop("seed", 1), **kw)
    job.scan.n_views = 4
    job.camera.width, job.camera.height = 320, 240
    job.perception.localize.ransac_iterations = 20000
    return job


@pytest.fixture(scope="module")
def plate_cycle():
    return run_cycle(small_job())


@pytest.mark.slow
def test_reduced_cycle_on_plate_inserts_every_peg(plate_cycle, tmp_path):
    r = plate_cycle
    m = r.metrics()
    assert m["holes_total"] == len(r.workpiece.holes) >= 2
    for h in m["holes"]:
        assert h["inserted"], h
        assert h["error_mm"] < 4.0  # 4 views of 320x240 and a 1 mm / 0.3° hand-eye error believed
        assert h["depth_mm"] >= 7.0
        assert 0.5 < h["sigma_mm"] < 5.0  # the stated uncertainty: the 1 mm / 0.3° hand-eye's share and the hole's
        # at the standoff the true tip is off the true axis by the estimate's in-plane error and the grasp's
        # offset together (this world's arm has no kinematic error): within their sum, a few tenths for the rest
        assert abs(h["arrival_mm"] - h["plane_error_mm"]) <= h["grasp_offset_mm"] + 0.3, h
    # robot time adds up phase by phase, and the timeline is continuous and ends at home
    tl = r.timeline
    assert tl[0]["phase"] == "scan" and tl[-1]["phase"] == "home"
    assert all(abs(a["t_end_s"] - b["t_start_s"]) < 2e-3 for a, b in zip(tl, tl[1:]))
    assert sum(m["timings_s"]["robot"].values()) == pytest.approx(m["timings_s"]["robot_total"], abs=0.01)
    assert 5.0 < m["timings_s"]["robot_total"] < 60.0
    from rich.console import Console

    from peghole.cell.cycle_report import print_summary, write_run_folder

    console = Console(record=True, width=200)
    print_summary(r, console)
    shown = console.export_text()
    assert "tip off axis (mm)" in shown and all(f"{h['arrival_mm']:.2f}" in shown for h in m["holes"])
    files = write_run_folder(r, tmp_path / "run")
    names = {f.name for f in files}
    assert {"metrics.json", "config.yaml", "reconstruction.ply", "reconstruction_error.png", "timeline.png"} <= names
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["inserted"] == m["holes_total"]
    # the effective config reloads into the same job
    from peghole.config import load_config

    assert load_config(tmp_path / "run" / "config.yaml", CycleJob) == r.job


def test_believed_hand_eye_is_off_by_the_configured_error():
    job = CycleJob()
    job.hand_eye.error = PoseError(translation_m=0.002, rotation_deg=0.5, spread="fixed")
    T_true = np.eye(4)
    T_true[:3, 3] = [0.05, -0.05, 0.03]
    T, info, session = believed_hand_eye(T_true, job.hand_eye, np.random.default_rng(3))
    assert session is None
    assert info["source"] == "assumed"
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) == pytest.approx(0.002 * np.sqrt(1.0), abs=3e-4)
    angle = np.degrees(np.arccos(np.clip((np.trace(T_true[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)))
    assert angle == pytest.approx(0.5, abs=1e-6)


def test_grasp_from_rack_stays_within_the_slot_play():
    job = CycleJob()
    rng = np.random.default_rng(0)
    for _ in range(200):
        T, off, tilt = grasp_from_rack(T_FLANGE_HAND_TCP, 0.03, job.rack, rng)
        assert off <= job.rack.play_m + 0.03 * np.radians(job.rack.max_tilt_deg) + 1e-9
        assert tilt <= job.rack.max_tilt_deg + 1e-9


def test_cycle_config_rejects_unknown_keys_and_bad_values(tmp_path):
    from peghole.config import load_config

    p = tmp_path / "c.yaml"
    p.write_text("rack:\n  play_mm: 1\n")
    with pytest.raises(ConfigError, match="play_mm"):
        load_config(p, CycleJob)
    p.write_text("workcell: {clearance_m: -1}\n")
    with pytest.raises(ConfigError, match="workcell.clearance_m"):
        load_config(p, CycleJob)
    p.write_text("clearance_mm: 0.5\n")  # the old second knob for the clearance is gone
    with pytest.raises(ConfigError, match="clearance_mm: Extra inputs"):
        load_config(p, CycleJob)
    p.write_text("workcell: {friction: 0.5}\n")  # the cycle draws its friction: this key would be ignored
    with pytest.raises(ConfigError, match="workcell.friction"):
        load_config(p, CycleJob)


def test_pose_error_has_one_meaning():
    """believed = true · E; fixed: exactly the sizes; gaussian: the sizes are the RMS."""
    rng = np.random.default_rng(0)
    fixed = PoseError(translation_m=0.001, rotation_deg=0.3, spread="fixed")
    for _ in range(20):
        E = fixed.draw(rng)
        assert np.linalg.norm(E[:3, 3]) == pytest.approx(0.001, abs=1e-12)
        assert np.degrees(spatial.rotation_angle(E[:3, :3])) == pytest.approx(0.3, abs=1e-9)
    gauss = PoseError(translation_m=0.001, rotation_deg=0.3, spread="gaussian")
    Es = [gauss.draw(rng) for _ in range(4000)]
    rms_t = np.sqrt(np.mean([np.sum(E[:3, 3] ** 2) for E in Es]))
    rms_r = np.sqrt(np.mean([np.degrees(spatial.rotation_angle(E[:3, :3])) ** 2 for E in Es]))
    assert rms_t == pytest.approx(0.001, rel=0.05) and rms_r == pytest.approx(0.3, rel=0.05)


@pytest.mark.slow
def test_cycle_calibrates_its_hand_eye_against_a_mount_off_the_drawing():
    """hand_eye.mode = calibrate: the true mount is 3 mm / 0.3° off the nominal one and the
    simulated eye-in-hand calibration (chessboard, leave-one-out filter) recovers it."""
    from peghole.calibration.sim import NOMINAL_T_FLANGE_CAM
    from peghole.cell.cycle import true_hand_eye

    job = CycleJob()
    job.hand_eye.mode = "calibrate"
    rng = np.random.default_rng(4)
    T_true = true_hand_eye(NOMINAL_T_FLANGE_CAM, job.hand_eye, rng)
    assert np.linalg.norm(T_true[:3, 3] - NOMINAL_T_FLANGE_CAM[:3, 3]) == pytest.approx(0.003, abs=1e-9)
    T, info, session = believed_hand_eye(T_true, job.hand_eye, rng)
    assert info["source"] == "calibrate"
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 3e-4
    angle = np.degrees(np.arccos(np.clip((np.trace(T_true[:3, :3].T @ T[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 0.05
    assert info["E_mm"] < 0.2
