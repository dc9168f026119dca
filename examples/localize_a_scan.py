"""Find a part in a recorded scan through the Python API, as a user with their own camera would:
here the "recording" is a simulated eye-in-hand scan of the plate saved as one PLY in millimetres;
peghole reads it, finds the plate without a hint where it is, and prints its pose and holes.

    python examples/localize_a_scan.py [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np


def record_a_scan(folder: Path) -> Path:
    """A stand-in for the user's recording: 4 simulated views of the plate, merged, in mm."""
    import open3d as o3d

    from peghole import spatial
    from peghole.cad import load_workpiece
    from peghole.config import LocalizeJob
    from peghole.sensors.camera import points_from_depth
    from peghole.sim.scan import simulate_scan

    job = LocalizeJob()
    job.scene.workpiece = "plate"
    job.scan.n_views = 4
    scan = simulate_scan(load_workpiece("plate"), job.scene, job.camera, job.scan, np.random.default_rng(3),
                         pose_errors=job.camera_pose)
    pts = np.vstack([spatial.apply(T, points_from_depth(v.depth, v.K)[0][::3])
                     for v, T in zip(scan.views, scan.T_base_cam_true)])
    path = folder / "scan_mm.ply"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts * 1e3)))
    np.save(folder / "T_base_part_true.npy", scan.T_base_part_true)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    folder = a.out or Path(tempfile.mkdtemp(prefix="peghole-example-"))
    folder.mkdir(parents=True, exist_ok=True)
    cloud = record_a_scan(folder)

    from peghole import spatial
    from peghole.cell.localize_file_job import FileLocalizeJob, run_localize_file

    rep = run_localize_file(FileLocalizeJob(workpiece="plate", cloud=cloud, units="mm"))
    T_true = np.load(folder / "T_base_part_true.npy")
    T_est = np.array(rep["T_scan_part"])
    t, r = spatial.pose_error(T_true, T_est)
    print(f"found: {rep['found']}; pose {t * 1e3:.2f} mm / {np.degrees(r):.2f} deg from the truth")
    for h in rep.get("holes", []):
        print(f"  {h['name']}: centre {np.round(np.array(h['center_m']) * 1e3, 2).tolist()} mm, axis "
              f"{np.round(h['axis'], 4).tolist()}")
    return 0 if rep["found"] and t < 0.003 else 1


if __name__ == "__main__":
    raise SystemExit(main())
