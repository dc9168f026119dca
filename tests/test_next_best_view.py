"""Next-best view (issue #16): where the prior-free localization leaves a near-symmetric part
ambiguous, the view where the competing poses differ most is chosen, taken by the arm, and
decides; the arm cell with ``placement: anywhere`` scans, localizes without a prior and inserts.

The near-symmetric part (peghole.cad.pocket_block): a block with two bores point-symmetric about
its centre and a pocket in one end face under the top: from above, the half turn about z looks
the same; from the side the pocket tells."""

from __future__ import annotations

import numpy as np
import pytest

from peghole import spatial
from peghole.cad.pocket_block import POCKET, write
from peghole.cad.pocket_block import mesh as pocket_block
from peghole.perception.next_best_view import choose_view, expected_depths, judge
from peghole.perception.scan_plan import candidate_views
from peghole.sensors.camera import Intrinsics


def _pocket_pixels(mesh, T_base_part, T_base_cam, K) -> int:
    """Pixels of this view whose ray ends inside the pocket's opening (on its walls or floor)."""
    d, on_part = expected_depths(mesh, [T_base_part], T_base_cam, K, 0.0)
    from peghole.sensors.camera import points_from_depth

    hit = np.isfinite(d[0]) & on_part[0]
    z = np.where(hit, d[0], 0.0)
    P, mask = points_from_depth(z, K)
    P_part = spatial.apply(spatial.invert(T_base_part), spatial.apply(T_base_cam, P))
    lo, hi = np.array(POCKET).T
    inside = np.all((P_part >= lo - 1e-4) & (P_part <= hi + 1e-4), axis=1)
    return int(inside.sum())


def test_the_chosen_view_sees_the_feature_that_tells_a_half_turn_apart():
    """Two hypotheses 180 deg apart about z: the view chosen among 16 on two rings (and one
    straight down) looks into the pocket under one of them, and tells far more pixels apart than
    the view from above, which sees two identical tops."""
    mesh = pocket_block()
    T_a = spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, 0.4]), [0.55, 0.05, 0.03])
    T_b = T_a @ spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, np.pi]))
    K = Intrinsics.from_fov(320, 240, 87.0)
    c = spatial.apply(T_a, np.array([[0.0, 0.0, -0.015]]))[0]
    cams = [spatial.look_at(c + [0.0, 0.0, 0.4], c, up=(1.0, 0.0, 0.0))] + candidate_views(c, 0.4, (30.0, 60.0), 8)
    choice = choose_view([T_a, T_b], mesh, cams, K, 0.0)
    assert choice.index != 0 and choice.score > 20 * max(choice.scores[0], 1), choice.scores
    seen = max(_pocket_pixels(mesh, T, cams[choice.index], K) for T in (T_a, T_b))
    assert seen > 100, seen
    # the chosen view looks from the side of one of the end faces (the pocket's direction, part x)
    d = cams[choice.index][:3, 2]
    x_part = T_a[:3, 0]
    assert abs(d[:2] @ x_part[:2]) / np.linalg.norm(d[:2]) > 0.7, (d, x_part)
    # the view judged: its depth rendered at T_b is taken for T_b, not T_a
    depth, _ = expected_depths(mesh, [T_b], cams[choice.index], K, 0.0)
    v = judge(np.where(np.isfinite(depth[0]), depth[0], 0.0), [T_a, T_b], mesh, cams[choice.index], K, 0.0)
    assert v.winner == 1 and v.agreement[1] > 0.9 > 0.3 > v.agreement[0], v
    # and the top view decides nothing
    depth, _ = expected_depths(mesh, [T_b], cams[0], K, 0.0)
    assert judge(depth[0], [T_a, T_b], mesh, cams[0], K, 0.0).winner is None


def _scene_depth(meshes_at: list, T_base_cam, K) -> np.ndarray:
    """The z-depth of several meshes at their poses on the table (z = 0), 0 where nothing."""
    import trimesh

    from peghole.sensors.render import RaycastScene

    rs = RaycastScene()
    for m, T in meshes_at:
        rs.add(np.asarray(m.vertices), np.asarray(m.faces), T, "object")
    slab = trimesh.creation.box((4.0, 4.0, 0.05))
    rs.add(slab.vertices, slab.faces, spatial.transform_from(p=[0.5, 0.0, -0.025]), "table")
    d = rs.render(T_base_cam, K)[0]
    return np.where(np.isfinite(d), d, 0.0)


