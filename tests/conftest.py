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
        if not ready.wait(60.0):
            pytest.fail("franky-sim did not start:\n" + "".join(lines[-20:]))
        yield host
    finally:
        proc.terminate()
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
