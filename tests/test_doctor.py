"""peghole doctor: libraries against their pins, the robot probe, calibration age and residuals, CLI."""

import json
import os
import socket
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import free_loopback
from peghole import doctor
from peghole.calibration.io import save_calibration
from peghole.cli import app
from peghole.sensors.camera import Intrinsics


def _calibration(path, age_days: float):
    X = np.eye(4)
    X[:3, 3] = [0.05, 0.0, 0.04]
    save_calibration(path, intrinsics=Intrinsics(640, 480, 600.0, 600.0, 319.5, 239.5), dist=np.zeros(5),
                     mount="in-hand", method="daniilidis", X=X, figures={"reprojection_error_mm": 0.42},
                     intrinsics_info={"rms_px": 0.031})
    t = time.time() - age_days * 86400.0
    os.utime(path, (t, t))
    return path


@pytest.mark.slow  # imports every library the doctor checks (Ray, torch, ...): ~10 s at load 5
def test_libraries_are_checked_against_the_pins(monkeypatch):
    checks = {c.name: c for c in doctor.check_libraries()}
    assert checks["numpy"].status == "ok" and "2.4.6 = pinned" in checks["numpy"].detail
    monkeypatch.setattr(doctor, "LIBRARIES", doctor.LIBRARIES + (
        ("no-such-dist-peghole", "no_such_module", False, "x", "pip install it"),
        ("no-such-required-peghole", "no_such_module", True, "x", "pip install it")))
    checks = {c.name: c for c in doctor.check_libraries()}
    assert checks["no-such-dist-peghole"].status == "warn" and "not installed" in checks["no-such-dist-peghole"].detail
    assert checks["no-such-required-peghole"].status == "fail"
    assert doctor.pinned_versions()["franky-control"] == "2.0.0"


@pytest.mark.slow
def test_robot_probe_and_calibration_files(tmp_path):
    host = free_loopback()
    down = doctor.check_robot(host, timeout_s=0.5)
    assert down[0].status == "fail" and "FCI is not enabled" in down[0].detail
    with socket.socket() as srv:  # something that accepts TCP on the FCI port but is no robot
        srv.bind((host, 1337))
        srv.listen(4)
        up = doctor.check_robot(f"franka://{host}", timeout_s=0.5, handshake_timeout_s=3.0)
    assert up[0].name == f"FCI {host}:1337"
    try:
        import franky  # noqa: F401  (the handshake needs libfranka)
    except ImportError:  # without the hw extra the port answers and the protocol goes unchecked: said so
        assert up[0].status == "warn" and "not checked" in up[0].detail
    else:
        assert up[0].status == "fail"
        assert "not a Franka Control" in up[0].detail or "could not connect" in up[0].detail
    fresh = _calibration(tmp_path / "fresh.yaml", 2.0)
    old = _calibration(tmp_path / "old.yaml", 45.0)
    bad = tmp_path / "bad.yaml"
    bad.write_text("not: a calibration\n")
    c_fresh, c_old, c_bad = doctor.check_calibration([fresh, old, bad], max_age_days=30.0)
    assert c_fresh.status == "ok" and "in-hand" in c_fresh.detail and "2.0 days old" in c_fresh.detail
    assert "0.031 px" in c_fresh.detail and "E 0.42 mm" in c_fresh.detail
    assert c_old.status == "warn" and "45.0 days old" in c_old.detail and "recalibrate" in c_old.fix
    assert c_bad.status == "fail" and "not a peghole calibration file" in c_bad.detail


def test_cli_reports_and_fails_on_a_missing_calibration(tmp_path):
    out = tmp_path / "doctor.json"
    res = CliRunner().invoke(app, ["doctor", "--calibration", str(tmp_path / "missing.yaml"), "--json", str(out)])
    assert res.exit_code == 1, res.output
    doc = json.loads(out.read_text())
    groups = {c["group"] for c in doc}
    assert {"library", "usb", "camera", "calibration"} <= groups
    assert [c["status"] for c in doc if c["group"] == "calibration"] == ["fail"]
    res = CliRunner().invoke(app, ["doctor", "--calibration", str(_calibration(tmp_path / "c.yaml", 1.0))])
    assert res.exit_code == 0, res.output
    assert "peghole doctor" in res.output


def test_robot_probe_speaks_the_fci_protocol(sim_host):
    """Against franky-sim (which serves libfranka's protocol) the handshake succeeds."""
    pytest.importorskip("franky")
    checks = doctor.check_robot(f"franka://{sim_host}", timeout_s=2.0, handshake_timeout_s=30.0)
    assert checks[0].status == "ok" and "handshake" in checks[0].detail
