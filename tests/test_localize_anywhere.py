"""Localization without a pose prior (issue #16, ``placement_prior: none``): the part anywhere in
the work area (yaw uniform in [0, 360), offset uniform in +-25 cm, on its nominal face), surveyed
by 8 views on an arc 0.6 m from the work area's centre; the table height fitted from the scan.

Tolerance: every hole within 2.5 mm of the truth after the pipeline's hole measurement, its CAD
transfer (the pose alone) within 4 mm (the 0.6 m survey's noise; ICP from the true pose leaves up
to 2.9 mm, benchmarks/global_registration.py), and the result not ambiguous."""

from __future__ import annotations

import numpy as np
import pytest

from peghole import spatial
from peghole.config import LocalizeJob, PoseError
from peghole.errors import RegistrationError
from peghole.perception.pipeline import localize
from peghole.perception.scan_plan import plan_scan
from peghole.sim.randomize import anywhere_placement, random_distractors
from peghole.sim.scan import nominal_pose, simulate_scan


def _job(workpiece: str) -> LocalizeJob:
    job = LocalizeJob()
    job.scene.workpiece = workpiece
    job.camera_pose.hand_eye = PoseError()  # perception alone: no hand-eye error shared by the views
    job.perception.localize.placement_prior = "none"
    return job


def _survey(wp, job, seed: int, T_true: np.ndarray | None = None, distractors: int = 0):
    rng = np.random.default_rng(seed)
    T_nom = nominal_pose(wp, job.scene)
    if T_true is None:
        T_true = anywhere_placement(wp, T_nom, rng, 0.25, job.scene.table_z_m)
    others = []
    if distractors:
        radius = 0.5 * float(np.linalg.norm(np.ptp(wp.mesh.vertices, axis=0)[:2]))
        others = random_distractors(rng, distractors, T_nom, 0.25, T_true, radius, job.scene.table_z_m)
    plan = plan_scan(T_nom, wp.mesh.bounds.mean(0), job.scan.model_copy(update={"distance_m": 0.6}))
    return simulate_scan(wp, job.scene, job.camera, job.scan, rng, T_base_part_true=T_true, T_base_cam_planned=plan,
                         pose_errors=job.camera_pose,
                         distractors=others)


@pytest.mark.parametrize("workpiece,seed,distractors", [("panel", 11, 0), ("panel", 12, 0), ("plate", 11, 0),
                                                        ("plate", 13, 0), ("panel", 21, 3), ("plate", 22, 4)])
@pytest.mark.slow
def test_part_found_anywhere_without_the_nominal_pose(request, workpiece, seed, distractors):
    """At random yaw and offset, alone or beside 3-4 boxes and cylinders."""
    wp = request.getfixturevalue(workpiece)
    job = _job(workpiece)
    scan = _survey(wp, job, seed, distractors=distractors)
    T_nom = scan.T_base_part_nominal
    yaw = np.degrees(spatial.rotation_angle(T_nom[:3, :3].T @ scan.T_base_part_true[:3, :3]))
    res = localize(scan.views, wp, T_nom, 0.7, job.perception, seed)  # a wrong table height: fitted, not used
    reg = res.registration
    assert reg.pose_found and not reg.ambiguous and reg.margin > job.perception.localize.min_margin, (reg.margin, yaw)
    truth = {h.name: h for h in scan.holes_true}
    cad = [np.linalg.norm(wp.hole(h.name).transformed(res.T_base_part).center - truth[h.name].center) for h in res.holes]
    measured = [np.linalg.norm(h.hole.center - truth[h.name].center) for h in res.holes if h.localized]
    assert max(cad) < 4e-3, (cad, yaw)
    assert len(measured) >= 2 and max(measured) < 2.5e-3, (measured, yaw)
    assert reg.free_space < 0.05 and reg.coverage > 0.5


def test_no_part_in_the_work_area_is_not_found(panel):
    job = _job("panel")
    scan = _survey(panel, job, 0, T_true=spatial.transform_from(p=[5.0, 5.0, 0.0]))  # off the table
    with pytest.raises(RegistrationError, match="not found"):
        localize(scan.views, panel, scan.T_base_part_nominal, 0.0, job.perception, 0)


@pytest.mark.slow
def test_another_part_is_not_accepted(panel, plate):
    """The plate's scan searched for the panel: every candidate fails verification."""
    job = _job("plate")
    scan = _survey(plate, job, 11)
    with pytest.raises(RegistrationError, match="not found"):
        localize(scan.views, panel, nominal_pose(panel, job.scene), 0.0, job.perception, 11)


