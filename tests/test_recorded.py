"""Recorded data at real size (issue #24, and #19's first bullet): bounded memory on bad scans,
tolerant pose matrices, and `peghole reconstruct --views` on a simulated recording.

The command-line cases run `python -m peghole.cli` in a subprocess and read its peak RSS from
wait4, so "bounded memory" is measured on the command a user runs.
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml

from peghole import spatial
from peghole.errors import PegholeError
from peghole.perception import scan_guard
from peghole.perception.scan_guard import ScanBudget, ScanCheckError, ScanWarning

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args: str, timeout_s: float = 600) -> tuple[int, str, float]:
    """(exit code, stdout + stderr, peak RSS in MB) of `python -m peghole.cli ARGS`."""
    from peghole.campaign.execute import run_measured

    r = run_measured([sys.executable, "-m", "peghole.cli", *args], os.environ | {"PYTHONPATH": str(ROOT), "COLUMNS": "400"},
                     str(ROOT), timeout_s)
    return r["rc"], r["output"], r["peak_rss_mb"]


@pytest.fixture(scope="module")
def table_scan():
    """A 0.8 x 0.8 m table at 4 mm spacing with the built-in panel lying on it (metres)."""
    from peghole.cad import load_workpiece

    panel = load_workpiece("panel")
    g = np.arange(0.0, 0.8, 0.004)
    X, Y = np.meshgrid(g, g)
    table = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    S = np.asarray(panel.mesh.sample(30000, return_index=False))
    S = S[S[:, 2] > S[:, 2].min() + 1e-4] - [*S[:, :2].mean(0), S[:, 2].min()] + [0.4, 0.4, 0.0]
    return np.vstack([table, S])


# ----------------------------------------------------------------------------- transforms


def _rotation_off_by(err: float, seed: int = 0) -> np.ndarray:
    R = spatial.rotvec_to_matrix(np.random.default_rng(seed).normal(size=3))
    return R + err * np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])


@pytest.mark.parametrize("err", [1.2e-6, 1.6e-4, 4e-4])
def test_check_transform_orthonormalizes_within_tolerance(err):
    """A 6-decimal pose file (~1e-6) and the Kinect recording's poses (1.6e-4) are accepted: the
    rotation is replaced by the nearest one with a warning that gives the figure."""
    T = spatial.transform_from(_rotation_off_by(err), [0.1, 0.2, 0.3])
    with pytest.warns(spatial.TransformWarning, match=r"off orthonormal by"):
        out = spatial.check_transform(T, "T_base_cam")
    assert spatial.orthonormality_error(out[:3, :3]) < 1e-12
    assert np.allclose(out[:3, 3], [0.1, 0.2, 0.3]) and np.array_equal(out[3], [0, 0, 0, 1])
    R0 = _rotation_off_by(0.0)  # the rotation the file meant: the repair lands within the error of it
    assert spatial.rotation_angle(R0.T @ out[:3, :3]) < err


def test_check_transform_silent_when_exact_and_refuses_beyond_with_the_figure():
    T = spatial.transform_from(_rotation_off_by(0.0), [0.0, 0.0, 0.5])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.array_equal(spatial.check_transform(T), T)
    bad = _rotation_off_by(5e-3)
    figure = f"{spatial.orthonormality_error(bad):.3g}"
    assert 4e-3 < float(figure) < 8e-3
    with pytest.raises(PegholeError, match=rf"T_bad .*not orthonormal: .* = {figure}, more than the tolerance 0\.001"):
        spatial.check_transform(spatial.transform_from(bad), "T_bad")
    with pytest.raises(PegholeError, match="orthonormal"):  # a reflection is not repaired
        spatial.check_transform(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_views_folder_with_recorded_pose_precision(tmp_path):
    """poses.yaml whose rotations are off by 1.6e-4 (as the public Kinect recording's) is read, each
    pose orthonormalized, one warning per view."""
    from peghole.perception.cloud_io import read_views, write_views

    rng = np.random.default_rng(1)
    T = [spatial.transform_from(_rotation_off_by(1.6e-4, i), [0.1 * i, 0, 1]) for i in range(3)]
    write_views(tmp_path, [rng.normal(size=(500, 3)) for _ in T], T)
    with pytest.warns(spatial.TransformWarning) as caught:
        scans, units = read_views(tmp_path)
    assert len([w for w in caught if issubclass(w.category, spatial.TransformWarning)]) == 3
    for s in scans:
        assert spatial.orthonormality_error(s.T_base_cam[:3, :3]) < 1e-12


# ----------------------------------------------------------------------------- scan guard (in-process)


def test_guard_warns_about_nan_share_and_drops_strays(table_scan):
    P = table_scan.copy()
    P[np.random.default_rng(0).random(len(P)) < 0.43] = np.nan
    P = np.vstack([P, [[5.4, 0.0, 0.0], [0.0, 5.4, 0.3]]])  # two stray points 5 m away
    with pytest.warns(ScanWarning) as caught:
        Q = scan_guard.guard_scan(P, "scan", ScanBudget(), part_extent_m=0.52)
    msgs = [str(w.message) for w in caught]
    assert any("are NaN or infinite" in m and "(43%)" in m for m in msgs), msgs
    assert any(m.startswith("scan: 2 stray points") for m in msgs), msgs
    assert np.all(np.isfinite(Q)) and np.ptp(Q, axis=0).max() < 0.81  # the box is the table's again


def test_guard_caps_points_with_the_numbers():
    P = np.random.default_rng(0).uniform(0, 1, (300_000, 3)) * [1, 1, 0.001]
    with pytest.warns(ScanWarning, match=r"scan: 300000 points are more than the cap of 100000: voxel-downsampled at"):
        Q = scan_guard.cap_points(P, "scan", 100_000)
    assert 60_000 < len(Q) <= 100_000


@pytest.mark.parametrize("scale,units,match", [
    (1e-3, "mm", r"too small to hold the part; its values look like metres: give --units m"),
    (1e3, "m", r"its values look like millimetres: give --units mm"),
])
def test_guard_units_hints(table_scan, scale, units, match):
    with pytest.raises(ScanCheckError, match=match):
        scan_guard.check_against_part(table_scan * scale, 0.52, units, "scan")


def test_grid_budget_refuses_before_allocating():
    P = np.array([[0.0, 0.0, 0.0], [6.0, 6.0, 2.6]])
    with pytest.raises(ScanCheckError, match=r"the scan spans 6\.\d+ x 6\.\d+ x 2\.\d+ m; its 2\.0 mm grid would have "
                                             r".* cells .* crop it .* --roi"):
        scan_guard.check_grid_budget(P, 0.002, 0.008, "finding the part")
    scan_guard.check_grid_budget(P * 0.1, 0.002, 0.008, "finding the part")  # 0.6 m: fits


# ----------------------------------------------------------------------------- bad scans on the command line


def _save(tmp_path: Path, name: str, P: np.ndarray) -> str:
    f = tmp_path / name
    np.save(f, P)
    return str(f)


@pytest.mark.parametrize("case,units,message", [
    ("x1e12", "mm", "points lie more than 10000 m from the origin (up to 7.96e+08 m): not a scan in metres"),
    ("pm1e30", "mm", "every point lies more than 10000 m from the origin (up to 1e+27 m)"),
    ("metres_as_mm", "mm", "its values look like metres: give --units m"),
    ("mm_as_metres", "m", "its values look like millimetres: give --units mm"),
    ("all_nan", "m", "every one of its"),
])
@pytest.mark.slow
def test_bad_scan_exits_2_with_one_line(tmp_path, table_scan, case, units, message):
    P = {"x1e12": table_scan * 1e12, "pm1e30": np.random.default_rng(0).choice([-1e30, 1e30], (40, 3)),
         "metres_as_mm": table_scan, "mm_as_metres": table_scan * 1e3,
         "all_nan": np.full((100, 3), np.nan)}[case]
    rc, out, rss = run_cli("localize", "--cloud", _save(tmp_path, f"{case}.npy", P), "--units", units,
                           "--workpiece", "panel")
    assert rc == 2, out
    assert message in out and "Traceback" not in out, out
    assert rss < 1000, rss


@pytest.mark.slow
def test_stray_points_and_nan_do_not_blow_up_memory(tmp_path, table_scan):
    """Two stray points 5 m away (unguarded: a ~9 GB distance grid and a MemoryError) and 43 % NaN:
    the run warns, finds the plate and stays far below 4 GB."""
    P = table_scan.copy()
    rng = np.random.default_rng(0)
    P = P[rng.permutation(len(P))]
    P[rng.random(len(P)) < 0.43] = np.nan
    P = np.vstack([P, [[5.4, 0.4, 0.0], [0.4, 5.4, 0.3]]])
    rc, out, rss = run_cli("localize", "--cloud", _save(tmp_path, "stray.npy", P), "--workpiece", "panel")
    assert "Traceback" not in out, out
    assert "2 stray points" in out and "are NaN or infinite and were dropped" in out, out
    assert rc == 0 and "found" in out, out
    assert rss < 1500, rss


@pytest.mark.slow
def test_a_merged_room_cloud_is_capped_and_refused_with_a_roi_hint(tmp_path):
    """3.6 M points of a 6 x 6 x 2.6 m room (the merged Kinect cloud that took 24 GB): capped with a
    warning, then refused with the grid figure and the --roi hint, in bounded memory."""
    rng = np.random.default_rng(0)
    n = 3_600_000
    P = rng.uniform(0, 1, (n, 3)) * [6.0, 6.0, 2.6]
    face = rng.integers(0, 3, n)  # floor, and two walls
    P[face == 0, 2] = 0.0
    P[face == 1, 0] = 0.0
    P[face == 2, 1] = 0.0
    P[: n // 20] = rng.uniform(0, 1, (n // 20, 3)) * [6.0, 6.0, 1.0]  # clutter in the room
    rc, out, rss = run_cli("localize", "--cloud", _save(tmp_path, "room.npy", P), "--workpiece", "panel")
    assert rc == 2, out
    assert "3600000 points are more than the cap of 600000" in out, out
    assert "grid would have" in out and "--roi" in out and "Traceback" not in out, out
    assert rss < 2000, rss


# ----------------------------------------------------------------------------- peghole reconstruct


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """8 views (320 x 240) of the simulated room, input poses off by 5 mm / 1 deg, as a views folder."""
    from peghole.perception.cloud_io import write_views
    from peghole.sim.room import simulate_recording

    rv = simulate_recording(8, np.random.default_rng(3), 0.005, 1.0, width=320, height=240)
    folder = tmp_path_factory.mktemp("recording")
    write_views(folder / "views", rv.clouds_cam, rv.T_world_cam_input, "mm")
    return folder, rv


@pytest.mark.slow
def test_reconstruct_command_refines_the_poses(recording):
    from peghole.perception.cloud_io import read_views
    from peghole.sim.room import pose_errors

    folder, rv = recording
    out = folder / "out"
    # the command's own defaults, as a user runs it: registered with every point, the far, noisy
    # ones move the views far beyond the stated 5 mm / 1 deg (36 mm mean from 8 mm), so it is redone
    # on each view's nearer half, with a warning naming both; the odometry pairs already contradict
    # the input, so the all-point alignment stops there
    rc, text, rss = run_cli("reconstruct", "--views", str(folder / "views"), "--out", str(out),
                            "--json", str(folder / "r.json"))
    assert rc == 0, text
    assert "x the stated accuracy of their relative pose" in text and "that alignment is kept" in text, text
    for name in ("merged.ply", "poses.yaml", "residuals.json", "top_view.png", "config.yaml"):
        assert (out / name).is_file(), name
    scans, units = read_views(out)  # the refined poses.yaml is itself a views folder
    assert units == "mm" and len(scans) == 8
    T_out = [s.T_base_cam for s in scans]
    t_in, r_in = pose_errors(rv.T_world_cam_input, rv.T_world_cam_true, align=True)
    t_out, r_out = pose_errors(T_out, rv.T_world_cam_true, align=True)
    # measured: mean 3.7 mm / 0.20 deg from 8.1 mm / 1.05 deg (gauge-aligned); max 8.4 mm / 0.26 deg
    assert np.mean(t_out) < 0.6 * np.mean(t_in) and np.mean(r_out) < 0.3 * np.mean(r_in), (t_out, r_out)
    assert np.max(r_out) < 0.35 and np.max(t_out) < 0.012, (t_out, r_out)
    import json

    rep = json.loads((folder / "r.json").read_text())
    assert len(rep["per_view"]) == 8 and all(v["pairs"] >= 1 for v in rep["per_view"])
    assert all(0 < p["rmse_mm"] < 10 for p in rep["pairs"])
    assert rep["registered_depth_quantile"] == 0.5  # the nearer half was kept
    assert all(p["input_move_mm"] >= 0 and p["input_move_deg"] >= 0 for p in rep["pairs"])
    assert rss < 1500, rss


def test_reconstruct_bad_input_exits_2(tmp_path, recording):
    folder, _ = recording
    rc, out, _ = run_cli("reconstruct", "--views", str(tmp_path / "missing"))
    assert rc == 2 and "not a folder" in out, out
    # a rotation off by 0.01: refused with the figure
    doc = yaml.safe_load((folder / "views" / "poses.yaml").read_text())
    doc["views"][0]["T_base_cam"][0][1] += 0.01
    bad = tmp_path / "bad"
    bad.mkdir()
    for f in (folder / "views").iterdir():
        if f.suffix == ".ply":
            (bad / f.name).symlink_to(f)
    (bad / "poses.yaml").write_text(yaml.safe_dump(doc))
    rc, out, _ = run_cli("reconstruct", "--views", str(bad), "--out", str(tmp_path / "o"))
    assert rc == 2 and "not orthonormal" in out and "tolerance 0.001" in out and "Traceback" not in out, out
    # an output folder that is a file: refused before the work
    (tmp_path / "file").write_text("x")
    rc, out, _ = run_cli("reconstruct", "--views", str(folder / "views"), "--out", str(tmp_path / "file"))
    assert rc == 2 and "is a file" in out, out


# ----------------------------------------------------------------------------- reconstruction's parts


def test_merge_voxel_found_on_an_eighth_of_space_meets_the_cap():
    """reconstruct.voxel_for_cap predicts the whole cloud's cell count from one in eight blocks of
    space (cells add up over space): on three tilted planes sampled on a 1.5 mm grid (a depth
    image's regular sampling) with 0.3 mm noise, the merge lands within 10 % under its cap, in one
    pass at the predicted voxel (the loop before took three on the simulated Kinect room)."""
    import open3d as o3d

    from peghole.perception.reconstruct import merge_views, voxel_for_cap

    rng = np.random.default_rng(0)
    g = np.arange(0.0, 0.9, 0.0015)
    X, Y = np.meshgrid(g, g)
    planes = []
    for k, rv in enumerate(([0.3, -0.2, 0.1], [-0.5, 0.1, 0.4], [0.1, 0.7, -0.2])):
        P = np.column_stack([X.ravel(), Y.ravel(), rng.normal(0, 0.0003, X.size)]) + [0, 0, 0.4 * k]
        planes.append(P @ spatial.rotvec_to_matrix(np.array(rv)).T)
    P = np.vstack(planes)  # 1.08 M points
    cap = 300_000  # under a quarter of the points: the merge grids the union (its per-view path is not this one)
    v = voxel_for_cap(P, 0.002, cap)
    n = len(scan_guard.voxel_downsample(P, v))
    assert 0.9 * cap < n <= cap, (v, n)
    assert voxel_for_cap(P, 0.002, 10 * len(P)) == 0.002  # under the cap: the voxel asked for
    clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Q)) for Q in planes]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        M, labels, v_merge = merge_views(clouds, [np.eye(4)] * 3, 0.002, cap)
    assert 0.9 * cap < len(M) <= cap and v_merge == pytest.approx(v), (len(M), v_merge, v)
    assert sorted(set(labels.tolist())) == [0, 1, 2]
    assert any("merged at" in str(x.message) for x in w)


def test_voxel_downsample_in_two_threads_is_the_one_sort_bit_for_bit(monkeypatch):
    """From PARALLEL_VOXEL_POINTS on, voxel_downsample sorts and sums two halves of the key range in
    two threads: the same cells, centroids and labels, to the bit, as one sort."""
    rng = np.random.default_rng(1)
    P = rng.normal(0.0, 0.3, (300_000, 3))
    labels = rng.integers(0, 20, len(P))
    monkeypatch.setattr(scan_guard, "PARALLEL_VOXEL_POINTS", 10**12)
    ref, ref_labels = scan_guard.voxel_downsample(P, 0.01, labels)
    monkeypatch.setattr(scan_guard, "PARALLEL_VOXEL_POINTS", 1000)
    out, out_labels = scan_guard.voxel_downsample(P, 0.01, labels)
    assert len(ref) > 100_000 and np.array_equal(out, ref) and np.array_equal(out_labels, ref_labels)
    assert np.array_equal(scan_guard.voxel_downsample(P, 0.01), ref)


def test_pair_inconsistency_is_in_units_of_the_relative_pose_accuracy():
    """A pair whose ICP result moves its views by 3 mm (about x) or by 1 deg from the robot's
    relative pose is 3 / (√2 · 5) or 1 / (√2 · 1) of the stated 5 mm / 1 deg per view."""
    from peghole.config import ReconstructConfig
    from peghole.perception.reconstruct import PairResult, pair_inconsistency

    cfg = ReconstructConfig(robot_sigma_m=0.005, robot_sigma_deg=1.0)
    T = [spatial.transform_from_rotvec(np.array([0.0, 0.1 * i, 0.0]), np.array([0.1 * i, 0.0, 0.5])) for i in range(3)]
    rel = [spatial.invert(T[i]) @ T[i + 1] for i in range(2)]
    moved = [rel[0] @ spatial.transform_from_rotvec(np.zeros(3), np.array([0.003, 0.0, 0.0])),
             rel[1] @ spatial.transform_from_rotvec(np.radians([0.0, 0.0, 1.0]), np.zeros(3))]
    pairs = [PairResult(i + 1, i, M, 1.0, 0.001, 100, np.eye(6)) for i, M in enumerate(moved)]
    assert pair_inconsistency(pairs[:1], T, cfg) == pytest.approx(3 / (np.sqrt(2) * 5), rel=1e-6)
    assert pair_inconsistency(pairs, T, cfg) == pytest.approx(1 / np.sqrt(2), rel=1e-6)
    assert pair_inconsistency([], T, cfg) == 0.0


# ----------------------------------------------------------------------------- recorded-scan cost (issue #20)


def _panel_on_table(seed: int = 0) -> tuple[np.ndarray, np.ndarray, object]:
    """``table_scan``'s scene with a seeded sample: (points (N, 3), the panel's true pose T_scan_part, the panel)."""
    import trimesh

    from peghole.cad import load_workpiece

    panel = load_workpiece("panel")
    g = np.arange(0.0, 0.8, 0.004)
    X, Y = np.meshgrid(g, g)
    table = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    S = np.asarray(trimesh.sample.sample_surface(panel.mesh, 30000, seed=seed)[0])
    t = np.array([0.4, 0.4, 0.0]) - [*S[:, :2].mean(0), S[:, 2].min()]
    return np.vstack([table, S[S[:, 2] > S[:, 2].min() + 1e-4] + t]), spatial.transform_from(p=t), panel


def test_coarse_scores_are_the_direct_formula_bit_for_bit():
    """The hypothesis scores (axis-first lookups on the sensor-facing samples only) equal, to the
    bit, the direct formula: covered facing samples over facing samples, per rotation and position."""
    from peghole.perception import scene_match as sm

    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 0.2, (3000, 3)) * [1, 1, 0.3]
    field = sm.DistanceField(pts, 0.002, 0.008).within(0.004)
    coarse, normals = rng.uniform(-0.03, 0.03, (200, 3)), rng.normal(size=(200, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    model = type("M", (), {"coarse": coarse, "coarse_normals": normals})()
    R = np.array([spatial.rotvec_to_matrix(v) for v in rng.normal(size=(12, 3))])
    t = rng.uniform(0, 0.2, (12, 40, 3)) * [1, 1, 0.2]
    for plane in (None, np.array([0.0, 0.0, 1.0, -0.01])):
        scene = type("S", (), {"origin": np.array([0.1, 0.1, 1.0]), "plane": plane})()
        got = sm.coarse_scores(R, t, scene, model, field, 0.003)
        Q, N = np.einsum("rij,kj->rki", R, coarse), np.einsum("rij,kj->rki", R, normals)
        u = scene.origin - t.reshape(-1, 3).mean(0)
        front = N @ (u / np.linalg.norm(u)) > 0
        want = np.zeros(t.shape[:2])
        for j in range(t.shape[1]):
            covered, f = field(Q + t[:, j, None, :]), front
            if plane is not None:
                h = Q @ plane[:3] + (t[:, j] @ plane[:3] + plane[3])[:, None]
                covered, f = covered & (h > 0.003), front & (np.abs(h) >= 0.003)
            want[:, j] = (covered & f).sum(1) / np.maximum(f.sum(1), 1)
        assert np.array_equal(got, want) and 0 < want.max() <= 1


def test_thin_to_caps_the_icp_points():
    """A 4 mm grid of 40000 points thinned to about 6000 (a surface: count ~ 1 / voxel^2); under
    the cap, or with no cap, the points themselves."""
    from peghole.perception.scene_match import thin_to

    g = np.arange(0.0, 0.8, 0.004)
    X, Y = np.meshgrid(g, g)
    P = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    out = thin_to(P, 0.004, 6000)
    assert 0.8 * 6000 < len(out) < 1.2 * 6000, len(out)
    assert np.all((out.min(0) >= P.min(0) - 1e-12) & (out.max(0) <= P.max(0) + 1e-12))
    assert thin_to(P, 0.004, 50_000) is P and thin_to(P, 0.004, None) is P


@pytest.mark.slow
def test_panel_on_a_table_found_at_its_pose_thinned_icp_as_with_every_point():
    """The panel lying on a 0.8 m table (70k points, 29k on the part): find_model_anywhere (the
    `--cloud` path) finds it within 0.2 mm / 0.05 deg of where it was put (measured 0.009 mm /
    0.002 deg); in one ROI, the finalists' ICP thinned to icp_max_points (~2.9k of the 29k points)
    ends where the same search with every point ends (measured 7e-10 mm / 4e-6 deg; the last sharp
    stage and the verification use all points), and the flipped rival stays far behind (score
    margin 0.35 thinned, 0.39 with every point; min_margin is 0.05)."""
    from peghole.perception.scene_match import SceneMatchConfig, find_model, pose_difference
    from peghole.perception.scene_regions import find_model_anywhere

    P, T_true, panel = _panel_on_table(0)
    V, F = np.asarray(panel.mesh.vertices), np.asarray(panel.mesh.faces)
    centre = 0.5 * (V.min(0) + V.max(0))
    r = find_model_anywhere(P, V, F, SceneMatchConfig(), 0)
    dt, dr = pose_difference(r.T_scene_model, T_true, centre)
    assert r.found and dt < 2e-4 and dr < 0.05, (r.verdict, dt, dr)
    roi = (-0.01, 0.81, -0.01, 0.81, -0.05, 0.3)
    thin = find_model(P, V, F, SceneMatchConfig(roi_m=roi), np.random.default_rng(0))
    full = find_model(P, V, F, SceneMatchConfig(roi_m=roi, icp_max_points=None), np.random.default_rng(0))
    dt, dr = pose_difference(thin.T_scene_model, full.T_scene_model, centre)
    assert thin.found and full.found and dt < 1e-4 and dr < 0.1, (dt, dr)
    assert min(thin.runner_up["score_margin"], full.runner_up["score_margin"]) > 0.2
    assert abs(thin.support - full.support) < 0.01 and abs(thin.overlap - full.overlap) < 0.01


def test_point_to_plane_information_is_the_residuals_jacobian_and_open3d_order():
    """J = [q × n, n] is the derivative of r = n·(exp(ω) q + t − q) (central differences); summed
    over the three axis normals it is Open3D's point-to-point information (the same order:
    rotation, translation); on one plane it holds nothing along the plane nor about its normal."""
    from peghole.perception.reconstruct import information_from_correspondences, information_point_to_plane

    rng = np.random.default_rng(3)
    q, n = rng.normal(size=(1, 3)), rng.normal(size=3)
    n /= np.linalg.norm(n)
    J = information_point_to_plane(q, n[None], np.array([[0, 0]]))
    h, num = 1e-6, np.zeros(6)
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        r = [n @ (spatial.apply(spatial.transform_from_rotvec(s * d[:3], s * d[3:]), q)[0] - q[0]) for s in (1, -1)]
        num[k] = (r[0] - r[1]) / (2 * h)
    assert np.allclose(J, np.outer(num, num), atol=1e-8)
    P = rng.normal(size=(50, 3))
    corr = np.column_stack([np.arange(50), np.arange(50)])
    axes = sum(information_point_to_plane(P, np.tile(e, (50, 1)), corr) for e in np.eye(3))
    assert np.allclose(axes, information_from_correspondences(P, corr), atol=1e-9)
    flat = np.column_stack([rng.uniform(-1, 1, (200, 2)), np.zeros(200)])
    I = information_point_to_plane(flat, np.tile([0.0, 0.0, 1.0], (200, 1)), np.column_stack([np.arange(200)] * 2))
    null = np.eye(6)[[2, 3, 4]]  # turn about z, translation along x and y
    assert np.abs(null @ I @ null.T).max() < 1e-12 and np.linalg.matrix_rank(I) == 3


def test_measured_weights_keep_a_slide_along_a_plane_out_of_the_poses():
    """Two views of a plate 0.5 m away whose pair result slid 6 mm along it (what noisy far points
    do to ICP on a plane): with the measured (point-to-plane) weights the refined poses keep the
    input's in-plane position (the pair says nothing there); Open3D's point-to-point information,
    isotropic in translation, takes most of the slide into the poses."""
    import open3d as o3d

    from peghole.config import ReconstructConfig
    from peghole.perception.reconstruct import optimise_graph, prepare_view, register_pair

    g = np.linspace(-0.2, 0.2, 80)
    X, Y = np.meshgrid(g, g)
    plate = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, 0.5)])  # camera frame, facing the camera
    T_in = [np.eye(4), spatial.transform_from(p=[0.02, 0.0, 0.0])]
    clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(spatial.apply(spatial.invert(T), plate)))
              for T in T_in]
    cfg = ReconstructConfig(voxel_m=0.01, icp_max_corr_m=(0.02,), robot_sigma_m=0.005, robot_sigma_deg=1.0,
                            edge_weight="measured")
    views = [prepare_view(c, cfg) for c in clouds]
    moved = {}
    for weight in ("measured", "constant"):  # the weight decides which information the pair carries
        cfg_w = cfg.model_copy(update={"edge_weight": weight, "icp_noise_m": 0.01})
        pair = register_pair(0, 1, views, T_in, cfg_w)
        pair.T = pair.T @ spatial.transform_from(p=[0.006, 0.0, 0.0])  # slid along the plate
        T_out, _, _ = optimise_graph([pair], T_in, cfg_w)
        moved[weight] = abs((spatial.invert(T_out[0]) @ T_out[1])[0, 3] - 0.02)
    assert moved["measured"] < 0.3e-3, moved  # measured 0 mm
    assert moved["constant"] > 2e-3, moved  # measured ~6 mm
