import os
import socket
import subprocess
import sys
import threading

import numpy as np
import pytest


@pytest.fixture(scope="session")
def panel():
    from peghole.cad import load_workpiece

    return load_workpiece("panel")


@pytest.fixture(scope="session")
def plate():
    from peghole.cad import load_workpiece

    return load_workpiece("plate")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def time_budget(seconds: float) -> float:
    """A wall-clock bound for waiting on another process — a guard against a hang, never a
    measurement: ``seconds`` on a quiet machine, stretched by how much busier than its CPUs the
    machine is now (1-minute load average / CPUs, at least 1), so that it holds at load 8 on 2 cores."""
    return seconds * max(1.0, os.getloadavg()[0] / (os.cpu_count() or 1))


# --- franky-sim: the libfranka protocol in its own process (tests of the Franka driver and the cycle on it) ---

def franky_sim_settings(**over) -> dict:
    """FrankaConfig fields for franky-sim (one place for every test that drives it): no real-time
    kernel; its motor-side torque; guards sized for a simulator in another process that runs at
    50-90 % of real time and slower under load, each stretched with the load — a tracking guard of
    0.25 rad on a quiet machine (a clean CI run at load ~2 saw joint 4 lag 0.101 rad behind the 1 kHz
    stream in a retract, one at load ~3.5 joint 3 0.338 rad; a real FR3's guard stays 0.1 rad), and
    the control-tick and stop timeouts (a CI run at load 3.5 on 2 cores saw a 0.2 s gap between
    ticks). Guards against a runaway or a hang, not measurements."""
    return {"realtime": "ignore", "ptp_tolerance_rad": 0.02, "torque_side": "motor",
            "max_tracking_error_rad": min(0.5, time_budget(0.25)),  # 0.5: FrankaConfig's own maximum
            "state_timeout_s": min(5.0, time_budget(1.0)), "stop_timeout_s": min(60.0, time_budget(3.0))} | over


# franky-sim's run_server, stepping its 1 ms of robot time every FRANKY_SIM_PERIOD_MS of wall time:
# it steps on whether or not a torque command came (a real FCI stops on a missed one), so a client
# starved by the other test worker drives the arm with a stale torque; at half speed the client has
# two periods to answer (clean CI runs at load 2-4 saw the doc snippet's retract lag 0.35 rad at
# 1 ms and 0.36-0.46 rad at 2 ms, cause not found: test_cycle_hardware; alone, 0.03 rad at most)
FRANKY_SIM_PERIOD_MS = 2.0
FRANKY_SIM_SERVER = """
import sys
import franky_sim
from franky_sim.mujoco_simulator import MujocoSimulator
with MujocoSimulator(enable_visualization=False) as sim:
    robot = sim.add_robot()
    with franky_sim.SimulationServer(sim, hostname_candidates=[sys.argv[1]]) as server:
        print(f"Connect to the server using '{robot.hostname}' as the robot IP address", flush=True)
        server.run_forever(realtime=float(sys.argv[2]))
"""


def free_loopback() -> str:
    """A 127.x.y.z address whose libfranka ports are free."""
    base = 50 + os.getpid() % 150
    for k in range(1, 200):
        host = f"127.0.{base}.{k}"
        try:
            for port in (1337, 1338):
                with socket.socket() as s:
                    s.bind((host, port))
        except OSError:
            continue
        return host
    pytest.skip("no free loopback address for franky-sim")


@pytest.fixture(scope="module")
def sim_host():
    host = free_loopback()
    proc = subprocess.Popen([sys.executable, "-c", FRANKY_SIM_SERVER, host, str(FRANKY_SIM_PERIOD_MS)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ready = threading.Event()
    lines: list[str] = []

    def pump():
        for line in proc.stdout:
            lines.append(line)
            if "Connect to the server" in line:
                ready.set()

    threading.Thread(target=pump, daemon=True).start()
    try:
        if not ready.wait(time_budget(60.0)):
            pytest.fail("franky-sim did not start:\n" + "".join(lines[-20:]))
        yield host
    finally:
        proc.terminate()
        try:
            proc.wait(time_budget(10.0))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
