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
    proc = subprocess.Popen([sys.executable, "-m", "franky_sim.run_server", "-s", "mujoco", "--hostname", host],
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