def test_a_look_alike_on_a_larger_box_is_out_and_the_part_lying_clear_wins():
    """A block and a larger box beside it: the block's model fitted to the box's corner (its top
    and two sides match) and the block as it lies. The depth alone leaves them close (the box's
    extra top is 'something in front', not counted against the look-alike); the surround - the
    table each predicts beside its silhouette - is clear around the block and filled around the
    look-alike, which is out. With only look-alikes, none wins and the reason says so."""
    import trimesh

    from peghole.perception.next_best_view import judge_views

    block = trimesh.creation.box((0.05, 0.04, 0.012))
    block.apply_translation([0.0, 0.0, 0.006])  # its frame on the table
    box = trimesh.creation.box((0.09, 0.08, 0.012))
    T_part = spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, 0.3]), [0.45, -0.12, 0.0])
    T_box = spatial.transform_from(p=[0.55, 0.10, 0.006])
    T_alike = spatial.transform_from(p=[0.55 - 0.02, 0.10 - 0.02, 0.0])  # the model on the box's corner
    K = Intrinsics.from_fov(320, 240, 87.0)
    mid = np.array([0.5, -0.01, 0.0])
    cams = [spatial.look_at(mid + [-0.1, 0.0, 0.5], mid, up=(1.0, 0.0, 0.0)),
            spatial.look_at(mid + [0.1, 0.2, 0.45], mid, up=(1.0, 0.0, 0.0))]
    measured = [_scene_depth([(block, T_part), (box, T_box)], T, K) for T in cams]
    v = judge_views(measured, [T_alike, T_part], block, cams, K, 0.0)
    assert v.winner == 1 and "on another object" in v.reason, v
    # a second look-alike on the same box, turned: neither lies clear
    T_alike2 = T_alike @ spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, 0.5]))
    v = judge_views(measured, [T_alike, T_alike2], block, cams, K, 0.0)
    assert v.winner is None and "not among them" in v.reason, v
    # two poses of the block lying clear (a half turn): the surround tells nothing, as before
    T_turn = T_part @ spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, np.pi]))
    v = judge_views(measured, [T_part, T_turn], block, cams, K, 0.0)
    assert "surround" not in v.reason, v


def _small_cycle(workpiece: str, seed: int, **scene):
    from peghole.cell.cycle import run_cycle
    from peghole.cell.cycle_config import CycleJob

    job = CycleJob(scene={"workpiece": workpiece, "placement": "anywhere"} | scene, seed=seed)
    job.scan.n_views = 4
    job.camera.width, job.camera.height = 320, 240
    job.perception.localize.ransac_iterations = 20000
    return run_cycle(job)


@pytest.mark.slow
def test_arm_cell_anywhere_finds_the_plate_beside_other_objects_and_inserts():
    """placement anywhere (any yaw, +-15 cm), two boxes or cylinders on the table: the scan centred
    on the nominal place frames the work area, the prior-free search finds the plate, unambiguous,
    and the pegs go in to depth."""
    r = _small_cycle("plate", 2, distractors=2)
    m = r.metrics()
    assert m["pose"]["pose_found"] and not m["pose"]["ambiguous"] and m["next_best_view"] is None, m["pose"]
    dt, dr = spatial.pose_error(r.T_base_part_estimated, r.T_base_part_true)
    assert dt < 5e-3 and np.degrees(dr) < 1.0, (dt, np.degrees(dr))
    inserted = [h for h in m["holes"] if h["inserted"]]
    assert inserted and all(h["depth_mm"] >= 9.0 for h in inserted), m["holes"]


@pytest.mark.slow
def test_an_ambiguous_pose_is_decided_by_the_next_best_view(tmp_path):
    """The pocket block at seed 2: the scan leaves the half turn within 0.002 of the best score, and
    the search's winner is the wrong one (its hole 108 mm off). The next-best view looks into the
    pocket, picks the competitor, and the peg goes into the right hole."""
    r = _small_cycle(str(write(tmp_path)), 2)
    m = r.metrics()
    nbv = m["next_best_view"]
    assert nbv is not None and "telling_px" in nbv and nbv["winner"] == 1, nbv
    assert nbv["outcome"].startswith("decided") and nbv["margin"] < 0.05
    assert any(t["phase"] == "next_best_view" for t in r.timeline)
    close = m["close_look"]  # decided, the block is then measured up close (peghole.perception.close_look)
    assert not m["pose"]["ambiguous"] and m["draws"]["views"] == 5 + (close["views"] if close["taken"] else 0)
    dt, dr = spatial.pose_error(r.T_base_part_estimated, r.T_base_part_true)
    assert dt < 5e-3 and np.degrees(dr) < 1.0, (dt, np.degrees(dr))
    (h,) = m["holes"]
    assert h["inserted"] and h["error_mm"] < 5.0 and h["depth_mm"] >= 9.0, h


@pytest.mark.slow
def test_a_pose_the_extra_view_cannot_decide_inserts_nothing(tmp_path):
    """The same block with the next-best view's bar set out of reach (more telling pixels than the
    image has): still ambiguous, so every hole fails with 'ambiguous pose' and no peg is picked."""
    from peghole.cell.cycle import run_cycle
    from peghole.cell.cycle_config import CycleJob

    job = CycleJob(scene={"workpiece": str(write(tmp_path)), "placement": "anywhere"}, seed=2)
    job.scan.n_views = 4
    job.camera.width, job.camera.height = 320, 240
    job.perception.localize.ransac_iterations = 20000
    job.next_best_view.min_pixels = 10**6
    job.perception.localize.verdict_min_pixels = 10**6  # nor the scan's own views (pipeline.decide_on_scan)
    r = run_cycle(job)
    m = r.metrics()
    assert m["pose"]["ambiguous"] and r.T_base_part_estimated is None
    assert m["next_best_view"]["outcome"].startswith("undecided")
    assert all(not h["inserted"] and h["failure_reason"].startswith("ambiguous pose") for h in m["holes"])
    assert not any(t["phase"] in ("pick", "next_best_view") for t in r.timeline)