@pytest.mark.slow
def test_a_symmetric_part_is_reported_ambiguous_with_the_competing_pose():
    """A plain 200 x 120 x 30 mm block with a (drawn, not machined) hole off its centre: the half
    turn fits the scan as well and moves the hole by 2 x its offset, so the result is ambiguous,
    and the winner or a competitor puts the hole within 4 mm of the truth."""
    import trimesh

    from peghole.cad.workpiece import Hole, Workpiece

    mesh = trimesh.creation.box((0.2, 0.12, 0.03))
    mesh.apply_translation([0.0, 0.0, 0.015])
    wp = Workpiece("block", mesh, [Hole("b1", np.array([0.06, 0.03, 0.03]), np.array([0.0, 0.0, 1.0]), 0.01, 0.01)],
                   np.array([0.0, 0.0, 1.0]))
    job = _job("panel")
    job.scene.fabrication_m = 0.0
    scan = _survey(wp, job, 5)
    reg = localize(scan.views, wp, scan.T_base_part_nominal, 0.0, job.perception, 5).registration
    assert reg.ambiguous and reg.margin < job.perception.localize.min_margin
    assert reg.competitors and all(c["hole_shift_mm"] > 100 for c in reg.competitors)
    h_true = scan.holes_true[0].center
    poses = [reg.T_base_part] + [np.asarray(c["T_base_part"]) for c in reg.competitors]
    err = [np.linalg.norm(spatial.apply(T, wp.holes[0].center[None])[0] - h_true) for T in poses]
    assert min(err) < 4e-3, err


@pytest.mark.parametrize("workpiece,face,seed", [("zoo:plate:1", "+z", 7), ("zoo:bracket:0", "+y", 7)])
@pytest.mark.slow
def test_part_found_on_another_stable_face(workpiece, face, seed):
    """Issue #17: the part dropped on a face other than its nominal one (the zoo plate upside down,
    the bracket lying on the back of its wall), at a known pose: with ``rest_faces: any_stable`` every
    stable face is tried and the drawn pose comes back, unambiguous. (Searched on the nominal face
    only, the upside-down zoo plate was taken for its mirror image, holes 38 mm off, margin 0.13.)"""
    from peghole.cad import load_workpiece
    from peghole.cad.resting import stable_poses
    from peghole.sim.randomize import resting_pose

    wp = load_workpiece(workpiece)
    job = _job("plate")
    job.perception.localize.rest_faces = "any_stable"
    rest = next(p for p in stable_poses(wp.mesh) if p.name == face)
    T_true = resting_pose(wp, np.array([0.62, 0.08]), 1.1, 0.0, rest.T_rest_part)
    scan = _survey(wp, job, seed, T_true=T_true)
    res = localize(scan.views, wp, scan.T_base_part_nominal, 0.0, job.perception, seed)
    reg = res.registration
    assert reg.face == face and reg.pose_found and not reg.ambiguous, (reg.face, reg.margin)
    dt, dr = spatial.pose_error(res.T_base_part, T_true)
    assert dt < 4e-3 and np.degrees(dr) < 2.0, (dt, np.degrees(dr))


@pytest.mark.slow
def test_a_plate_standing_on_its_edge_beside_distractors_is_found():
    """benchmarks/perception.py --placement anywhere --faces any_stable --distractors 4, trial seed
    1063: the built-in plate stands on its +y edge (8 % of drops) beside 3 distractors. The coarse
    point-to-plane ICP of every start on it ran metres off along the plate's side, seen face-on
    (the normal equations lose rank), so no start on the +y face was near it and the cell said
    "not found" (coverage 0.42 on a distractor). A start that runs off is redone point-to-point."""
    from peghole.cell.localize_job import localize_trial

    job = LocalizeJob(seed=1063)
    job.scene.workpiece, job.scene.placement, job.scene.faces = "plate", "anywhere", "any_stable"
    job.scene.max_offset_m, job.scene.distractors = 0.25, 3
    job.camera_pose.hand_eye = PoseError()
    rep = localize_trial(job).report
    reg = rep["registration"]
    assert rep["face_true"] == "+y" and reg["face"] == "+y", (rep["face_true"], reg["face"])
    assert reg["pose_found"] and not reg["ambiguous"] and reg["margin"] > job.perception.localize.min_margin, reg
    errors = [h["error_mm"] for h in rep["holes"]]
    assert all(h["localized"] for h in rep["holes"]) and max(errors) < 2.5, errors
