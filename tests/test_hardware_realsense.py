"""RealSense driver: no device → a clear message; a recording written here through librealsense's
software device (simulated scan depth images) replays through the driver into perception.

pyrealsense2 2.59 records ROS 2 bags (``.db3``) only — ``rs.recorder`` refuses a ``.bag`` name
("Output file must have .db3 extension") — and still replays ROS 1 ``.bag`` files, so the test
writes ``.db3``. No camera is attached where the tests run; what needs one is skipped there.
"""

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (the hw extra) is not installed")

from peghole import spatial  # noqa: E402
from peghole.calibration.io import save_calibration  # noqa: E402
from peghole.config import LocalizeJob  # noqa: E402
from peghole.errors import ConfigError, SensorError  # noqa: E402
from peghole.hardware import open_camera  # noqa: E402
from peghole.hardware.realsense import (FilterConfig, RealSenseCamera, RealSenseConfig, list_devices,  # noqa: E402
                                        write_recording)
from peghole.perception.pipeline import part_region  # noqa: E402
from peghole.perception.preprocess import check_view, preprocess_view  # noqa: E402
from peghole.sensors.camera import View  # noqa: E402
from peghole.sim.scan import simulate_scan  # noqa: E402

NO_FILTERS = FilterConfig(spatial=False, temporal=False, hole_filling=False)


@pytest.fixture(scope="module")
def scan(panel):
    job = LocalizeJob()
    job.scan.n_views = 2
    return job, simulate_scan(panel, job.scene, job.camera, job.scan, np.random.default_rng(3))


@pytest.fixture(scope="module")
def recording(scan, tmp_path_factory):
    job, s = scan
    path = tmp_path_factory.mktemp("rs") / "scan.db3"
    write_recording(path, [v.depth for v in s.views], s.views[0].K)
    return path


def test_no_device_gives_a_clear_message():
    if list_devices():
        pytest.skip("a RealSense camera is connected here")
    with pytest.raises(SensorError, match="no RealSense camera found.*USB 3.*udev.*bag:PATH"):
        RealSenseCamera(RealSenseConfig())
    with pytest.raises(SensorError, match="no RealSense camera found"):
        open_camera("realsense:123456789012")


def test_config_refuses_what_librealsense_cannot_do(tmp_path):
    with pytest.raises(ValueError, match="848x480, 640x480"):
        RealSenseConfig(width=800, height=600)
    with pytest.raises(ValueError, match=r"\.db3"):
        RealSenseConfig(record=str(tmp_path / "x.bag"))
    with pytest.raises(ValueError, match="align_to_color needs color"):
        RealSenseConfig(align_to_color=True)
    with pytest.raises(ConfigError, match="realsense, realsense:SERIAL or bag:PATH"):
        open_camera("kinect")
    with pytest.raises(SensorError, match="not found"):
        open_camera(f"bag:{tmp_path / 'missing.db3'}")


@pytest.mark.slow
def test_recording_replays_into_perception(scan, recording, tmp_path, panel):
    """The replayed depth equals the simulated one to the 1 mm depth unit; intrinsics and depth
    scale come back from the file; View + check_view + preprocess_view see the same part."""
    job, s = scan
    T_flange_cam = spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, 0.3]), [0.05, -0.02, 0.04])
    cal = save_calibration(tmp_path / "cal.yaml", intrinsics=None, dist=None, mount="in-hand", method="test",
                           X=T_flange_cam)
    cfg = RealSenseConfig(playback=str(recording), frames_per_capture=1, filters=NO_FILTERS, calibration=str(cal),
                          max_depth_m=10.0, min_depth_m=0.01)
    region = part_region(panel, s.T_base_part_nominal, 0.15, 0.03, 0.0)
    with open_camera(f"bag:{recording}", cfg) as cam:
        K = cam.intrinsics
        assert (K.width, K.height) == (s.views[0].K.width, s.views[0].K.height)
        assert np.allclose([K.fx, K.fy, K.cx, K.cy], [s.views[0].K.fx, s.views[0].K.fy, s.views[0].K.cx,
                                                       s.views[0].K.cy], atol=1e-3)
        assert cam.depth_scale == pytest.approx(0.001, rel=1e-6)
        for i, v in enumerate(s.views):
            T_base_flange = v.T_base_cam @ np.linalg.inv(T_flange_cam)
            view = cam.view(T_base_flange)
            assert isinstance(view, View) and view.depth.dtype == np.float32
            assert np.allclose(view.T_base_cam, v.T_base_cam, atol=1e-9)
            truth = np.where(np.isfinite(v.depth), v.depth, 0.0)
            valid = truth > 0
            assert np.array_equal(view.depth > 0, valid)
            assert np.max(np.abs(view.depth[valid] - truth[valid])) <= 0.0005 + 1e-6
            n_true, n_rep = len(check_view(v, i)), len(check_view(view, i))
            assert n_rep == n_true
            a = preprocess_view(v, region, 0.0, job.perception.preprocess, i)
            b = preprocess_view(view, region, 0.0, job.perception.preprocess, i)
            assert abs(len(b.points) - len(a.points)) <= 0.02 * len(a.points)
            assert len(b.points) > 1000
        with pytest.raises(SensorError, match="no more frames"):
            cam.capture()


@pytest.mark.slow
def test_filters_run_on_replay(recording, scan):
    """Hole filling fills most empty pixels; spatial + temporal keep the image's size and scale."""
    _, s = scan
    holes = int(np.sum(~(np.nan_to_num(s.views[0].depth) > 0)))
    assert holes > 0
    cfg = RealSenseConfig(playback=str(recording), frames_per_capture=1, min_depth_m=0.01, max_depth_m=10.0,
                          filters=FilterConfig(spatial=True, temporal=True, hole_filling=True, hole_filling_mode=1))
    with RealSenseCamera(cfg) as cam:
        z = cam.capture()
    assert z.shape == s.views[0].depth.shape
    assert int(np.sum(z == 0)) < 0.02 * holes, (int(np.sum(z == 0)), holes)
    truth = np.nan_to_num(s.views[0].depth)
    ok = truth > 0
    assert np.median(np.abs(z[ok] - truth[ok])) < 0.01  # smoothed sensor noise, same scale
