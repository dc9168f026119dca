"""FrankaRobot (franky-control 2.0) against franky-sim 1.0.4, which speaks the libfranka protocol.

The server runs in its own process (conftest's ``FRANKY_SIM_SERVER``: franky-sim's run_server at
half speed, bound to 127.a.b.c; libfranka's ports 1337/1338 are fixed, so each run takes a free
loopback address).
These are protocol smoke tests — connect, read state, limits, PTP move, gripper, reconnect, a
short run of the 1 kHz joint-impedance stream with the very InsertionSkill the simulation runs,
Ctrl-C — and they assert final states, never durations.

franky-sim's known gaps (DESIGN.md "Robot model", and what these tests saw):

* it runs at 50–90 % of real time; the driver's clock is the robot's (``RobotState.t``), so
  nothing here depends on wall time except the fixed "unreachable" bound;
* ``O_T_EE`` returns the *commanded* pose (a by-reference copy bug) — the driver and the skill
  use q and their own kinematics, never ``O_T_EE``;
* ``tau_ext_hat_filtered`` is a copy of ``tau_J``, the external force fields (``O_F_ext_hat_K``)
  are zero, so the driver's force check never trips here;
* ``tau_J`` is the torque the simulator applied (gravity included), not a link-side sensor: the
  momentum observer sees phantom forces, so a skill run "detects" contact and holes in free air
  — only that the law runs end to end on the driver is asserted, not its outcome;
* libfranka's model (``model_terms``) is built from the URDF the server sends; its gravity
  vector comes back zero;
* no deadline / communication / reflex errors are ever raised, brakes and user stop do not
  exist (robot mode is always Idle/Move), the gripper closes on nothing (no objects).
"""

import os
import signal
import socket
import threading
import time

import numpy as np
import pytest

franky = pytest.importorskip("franky", reason="franky-control (the hw extra) is not installed")
pytest.importorskip("franky_sim", reason="franky-sim is not installed")

from peghole.control.skill import InsertionSkill, SkillConfig  # noqa: E402
from peghole.errors import ConfigError, RobotError  # noqa: E402
from peghole.hardware import open_robot  # noqa: E402
from peghole.hardware.franka import FrankaConfig, FrankaRobot, probe_fci  # noqa: E402
from peghole.robots.fr3 import Q_HOME, FR3Model  # noqa: E402
from conftest import franky_sim_settings, free_loopback, time_budget  # noqa: E402

SIM_CFG = FrankaConfig(**franky_sim_settings())  # conftest: franky-sim's guards


@pytest.fixture
def robot(sim_host):
    r = open_robot(f"franka://{sim_host}", SIM_CFG)
    yield r
    r.close()


def test_urls_and_unreachable_robots_fail_fast_with_a_clear_message():
    with pytest.raises(ConfigError, match="franka://HOST"):
        open_robot("sim://cell")
    with pytest.raises(ConfigError, match="needs the robot's address"):
        open_robot("franka://")
    t0 = time.monotonic()
    host = free_loopback()  # a reachable address with nothing on the FCI port
    with pytest.raises(RobotError, match="FCI is not enabled"):
        FrankaRobot(host, FrankaConfig(realtime="ignore"))
    # a host that never answers: a listener whose accept queue is full drops the SYN
    with socket.socket() as srv, socket.socket() as first:
        srv.bind((host, 1337))
        srv.listen(0)
        first.connect((host, 1337))
        with pytest.raises(RobotError, match="did not answer.*unreachable"):
            FrankaRobot(host, FrankaConfig(realtime="ignore", connect_timeout_s=0.5))
    assert time.monotonic() - t0 < time_budget(5.0)  # fast: bounded by connect_timeout_s, not a TCP retry
    assert "refused" in probe_fci(host, 0.5)


