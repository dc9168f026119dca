"""The last millimetre of prior-free localization (issue #16): a through hole that opens towards
the table measured at its far end, and the table height refined on every view.

Measured (nominal world, perception alone; ``python benchmarks/perception.py --trials 6 --faces
any_stable --workpiece plate``, seeds 1000-1005): the plate on its corner block (face1) has its
holes opening downwards; they kept the CAD transfer (fabrication up to 1.5 mm: 1.14 mm mean on
seeds 1001/1003/1005) and now are measured through the top (0.68 mm). View 0's RANSAC table height
was -0.56 .. +0.65 mm off the truth (z = 0); refined on all views, within 0.2 mm."""

from __future__ import annotations

import numpy as np
import pytest

from peghole.config import LocalizeJob, PoseError


def _job(seed: int) -> LocalizeJob:
    job = LocalizeJob()
    job.camera_pose.hand_eye = PoseError()
    job.scene.placement, job.scene.faces, job.scene.workpiece, job.seed = "anywhere", "any_stable", "plate", seed
    return job


@pytest.mark.slow  # the 8-view scan: 16 s at load 10
def test_table_height_refined_on_every_view():
    """Seed 1003's scan: view 0 alone 0.65 mm off (measured), refined within 0.3 mm (0.10 measured)."""
    from peghole import spatial
    from peghole.cad import load_workpiece
    from peghole.cad.resting import on_face
    from peghole.perception.pipeline import _refine_table, part_region
    from peghole.perception.preprocess import check_view, fit_table_plane
    from peghole.sim.scan import simulate_scan

    job = _job(1003)
    wp = on_face(load_workpiece("plate"), None)
    scan = simulate_scan(wp, job.scene, job.camera, job.scan, np.random.default_rng(1003), pose_errors=job.camera_pose)
    pp = job.perception.preprocess
    z0 = fit_table_plane(spatial.apply(scan.views[0].T_base_cam, check_view(scan.views[0], 0)), pp.table_threshold_m, 1003)
    region = part_region(wp, scan.T_base_part_nominal, 0.25, 0.03, 0.0, True)
    z, plane, p_cams = _refine_table(scan.views, z0, pp, region)
    assert plane is None and len(p_cams) == len(scan.views)  # table_plane known: a flat table, its height only
    assert abs(z - job.scene.table_z_m) < 3e-4 < abs(z0 - job.scene.table_z_m) + 3e-4, (z, z0)


@pytest.mark.slow
def test_holes_facing_the_table_measured_at_their_far_end():
    """The plate on its corner block (seed 1003): every hole measured through the top, the error
    under the CAD transfer's (measured 1.14 / 0.45 / 0.24 mm against 1.40 / 1.12 / 1.48)."""
    from peghole.cell.localize_job import localize_trial
    from peghole.perception.pipeline import FACES_TABLE_EXIT

    rep = localize_trial(_job(1003)).report
    assert rep["face_true"] == "face1" and rep["registration"]["face"] == "face1"
    holes = rep["holes"]
    assert all(h["source"] == "rim" and h["note"].startswith(FACES_TABLE_EXIT) for h in holes), [h["note"] for h in holes]
    err, cad = np.array([h["error_mm"] for h in holes]), np.array([h["cad_error_mm"] for h in holes])
    assert err.mean() < 0.8 and err.mean() < cad.mean() and err.max() < 2.0, (err, cad)
