"""OpenCV contrib's point-pair-feature voting (Drost et al. 2010, ``cv2.ppf_match_3d``) on the scans
that benchmarks/global_registration.py dumped, followed by the same fine ICP.

The contrib wheel replaces opencv-python-headless, so it is not in the project's environment;
install it into a folder of its own and put that first on the path for this script only:

    pip install --no-deps --target /work/wt/ppf-cv2 opencv-contrib-python-headless==5.0.0.93
    PYTHONPATH=/work/wt/ppf-cv2:$PWD python benchmarks/global_registration_ppf.py /tmp/scans

The model is sampled sparsely (15 mm voxel, then the detector's relative step): trainModel on the
dense 2 mm model cloud was very slow (DESIGN.md).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peghole import spatial  # noqa: E402
from peghole.perception import registration as reg  # noqa: E402

GROSS_M = 0.005
ICP_M = (0.010, 0.004, 0.002)


def _cloud(P, N):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    pcd.normals = o3d.utility.Vector3dVector(N)
    return pcd


def main() -> None:
    import cv2

    folder = Path(sys.argv[1])
    rel_sampling = float(sys.argv[2]) if len(sys.argv) > 2 else 0.04
    rows: dict[str, list] = {}
    detectors: dict[str, object] = {}
    for f in sorted(folder.glob("*.npz")):
        name = f.stem.rsplit("_", 1)[0]
        d = np.load(f)
        model = _cloud(d["model"], d["model_n"])
        scene = _cloud(d["scene"], d["scene_n"])
        t_train = 0.0
        if name not in detectors:
            m = model.voxel_down_sample(0.015)
            m.normalize_normals()
            t0 = time.perf_counter()
            det = cv2.ppf_match_3d_PPF3DDetector(rel_sampling, 0.05)
            det.trainModel(np.hstack([np.asarray(m.points), np.asarray(m.normals)]).astype(np.float32))
            t_train = time.perf_counter() - t0
            detectors[name] = det
            print(f"{name}: trained on {len(m.points)} points in {t_train:.1f} s", flush=True)
        s = scene.voxel_down_sample(0.008)
        s.normalize_normals()
        t0 = time.perf_counter()
        res = detectors[name].match(np.hstack([np.asarray(s.points), np.asarray(s.normals)]).astype(np.float32),
                                    1.0 / 40.0, 0.05)
        t_glob = time.perf_counter() - t0
        T_scene_model = np.asarray(res[0].pose, float) if res else np.eye(4)
        r = reg.icp_point_to_plane_o3d(scene, model, spatial.invert(T_scene_model), ICP_M, 25)
        C = d["holes"]
        e = np.linalg.norm(spatial.apply(spatial.invert(np.asarray(r.transformation)), C) - spatial.apply(d["T_true"], C), axis=1)
        rows.setdefault(f"{name}: ppf (opencv contrib 5.0.0.93)", []).append((e.max(), e.mean(), t_glob))
        print(f"{f.stem}: {e.max() * 1e3:.1f} mm, {len(res)} poses, {t_glob:.2f} s", flush=True)
    print(f"\nload average {os.getloadavg()[0]:.1f}; success = every hole within {GROSS_M * 1e3:.0f} mm after the fine ICP")
    for k, r in rows.items():
        r = np.array(r)
        ok = r[:, 0] < GROSS_M
        err = f"{r[ok, 1].mean() * 1e3:.2f} / {r[ok, 0].max() * 1e3:.2f}" if ok.any() else "-"
        print(f"{k:48s} {ok.sum():4d}/{len(r):<4d} {err:>36s} {r[:, 2].mean():14.2f}")


if __name__ == "__main__":
    main()