@pytest.mark.slow
def test_connect_state_limits_move_gripper_reconnect(robot):
    s = robot.state()
    assert s.q.shape == s.dq.shape == s.tau_J.shape == (7,)
    assert np.all(np.isfinite(s.q)) and s.t > 0.0
    assert np.max(np.abs(s.tau_J)) > 1.0  # holding the arm against gravity
    # limits are checked before anything moves
    q_bad = s.q.copy()
    q_bad[3] = 0.5  # joint 4 must stay below -0.15 rad
    with pytest.raises(RobotError, match="joint 4"):
        robot.command(q_bad)
    with pytest.raises(RobotError, match="max_tracking_error_rad"):
        robot.command(s.q + np.r_[0.0, 0.0, SIM_CFG.max_tracking_error_rad + 0.15, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(RobotError, match="velocity"):
        robot.command(s.q, np.full(7, 3.0))
    q_low = Q_HOME + np.r_[0.0, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0]  # leaning forward: the flange goes down
    z_low = FR3Model().fk(q_low, "flange")[2, 3]
    robot.config = robot.config.model_copy(update={"workspace_min_m": (-0.95, -0.95, z_low + 0.05)})
    with pytest.raises(RobotError, match="workspace"):
        robot.move_joints(q_low)
    robot.config = SIM_CFG
    assert not robot.streaming
    # a PTP move with the vendor's motion generator
    q1 = Q_HOME + np.r_[0.2, -0.1, 0.0, 0.1, 0.0, 0.1, 0.3]
    robot.move_joints(q1, speed_factor=0.5)
    assert np.max(np.abs(robot.state().q - q1)) < 0.02
    # the gripper: nothing between the fingers, so a 30 mm part is not held (the fingers pass
    # its width); open again
    robot.open_gripper()
    assert robot.gripper_width > 0.07
    assert robot.grasp(0.03, 20.0) is False
    assert robot.gripper_width < 0.03 - SIM_CFG.grasp_epsilon_m  # closed past where a part would be
    robot.release()
    assert robot.gripper_width > 0.07
    with pytest.raises(RobotError, match="metres"):
        robot.grasp(30.0, 20.0)
    terms = robot.model_terms()
    M = terms["mass"]
    assert M.shape == (7, 7) and np.allclose(M, M.T, atol=1e-9) and np.all(np.linalg.eigvalsh(M) > 0)
    q_before = robot.state().q
    robot.reconnect()
    assert robot.connected
    assert np.max(np.abs(robot.state().q - q_before)) < 2e-3


@pytest.mark.slow
def test_control_loop_hold_then_the_insertion_skill_unchanged(robot):
    """0.3 s of robot time holding a pose on the 1 kHz stream, then InsertionSkill — the object
    the simulation runs — on the driver: it streams every phase and ends retracted, streaming
    the whole time (franky-sim's phantom τ_J makes its outcome meaningless, see above)."""
    robot.move_joints(Q_HOME, speed_factor=0.5)
    q_hold = robot.state().q.copy()
    robot.command(q_hold)
    t0 = robot.state().t
    n = 0
    while robot.state().t - t0 < 0.3:
        robot.command(q_hold)
        robot.step()
        n += 1
    assert robot.streaming and n >= 150  # at most every other tick missed even on a loaded machine
    assert np.max(np.abs(robot.state().q - q_hold)) < 5e-3  # held (the PTP move ended within 0.02 rad)
    model = FR3Model()
    T = model.fk(robot.state().q, "tool")
    # franky-sim lags the stream under load: its phantom torque reads as a collision and the CLIK's
    # tracking term grows with the lag, so the approach is slow (5 cm/s: the 2 cm line takes 0.75 s,
    # not 0.1 s) and its collision guard raised — the test sees every phase stream, not its outcome
    cfg = SkillConfig.model_validate({"approach": {"above_m": 0.01, "timeout_s": 4.0, "tolerance_m": 1e-3,
                                                   "tolerance_deg": 1.0, "collision_N": 200.0, "speed_m_s": 0.05,
                                                   "final_speed_m_s": 0.05},
                                      "contact": {"timeout_s": 1.0}, "search": {"timeout_s": 1.0},
                                      "insert": {"timeout_s": 1.0}, "release": {"relax_s": 0.05, "open_s": 0.05},
                                      "retract": {"distance_m": 0.01, "timeout_s": 1.0}})
    center = T[:3, 3] + 0.03 * T[:3, 2]  # an imagined hole 3 cm ahead of the tool
    result = InsertionSkill(robot=robot, model=model, hole_center=center, hole_axis=-T[:3, 2], config=cfg).run()
    phases = [p.phase for p in result.timeline]
    assert phases[0] == "approach" and phases[-1] == "retract" and "contact" in phases, (phases, result.failure_reason)
    assert robot.streaming
    tip = model.fk(robot.state().q, "tool")[:3, 3]
    assert np.linalg.norm(tip - result.log.arrays()["tip"][-1]) < 2e-3  # the log is the arm's state
    robot.stop_streaming()
    assert not robot.streaming and not robot._robot.is_in_control


@pytest.mark.slow
def test_ctrl_c_stops_the_stream_and_a_ptp_move(robot):
    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN when run in the background
    robot.move_joints(Q_HOME, speed_factor=0.5)
    q_hold = robot.state().q.copy()
    with pytest.raises(KeyboardInterrupt):
        for i in range(2000):
            robot.command(q_hold)
            robot.step()
            if i == 50:
                signal.raise_signal(signal.SIGINT)
    assert not robot.streaming
    assert signal.getsignal(signal.SIGINT) is before  # the driver put the caller's handler back
    # a slow PTP move interrupted once under way stops short of its target (the interrupt waits
    # for the arm to move, not for a wall-clock delay: on a busy machine the move may not have
    # begun after 0.5 s, and a SIGINT before the driver's handler is installed is lost when
    # pytest runs in the background, where SIGINT is ignored)
    q_far = Q_HOME + np.r_[0.8, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    done = threading.Event()

    def interrupt_once_moving():
        give_up = time.monotonic() + time_budget(30.0)
        while not done.is_set() and time.monotonic() < give_up:
            if abs(robot.state().q[0] - Q_HOME[0]) > 0.02:
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.005)

    interrupter = threading.Thread(target=interrupt_once_moving, daemon=True)
    interrupter.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            robot.move_joints(q_far, speed_factor=0.05)
    finally:
        done.set()
        interrupter.join()
    deadline = time.monotonic() + time_budget(5.0)
    while robot._robot.is_in_control and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not robot._robot.is_in_control
    q_stop = robot.state().q
    assert abs(q_stop[0] - q_far[0]) > 0.3  # stopped well before the target
    robot.move_joints(Q_HOME, speed_factor=0.5)  # and the arm takes commands again
    assert np.max(np.abs(robot.state().q - Q_HOME)) < 0.02
