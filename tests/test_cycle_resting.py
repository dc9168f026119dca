"""One part resting upside down relative to its CAD frame, inserted in CI (issue #17): the plate
in its print orientation (holes opening towards -z, ``approach: [0, 0, -1]``), so that it lies on
its CAD +z face with the holes up. The cycle localizes it on that face (a known transform: the
pose the simulated world drew) and inserts along each hole's own axis in the base frame."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from peghole import spatial
from peghole.cad import builtin
from peghole.cad.loader import save_yaml
from peghole.cell.cycle import run_cycle
from peghole.cell.cycle_config import CycleJob


def flipped_plate(folder):
    """The built-in plate turned over in its own CAD frame (a half turn about x), as a part YAML."""
    wp = builtin.plate()
    T = spatial.transform_from(spatial.rotvec_to_matrix([np.pi, 0.0, 0.0]))
    mesh = wp.mesh.copy()
    mesh.apply_transform(T)
    wp = replace(wp, name="plate_flipped", mesh=mesh, holes=[h.transformed(T) for h in wp.holes],
                 approach=np.array([0.0, 0.0, -1.0]))
    return save_yaml(wp, folder / "plate_flipped.yaml")


@pytest.mark.slow
def test_a_part_resting_upside_down_is_localized_and_inserted(tmp_path):
    path = flipped_plate(tmp_path)
    job = CycleJob(scene={"workpiece": str(path)}, seed=1, record=False)
    job.scan.n_views = 4
    job.camera.width, job.camera.height = 320, 240
    job.perception.localize.ransac_iterations = 20000
    r = run_cycle(job)
    T_true, T_est = r.T_base_part_true, r.T_base_part_estimated
    # the world laid it on its CAD +z face: the part's z points down, every hole axis up
    assert T_true[:3, 2] @ [0, 0, 1] < -0.999
    assert all(spatial.rotate(T_true, h.axis)[2] > 0.999 for h in r.workpiece.holes)
    # the localized pose is the drawn one (4 views of 320x240, a 1 mm / 0.3 deg hand-eye error believed)
    dt, dr = spatial.pose_error(T_est, T_true)
    assert dt < 4e-3 and np.degrees(dr) < 1.5, (dt, np.degrees(dr))
    m = r.metrics()
    inserted = [h for h in m["holes"] if h["inserted"]]
    assert inserted, [h["failure_reason"] for h in m["holes"]]
    for h in inserted:
        assert h["depth_mm"] >= 0.8 * 12.0 and h["error_mm"] < 4.0, h  # the 12 mm plate's through holes
        assert np.asarray(h["axis"])[2] > 0.99  # inserted along the hole's own axis, up in the base frame


@pytest.mark.slow
def test_holes_under_the_part_are_reported_and_never_tried(tmp_path):
    """The same plate laid on its CAD -z face (``scene.resting_face: bottom``; its corner block
    tilts it): every hole opens towards the table, each is reported unreachable with the reason
    and no peg is picked."""
    job = CycleJob(scene={"workpiece": str(flipped_plate(tmp_path)), "resting_face": "bottom"}, seed=2, record=False)
    job.scan.n_views = 4
    job.camera.width, job.camera.height = 320, 240
    job.perception.localize.ransac_iterations = 20000
    r = run_cycle(job)
    assert all(spatial.rotate(r.T_base_part_true, h.axis)[2] < -0.9 for h in r.workpiece.holes)
    for h in r.holes:
        assert not h.inserted and h.failure_reason.startswith("unreachable: opens towards the table"), h.failure_reason
    assert not [p for p in r.timeline if p["phase"] == "pick"]
