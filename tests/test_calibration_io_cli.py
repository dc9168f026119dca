"""Calibration files, the real-data file formats and ``peghole calibrate`` (the typer sub-app)."""

import json

import cv2
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from peghole import spatial
from peghole.calibration import io, load_calibration
from peghole.calibration.cli import calibrate_app
from peghole.errors import CalibrationError
from peghole.sensors.camera import Intrinsics

runner = CliRunner()
K = Intrinsics(640, 480, 615.0, 612.0, 322.5, 236.0)
X = spatial.transform_from_rotvec([0.01, -0.02, -0.78], [0.05, -0.05, 0.03])


def test_calibration_file_round_trip(tmp_path):
    p = io.save_calibration(tmp_path / "c.yaml", intrinsics=K, dist=np.array([-0.1, 0.12, 0, 0, -0.03]),
                            mount="in-hand", method="park", X=X, Y=np.eye(4),
                            figures={"reprojection_error_mm": np.float64(0.05), "removed_samples": ["v1"]})
    cal = load_calibration(p)
    assert np.abs(cal.T_flange_cam - X).max() < 1e-12
    assert cal.intrinsics == K and cal.dist[4] == pytest.approx(-0.03)
    assert cal.figures["reprojection_error_mm"] == pytest.approx(0.05) and cal.method == "park"
    with pytest.raises(CalibrationError, match="eye-to-hand"):
        cal.T_base_cam
    doc = yaml.safe_load(p.read_text())
    assert set(doc["T_flange_cam"]) == {"translation_m", "quaternion_xyzw"}


def test_bad_calibration_files_are_named(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "none.yaml")
    (tmp_path / "x.yaml").write_text("peghole_calibration: 1\nmount: in-hand\nT_flange_cam: {translation_m: [50, 0, 0], "
                                     "quaternion_xyzw: [0, 0, 0, 1]}\n")
    with pytest.raises(CalibrationError, match="metres"):
        load_calibration(tmp_path / "x.yaml")
    (tmp_path / "y.yaml").write_text("peghole_calibration: 1\nmount: in-hand\ncolour: red\n")
    with pytest.raises(CalibrationError, match="unknown keys \\['colour'\\]"):
        load_calibration(tmp_path / "y.yaml")


@pytest.mark.parametrize("suffix", [".yaml", ".csv"])
def test_robot_pose_files_round_trip(tmp_path, suffix):
    rng = np.random.default_rng(0)
    poses = {f"img_{i:02d}.png": spatial.transform_from_rotvec(rng.normal(0, 1, 3), rng.normal(0, 0.3, 3))
             for i in range(4)}
    back = io.load_robot_poses(io.save_robot_poses(tmp_path / f"p{suffix}", poses))
    assert list(back) == list(poses)
    assert max(np.abs(back[n] - poses[n]).max() for n in poses) < 1e-12


def test_robot_pose_file_errors(tmp_path):
    (tmp_path / "p.csv").write_text("name,x,y,z\nimg.png,1,2,3\n")
    with pytest.raises(CalibrationError, match="header must be image,x_m"):
        io.load_robot_poses(tmp_path / "p.csv")
    (tmp_path / "q.csv").write_text("image,x_m,y_m,z_m,qx,qy,qz,qw\nimg.png,0.1,0.2,0.3,0,0,0.5,0.5\n")
    with pytest.raises(CalibrationError, match="q.csv:2 \\(img.png\\).*norm 0.7071"):
        io.load_robot_poses(tmp_path / "q.csv")


def test_count_mismatch_names_the_images_and_poses():
    imgs = {"a.png": None, "b.png": None, "c.png": None}
    poses = {"a.png": np.eye(4), "b.png": np.eye(4)}
    with pytest.raises(CalibrationError, match="3 images in images but 2 poses.*images without a pose: \\['c.png'\\]"):
        io.match_images_and_poses(imgs, poses)


