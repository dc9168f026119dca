"""The zoo bracket found without a pose prior on any stable face (issue #16): the two failures
of ``python benchmarks/perception.py --trials 6 --faces any_stable --workpiece zoo:bracket:0``
(seeds 1003, 1004; nominal world, perception alone) and the visibility-aware coverage behind one.

Before (commit 864a3e2): seed 1003 was *not found* - the right pose (1.3 mm / 0.3 deg off) had
coverage 0.48 < 0.5, because the wall hid half of the model's up-facing side from every camera;
seed 1004 took a pose 5.5 deg off in yaw (the fine ICP's basin is +-6 deg, every coarse start
landed 5-6 deg off), a hole 6.35 mm off, reported ambiguous against another such pose. After:
1003 found (ambiguous, its holes 1.46 / 1.50 mm off), 1004 found and decided (0.58 / 0.33 mm,
margin 0.28). Tolerance 2.0 mm: the issue's max hole error."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from peghole.config import LocalizeJob, PoseError


def _trial(seed: int):
    from peghole.cell.localize_job import localize_trial

    job = LocalizeJob()
    job.camera_pose.hand_eye = PoseError()  # perception alone, as the benchmark
    job.scene.placement, job.scene.faces, job.scene.workpiece, job.seed = "anywhere", "any_stable", "zoo:bracket:0", seed
    return localize_trial(job).report


@pytest.mark.slow
@pytest.mark.parametrize("seed,decided", [(1003, False), (1004, True)])
def test_bracket_seeds_that_failed_now_localize(seed, decided):
    rep = _trial(seed)
    reg = rep["registration"]
    err = [h["error_mm"] for h in rep["holes"]]
    assert reg["pose_found"], reg
    if decided:  # seed 1004 was ambiguous between two poses 5 deg off: now one pose, a clear margin
        assert not reg["ambiguous"] and reg["margin"] > 0.1, reg["margin"]
    if not reg["ambiguous"] or decided:
        assert max(err) < 2.0, err  # measured 0.58 / 0.33 mm (1004); before 6.35 mm
    else:  # reported ambiguous: the winner still the right pose (measured 1.46 / 1.50 mm)
        assert max(err) < 2.0, err


@pytest.mark.slow
def test_bracket_with_base_and_wall_swapped_is_never_accepted():
    """Seed 1003 with 3 distractors (``benchmarks/perception.py --placement anywhere --faces
    any_stable --distractors 4``): the search accepted the bracket lying on the back of its wall,
    27.8 mm / 180 deg off, margin 0.51, its holes 38 and 80 mm off — the true pose was never a
    finalist. The part's near-symmetric counterpart of the best pose is now verified too: the true
    pose wins, ambiguous against the swap by the scores (margin 0.027), and the scan's own depth
    images decide it (the table seen through the base's holes, which the swap closes: agreement
    0.99 against 0.01 on the plate case, pipeline.decide_on_scan) — measured 0.46 / 1.30 mm."""
    from peghole.cell.localize_job import localize_trial

    job = LocalizeJob()
    job.camera_pose.hand_eye = PoseError()
    job.scene.placement, job.scene.faces, job.scene.workpiece, job.seed = "anywhere", "any_stable", "zoo:bracket:0", 1003
    job.scene.distractors = 3
    rep = localize_trial(job).report
    err = [h["error_mm"] for h in rep["holes"]]
    reg = rep["registration"]
    assert reg["pose_found"] and max(err) < 2.0, (err, reg)
    assert not reg["ambiguous"] and "+scan_views" in reg["winner"], reg["winner"]  # then +close_look


@pytest.mark.slow  # 12 s: the turns ICP-refined on two meshes
def test_near_symmetries_of_the_bracket_and_the_panel():
    """The zoo bracket's one near-symmetry is the half turn that swaps its base and its wall (it
    moves a hole by centimetres); the curved panel has none."""
    from scipy.spatial.transform import Rotation

    from peghole.cad import load_workpiece
    from peghole.perception.localize_anywhere import near_symmetries

    wp = load_workpiece("zoo:bracket:0")
    S = near_symmetries(wp, 0.002)
    assert len(S) == 1
    assert abs(np.degrees(Rotation.from_matrix(S[0][:3, :3]).magnitude()) - 180.0) < 2.0
    L = np.array([h.center for h in wp.holes])
    L2 = L @ S[0][:3, :3].T + S[0][:3, 3]
    assert np.linalg.norm(L2 - L, axis=1).max() > 0.02
    assert near_symmetries(load_workpiece("panel"), 0.002) == []


def test_visible_coverage_leaves_out_what_the_part_hides():
    """An L bracket (a 100 x 60 x 8 mm base, a 60 mm wall on its +y edge) seen by cameras on the
    -y side: the scan is exactly the model points they see. The plain coverage counts the wall's
    far side and the base behind it as missed (the scan covers 0.3-0.8 of it); the visible coverage is 1
    (measured 1.0, 2815 of the 3221 seen points within 75 deg of their normal), and a scan shifted
    by 10 mm (a wrong pose) still scores low."""
    import open3d as o3d
    import trimesh

    from peghole.perception.registration import visible_coverage

    base = trimesh.creation.box((0.1, 0.06, 0.008))
    base.apply_translation([0, 0, 0.004])
    wall = trimesh.creation.box((0.1, 0.008, 0.06))
    wall.apply_translation([0, 0.026, 0.03])
    mesh = trimesh.boolean.union([base, wall], engine="manifold")
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    pts, idx = trimesh.sample.sample_surface_even(mesh, 6000, seed=0)
    nrm = mesh.face_normals[idx]
    up = nrm[:, 2] > -0.5  # the model's side that does not face the table
    pts, nrm = pts[up], nrm[up]
    cams = np.array([[x, -0.5, 0.45] for x in (-0.2, 0.0, 0.2)])  # all on the -y side, 0.6 m off
    seen = np.zeros(len(pts), bool)
    for c in cams:  # what the cameras see: facing them, unoccluded (the test's own ray cast)
        d = pts - c
        r = np.linalg.norm(d, axis=1)
        t = rs.cast_rays(o3d.core.Tensor(np.hstack([np.broadcast_to(c, d.shape), d / r[:, None]]).astype(np.float32)))
        seen |= ((nrm * d).sum(1) < 0) & (t["t_hit"].numpy() >= r - 1e-3)
    scan = pts[seen]
    assert 0.3 < seen.mean() < 0.8  # the wall hides a real share of the model
    cov, n = visible_coverage(rs, pts, nrm, cams, cKDTree(scan), np.eye(4), 0.002)
    assert cov > 0.95 and 0.8 * seen.sum() <= n <= seen.sum(), (cov, n, seen.sum())  # 75 deg incidence: fewer
    shifted = np.eye(4)
    shifted[:3, 3] = [0.0, 0.0, 0.01]
    cov_wrong, _ = visible_coverage(rs, pts, nrm, cams, cKDTree(scan), shifted, 0.002)
    assert cov_wrong < 0.5, cov_wrong
