"""The whole cycle on the real-hardware path: `HardwareArm` over a FrankaRobot connected to
franky-sim (its own process, the libfranka protocol) and a RealSense camera replaying a recording
of the scan. franky-sim's gaps are listed in tests/test_hardware_franka.py; here: its gripper
closes on nothing, so every pick reports no peg and the cycle goes on to the next hole — what is
asserted is the path itself: the arm's moves through the scan plan, the views from the camera
posed by the robot's kinematics and the calibration file, localization, one outcome per hole
with its reason, and the arm back home."""

import numpy as np
import pytest

pytest.importorskip("franky", reason="franky-control (the hw extra) is not installed")
pytest.importorskip("franky_sim", reason="franky-sim is not installed")
pytest.importorskip("pyrealsense2", reason="pyrealsense2 (the hw extra) is not installed")

from peghole import spatial  # noqa: E402
from peghole.calibration.io import save_calibration  # noqa: E402
from peghole.calibration.sim import NOMINAL_T_FLANGE_CAM  # noqa: E402
from peghole.cell.cycle import run_cycle  # noqa: E402
from peghole.cell.cycle_config import CycleJob  # noqa: E402
from peghole.config import CameraPoseErrors, PoseError  # noqa: E402
from peghole.hardware import open_camera, open_robot  # noqa: E402
from peghole.hardware.franka import FrankaConfig  # noqa: E402
from peghole.hardware.realsense import FilterConfig, RealSenseConfig, write_recording  # noqa: E402
from peghole.perception.scan_plan import plan_scan  # noqa: E402
from peghole.robots.fr3 import Q_HOME  # noqa: E402
from conftest import franky_sim_settings  # noqa: E402
from peghole.sim.scan import nominal_pose, simulate_scan  # noqa: E402


@pytest.mark.slow
def test_cycle_runs_on_franky_sim_with_a_replayed_camera(sim_host, plate, tmp_path):
    job = CycleJob(scene={"workpiece": "plate"}, seed=0)
    job.scan.n_views, job.scan.arc_deg = 3, 30.0  # the default 60° arc's far end is beyond the FR3's reach
    job.camera.width, job.camera.height = 320, 240
    job.motion.settle_s = 0.05
    cal = save_calibration(tmp_path / "cal.yaml", intrinsics=None, dist=None, mount="in-hand", method="sim",
                           X=NOMINAL_T_FLANGE_CAM)
    job.hand_eye.mode, job.hand_eye.calibration_file = "file", str(cal)
    # the recording: the plate where the cell expects it, seen from the plan's camera poses
    T_nom = nominal_pose(plate, job.scene)
    sc = job.scene.model_copy(update={"fabrication_m": 0.0})
    plan = plan_scan(T_nom, plate.mesh.bounds.mean(0), job.scan)
    scan = simulate_scan(plate, sc, job.camera, job.scan, np.random.default_rng(0), T_base_part_true=T_nom,
                         T_base_cam_planned=plan, pose_errors=CameraPoseErrors(hand_eye=PoseError(), per_view=PoseError()))
    rec = write_recording(tmp_path / "scan.db3", [v.depth for v in scan.views], scan.views[0].K)
    camera = open_camera(f"bag:{rec}", RealSenseConfig(frames_per_capture=1, filters=FilterConfig(spatial=False, temporal=False,
                                                                                                  hole_filling=False)))
    robot = open_robot(f"franka://{sim_host}", FrankaConfig(**franky_sim_settings()))  # conftest: franky-sim's guards
    try:
        r = run_cycle(job, hardware=(robot, camera))
        q_end = robot.state().q
    finally:
        robot.close()
        camera.close()
    assert len(r.views) == 3
    # the views are posed by the robot's kinematics and the file's hand-eye: the plate is found
    # where it lies, and every hole is localized near its CAD position there. Three 320×240 views
    # of a flat plate pin it in-plane only by its edges and holes: on the simulated scan alone
    # (poses exact) the holes come out 0.3-3.3 mm off over noise seeds 0-2 and 4 resolutions, and
    # franky-sim's settled poses (0.3 mm, 0.1° off the plan) move that; a wrong frame anywhere on
    # the path (hand-eye, flange, units) gives centimetres
    d = spatial.invert(T_nom) @ r.T_base_part_estimated
    assert np.linalg.norm(d[:3, 3]) < 0.005
    est = {h.name: h for h in r.localization.holes}
    for h in plate.holes:
        assert est[h.name].localized
        assert np.linalg.norm(est[h.name].hole.center - h.transformed(T_nom).center) < 0.005
    # one outcome per hole, each with its reason (franky-sim's gripper holds nothing)
    assert [h.name for h in r.holes] == [h.name for h in plate.holes]
    for h in r.holes:
        assert not h.inserted and "no peg" in h.failure_reason
    assert [t["phase"] for t in r.timeline][:1] == ["scan"] and r.timeline[-1]["phase"] == "home"
    assert np.abs(q_end - Q_HOME).max() < 0.03


def test_the_controller_model_follows_the_robots_torque_side(sim_host):
    """A real Franka measures τ_J behind the gearbox: its controller model carries no rotor
    inertia (with it, −I_a·q̈ reads as external torque); franky-sim reports the MJCF's motor
    torque, so its model keeps the armature."""
    from peghole.cell.cycle_arms import HardwareArm
    from peghole.robots.fr3 import FR3_ARMATURE

    for side in ("link", "motor"):
        robot = open_robot(f"franka://{sim_host}", FrankaConfig(**franky_sim_settings(torque_side=side)))
        try:
            model = HardwareArm(CycleJob(), robot, camera=None).controller_model(np.eye(4))
            expected = np.zeros(7) if side == "link" else FR3_ARMATURE
            assert np.allclose(np.asarray(model.model.armature), expected)
        finally:
            robot.close()


@pytest.mark.slow
def test_the_hardware_doc_snippet_runs_against_franky_sim(sim_host):
    """docs/hardware.md's FR3 example, as written, against franky-sim (its address and the
    simulator's settings swapped in): it connects, moves, grasps, runs the skill to a verdict
    (no part in franky-sim: the approach does not settle within its tolerance on franky-sim's
    tracking error, a clean failure and retract) and closes.

    Or the driver's tracking guard stops it, and the snippet's ``finally`` closes the robot:
    franky-sim's τ_J is its applied torque (phantom contact forces, test_hardware_franka's
    docstring), and in three clean-clone CI runs at load 2-4 the compliant retract's reference
    ran 0.35-0.46 rad from the measured joints (alone, at load 8 from other processes, the
    snippet stays within 0.03 rad; the cause under CI's concurrent tests is not found). The
    guard tripping and the stream ending is what the driver must do there."""
    import re
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "hardware.md").read_text()
    code = re.search(r"```python\n(import numpy as np\n.*?)```", doc, re.S).group(1)
    code = code.replace('"franka://172.16.0.2", FrankaConfig()',
                        f'"franka://{sim_host}", FrankaConfig(**{franky_sim_settings()!r})')
    assert sim_host in code
    from peghole.errors import RobotError

    env: dict = {}
    try:
        exec(compile(code, "hardware.md", "exec"), env)
    except RobotError as e:
        assert "from the measured position" in str(e) and "max_tracking_error_rad" in str(e), e
        print(f"\nthe tracking guard stopped the snippet: {e}")
    robot = env["robot"]
    assert not robot.connected and not robot.streaming  # the snippet's finally closed it