@pytest.mark.slow
def test_cli_sim_hand_eye_then_the_same_data_from_files(tmp_path):
    data = tmp_path / "session"
    r = runner.invoke(calibrate_app, ["hand-eye", "--sim", "--poses", "12", "--corrupt", "0.1", "--seed", "2",
                                      "--save-images", str(data), "--out", str(tmp_path / "calib.yaml"),
                                      "--json", str(tmp_path / "r.json")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "r.json").read_text())
    for key in ("method", "translation_error_mm", "rotation_error_deg", "reprojection_error_mm", "removed_samples"):
        assert key in doc
    assert doc["translation_error_mm"] < 0.5 and doc["rotation_error_deg"] < 0.05
    assert doc["reprojection_error_mm"] < 0.1
    assert set(doc["corrupted_samples"]) <= set(doc["removed_samples"])
    # per station: the chain's residual of every sample, why each removed one went
    assert len(doc["station_chain_px"]) == doc["samples"] and set(doc["removal_reasons"]) == set(doc["removed_samples"])
    assert all("fell from" in why for why in doc["removal_reasons"].values())
    assert doc["bundle"] is not None and "robot_sigma_mm" in doc["bundle"]
    cal = load_calibration(tmp_path / "calib.yaml")
    assert cal.mount == "in-hand" and cal.intrinsics.width == 640
    assert (tmp_path / "calib.png").stat().st_size > 10_000
    # the saved session through the real-data path: same images, same poses, same answer
    r2 = runner.invoke(calibrate_app, ["hand-eye", "--images", str(data), "--robot-poses", str(data / "robot_poses.yaml"),
                                       "--json", str(tmp_path / "r2.json")])
    assert r2.exit_code == 0, r2.output
    doc2 = json.loads((tmp_path / "r2.json").read_text())
    # (the bundle adjustment's noise estimation carries the YAML round trip's last digits: 4e-6 relative)
    assert doc2["reprojection_error_mm"] == pytest.approx(doc["reprojection_error_mm"], rel=1e-4)
    assert "translation_error_mm" not in doc2  # no truth for real data
    assert abs(doc2["target_scale"] - 1.0) < 0.005
    # one pose missing from the file: the error names the image
    poses = io.load_robot_poses(data / "robot_poses.yaml")
    del poses["view_03.png"]
    io.save_robot_poses(tmp_path / "short.yaml", poses)
    r3 = runner.invoke(calibrate_app, ["hand-eye", "--images", str(data), "--robot-poses", str(tmp_path / "short.yaml")])
    assert r3.exit_code == 2 and "view_03.png" in r3.output


@pytest.mark.slow
def test_cli_intrinsics_from_an_image_folder(tmp_path):
    imgs = tmp_path / "imgs"
    r = runner.invoke(calibrate_app, ["intrinsics", "--sim", "--views", "10", "--save-images", str(imgs),
                                      "--json", str(tmp_path / "sim.json")])
    assert r.exit_code == 0, r.output
    assert max(abs(e) for e in json.loads((tmp_path / "sim.json").read_text())["K_error_percent"]) < 0.5
    cv2.imwrite(str(imgs / "zz_blank.png"), np.full((480, 640), 128, np.uint8))
    r = runner.invoke(calibrate_app, ["intrinsics", "--images", str(imgs), "--out", str(tmp_path / "k.yaml")])
    assert r.exit_code == 0, r.output
    assert "zz_blank.png (target not found)" in " ".join(r.output.split())
    cal = load_calibration(tmp_path / "k.yaml")
    assert cal.mount is None and abs(cal.intrinsics.fx - 615.0) < 3.0
    with pytest.raises(CalibrationError, match="no hand-eye"):
        cal.T_flange_cam


def test_cli_refuses_mixed_or_missing_inputs(tmp_path):
    r = runner.invoke(calibrate_app, ["hand-eye"])
    assert r.exit_code == 2 and "--sim" in r.output
    r = runner.invoke(calibrate_app, ["hand-eye", "--sim", "--poses", "2"])
    assert r.exit_code == 2 and "at least 3 poses" in r.output
