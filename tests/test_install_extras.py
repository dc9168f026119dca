"""The core install is perception alone: with the simulation, learning and hardware libraries
unimportable (as in an install without the `sim`, `seg`, `hw` extras; numba too), a recorded scan is still
localized, and a simulated cell says which extra it needs (exit 2), not a traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCKED = ("mujoco", "pinocchio", "franky_sim", "franky", "torch", "ray", "pyrealsense2", "rerun", "OCP", "numba", "llvmlite")


def _run(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    site = tmp_path / "block"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(
        "import sys\n"
        "class _Block:\n"
        f"    names = {BLOCKED!r}\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in self.names:\n"
        "            raise ModuleNotFoundError(f'No module named {name!r} (blocked: not in the core install)', name=name)\n"
        "sys.meta_path.insert(0, _Block())\n")
    env = os.environ | {"PYTHONPATH": os.pathsep.join([str(site), str(ROOT)]), "COLUMNS": "300"}
    return subprocess.run([sys.executable, "-m", "peghole.cli", *args], capture_output=True, text=True, env=env,
                          cwd=tmp_path, timeout=600)


@pytest.mark.slow
def test_perception_alone_without_the_simulation(tmp_path):
    """A simulated 4-view scan of the plate (ray cast here, in the test process), saved as one
    cloud in millimetres, is found by a peghole that cannot import MuJoCo, Pinocchio, torch or Ray."""
    import json

    from peghole import spatial
    from peghole.cad import load_workpiece
    from peghole.config import LocalizeJob
    from peghole.sensors.camera import points_from_depth
    from peghole.sim.scan import simulate_scan

    job = LocalizeJob()
    job.scene.workpiece, job.scan.n_views = "plate", 4
    scan = simulate_scan(load_workpiece("plate"), job.scene, job.camera, job.scan, np.random.default_rng(3),
                         pose_errors=job.camera_pose)
    pts = np.vstack([spatial.apply(T, points_from_depth(v.depth, v.K)[0][::3])
                     for v, T in zip(scan.views, scan.T_base_cam_true)])
    np.save(tmp_path / "scan_mm.npy", pts * 1e3)
    r = _run(tmp_path, "localize", "--cloud", str(tmp_path / "scan_mm.npy"), "--units", "mm", "--workpiece", "plate",
             "--json", str(tmp_path / "r.json"))
    assert "Traceback" not in r.stderr + r.stdout, r.stderr[-2000:]
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads((tmp_path / "r.json").read_text())
    t, a = spatial.pose_error(np.array(rep["T_scan_part"]), scan.T_base_part_true)
    assert rep["found"] and t < 0.003 and np.degrees(a) < 1.0, (t, np.degrees(a))


def test_a_simulated_cell_names_the_extra_it_needs(tmp_path):
    r = _run(tmp_path, "run", "--cell", "insert", "--out", str(tmp_path / "run"))
    text = " ".join((r.stdout + r.stderr).split())
    assert r.returncode == 2 and "pip install -e '.[sim]'" in text and "Traceback" not in text, text
    assert not (tmp_path / "run").exists()
