"""Real data (issue #9): the SICK table scan with the V2D63x housing, and recorded-scan input.

The SICK data lives in ../shared/data/real/sick_pointcloud_matching beside the repository;
without it those tests skip. The crop box is the vendor's (260 x 360 x 200 mm at (0, 120, 400)).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from peghole import spatial
from peghole.errors import SensorError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "sick_pointcloud_matching"
VENDOR_ROI_MM = (-130.0, 130.0, -60.0, 300.0, 300.0, 500.0)
needs_sick = pytest.mark.skipif(not (DATA / "data.ply").is_file(),
                                reason=f"SICK data set not found at {DATA} (../shared beside the repository)")


@pytest.fixture(scope="module")
def sick():
    from peghole.perception.cloud_io import load_mesh_file, read_scan

    scan = read_scan(DATA / "data.ply", "mm")
    V, F, _ = load_mesh_file(DATA / "V2D63xModel.ply")
    return scan.points, V, F


@pytest.fixture(scope="module")
def cli_report(tmp_path_factory):
    """`peghole localize --cloud ... --json` on the SICK scan in the vendor's crop, seed 0: every
    check passes but a rival pose explains the scan as well, so the verdict is ambiguous (exit 1)."""
    from typer.testing import CliRunner

    from peghole.cli import app

    out = tmp_path_factory.mktemp("sick") / "result.json"
    r = CliRunner().invoke(app, ["localize", "--cloud", str(DATA / "data.ply"), "--units", "mm",
                                 "--workpiece", str(DATA / "V2D63xModel.ply"), "--save", str(out.parent / "run"),
                                 "--roi", ",".join(str(v) for v in VENDOR_ROI_MM), "--seed", "0", "--json", str(out)])
    assert r.exit_code == 1 and "ambiguous" in r.output, r.output
    return json.loads(out.read_text()) | {"_run": str(out.parent / "run")}


@pytest.mark.slow
@needs_sick
def test_save_writes_the_run_folder_and_refuses_to_overwrite_it(cli_report):
    """`--save` in file mode: the scan as matched (its own units, mm), the CAD at the found pose in
    the same frame, the effective config and the report, marked complete; a second run into the
    folder is refused before any work unless --force."""
    import open3d as o3d
    import yaml
    from typer.testing import CliRunner

    from peghole.cli import app
    from peghole.perception.cloud_io import load_mesh_file

    run = Path(cli_report["_run"])
    assert sorted(p.name for p in run.iterdir()) == ["COMPLETE", "cad_at_estimated_pose.ply", "config.yaml",
                                                     "result.json", "scan.ply"]
    scan = np.asarray(o3d.io.read_point_cloud(str(run / "scan.ply")).points)
    assert len(scan) > 1000 and 100 < np.abs(scan).max() < 5000  # millimetres, as the recording
    V, _, _ = load_mesh_file(DATA / "V2D63xModel.ply")
    cad = np.asarray(o3d.io.read_triangle_mesh(str(run / "cad_at_estimated_pose.ply")).vertices)
    assert np.allclose(cad * 1e-3, spatial.apply(np.asarray(cli_report["T_scan_part"]), V), atol=1e-6)
    assert json.loads((run / "result.json").read_text())["T_scan_part"] == cli_report["T_scan_part"]
    assert yaml.safe_load((run / "config.yaml").read_text())["units"] == "mm"
    r = CliRunner().invoke(app, ["localize", "--cloud", str(DATA / "data.ply"), "--units", "mm",
                                 "--workpiece", str(DATA / "V2D63xModel.ply"), "--save", str(run)])
    said = " ".join(r.output.split())
    assert r.exit_code == 2 and "already holds a complete run" in said and "--force" in said


def _match(points, V, F, seed):
    from peghole.perception.scene_match import SceneMatchConfig, find_model

    cfg = SceneMatchConfig(roi_m=tuple(v * 1e-3 for v in VENDOR_ROI_MM))
    return find_model(points, V, F, cfg, np.random.default_rng(seed))


@pytest.mark.slow
@needs_sick
def test_housing_pose_passes_every_check_but_a_rival_is_as_good(cli_report):
    """The best pose passes support, RMS, overlap and free space, but a pose tens of mm and tens of
    degrees away scores within min_margin (0.05): the scan does not pin the housing, so it is
    reported ambiguous, with the margin, and not accepted."""
    r = cli_report
    assert not r["found"] and r["ambiguous"] and r["verdict"].startswith("ambiguous"), r["verdict"]
    ru = r["runner_up"]
    assert r["margin"] == ru["score_margin"] and ru["score_margin"] < 0.05
    assert ru["distance_mm"] > 15 or ru["angle_deg"] > 15
    assert r["support"] >= 0.75  # most scan points in the housing's region lie on the model
    assert r["rmse_mm"] < 3.0  # scan noise is ~2 mm
    assert r["overlap"] >= 0.45  # the visible side is covered (the table hides its lower band)
    assert r["free_space"] <= 0.1
    assert r["region_points"] >= 100
    # The housing lies on the table: its centre 10-40 mm above the fitted plane.
    plane = np.array(r["scene"]["plane"])
    h = np.asarray(r["part_centre_m"]) @ plane[:3] + plane[3]
    assert 0.010 < h < 0.040
    assert abs(r["scene"]["spacing_mm"] - 5.2) < 0.5  # the scan's point spacing (real ToF, ~0.7 m away)
    assert r["holes"] == []  # a bare mesh: pose only


@pytest.mark.slow
@needs_sick
def test_same_pose_for_three_seeds(sick, cli_report):
    """Seeds 1 and 2 (in-process) give the CLI's seed-0 pose. With a support plane the hypothesis
    grid is fixed and the ICP deterministic, so this holds by construction; it guards against
    randomness creeping back in (a random grid phase or Open3D's ICP made the winner jump 2-5 cm
    between runs on this ambiguous scan)."""
    points, V, F = sick
    T0 = np.asarray(cli_report["T_scan_part"])
    centre = 0.5 * (V.min(0) + V.max(0))
    from peghole.perception.scene_match import pose_difference

    for seed in (1, 2):
        r = _match(points, V, F, seed)
        assert r.ambiguous and not r.found, r.verdict
        dt, dr = pose_difference(T0, r.T_scene_model, centre)
        assert dt < 1e-3 and dr < 1.0, (seed, dt, dr)


@pytest.mark.slow
@needs_sick
def test_housing_found_without_a_roi_on_its_own_support_surface(sick, cli_report):
    """No --roi (issue #16): the housing rests on a box 30 cm above the floor, not on the scan's
    dominant plane. The support surfaces are searched (perception.scene_regions): the best pose
    lies on the box, in the vendor's crop, within the scan's ambiguity of the cropped result, and
    is reported ambiguous like it. With min_margin 0 (accept the better of rival poses) it is
    found, every check passing."""
    from peghole.perception.scene_match import SceneMatchConfig, pose_difference
    from peghole.perception.scene_regions import find_model_anywhere

    points, V, F = sick
    centre = 0.5 * (V.min(0) + V.max(0))
    r = find_model_anywhere(points, V, F, SceneMatchConfig(min_margin=0.0), 0)
    assert r.found and not r.ambiguous, r.verdict
    assert r.support >= 0.75 and r.overlap >= 0.45 and r.free_space <= 0.15
    c = spatial.apply(r.T_scene_model, centre[None])[0] * 1e3
    lo, hi = np.array(VENDOR_ROI_MM[0::2]), np.array(VENDOR_ROI_MM[1::2])
    assert np.all(c > lo) and np.all(c < hi), c
    dt, _ = pose_difference(np.asarray(cli_report["T_scan_part"]), r.T_scene_model, centre)
    assert dt < 0.06, dt  # the cropped result's rival lies 43 mm away: one basin of this scan
    assert r.scene["search"] == "around a support-surface candidate" and r.scene["candidates_found"] == 1


@pytest.mark.slow
@needs_sick
@pytest.mark.parametrize("wrong", ["scaled_1.5", "plate"])
def test_wrong_model_is_not_found(sick, wrong):
    points, V, F = sick
    if wrong == "plate":
        from peghole.cad import load_workpiece

        w = load_workpiece("plate")
        V, F = np.asarray(w.mesh.vertices), np.asarray(w.mesh.faces)
    else:
        V = V * 1.5
    r = _match(points, V, F, 0)
    assert not r.found
    assert r.verdict.startswith("not found")
    assert r.overlap < 0.45 or r.support < 0.75


# --------------------------------------------------------------------------- recorded-scan input


EYES = ([0.05, -0.08, 0.45], [-0.10, 0.06, 0.42], [0.12, 0.08, 0.43])


def _plate_depth_scene(tmp_path, eyes=EYES[:1]):
    """Noise-free depth PNGs (uint16, mm) of the built-in plate on a table seen from ``eyes``,
    the intrinsics YAML, and T_world_part, [T_world_cam] (the world frame is the table's)."""
    import cv2
    import trimesh
    import yaml

    from peghole.cad import load_workpiece
    from peghole.sensors.camera import Intrinsics
    from peghole.sensors.render import RaycastScene

    plate = load_workpiece("plate")
    table = trimesh.creation.box((0.6, 0.6, 0.02), spatial.transform_from(p=[0, 0, -0.01]))
    T_world_part = spatial.transform_from(spatial.rotvec_to_matrix([0, 0, np.radians(25)]), [0.02, -0.01, 0.012])
    scene = RaycastScene()
    scene.add(table.vertices, table.faces, np.eye(4), "table")
    scene.add(plate.mesh.vertices, plate.mesh.faces, T_world_part, "plate")
    K = Intrinsics.from_fov(200, 150, 55.0)
    (tmp_path / "camera.yaml").write_text(yaml.safe_dump({"width": K.width, "height": K.height, "fx": float(K.fx),
                                                          "fy": float(K.fy), "cx": float(K.cx), "cy": float(K.cy)}))
    T_cams, pngs = [], []
    for i, eye in enumerate(eyes):
        T_world_cam = spatial.look_at(eye, [0.0, 0.0, 0.0], up=(0, 1, 0))
        depth, _, _ = scene.render(T_world_cam, K)
        png = tmp_path / f"depth_{i}.png"
        cv2.imwrite(str(png), np.where(np.isfinite(depth), np.round(depth * 1e3), 0).astype(np.uint16))
        T_cams.append(T_world_cam)
        pngs.append(png)
    return plate, pngs, tmp_path / "camera.yaml", T_world_part, T_cams, K, depth


def test_depth_png_round_trip_and_errors(tmp_path):
    from peghole.perception.cloud_io import read_intrinsics, read_scan, read_views

    _, (png,), cam, _, _, K, depth = _plate_depth_scene(tmp_path)
    s = read_scan(png, "mm", cam)
    assert np.allclose(s.origin, 0.0) and s.depth is not None
    assert read_intrinsics(cam) == K
    valid = np.isfinite(depth)
    assert len(s.points) == valid.sum()
    assert abs(np.median(s.points[:, 2]) - np.median(depth[valid])) < 1e-3  # 1 mm counts
    np.save(tmp_path / "cloud.npy", s.points * 1e3)
    assert np.allclose(read_scan(tmp_path / "cloud.npy", "mm").points, s.points)
    with pytest.raises(SensorError, match="intrinsics"):
        read_scan(png, "mm")
    with pytest.raises(SensorError, match="units"):
        read_scan(png, "inch", cam)
    with pytest.raises(SensorError, match="not found"):
        read_scan(tmp_path / "missing.ply", "m")
    with pytest.raises(SensorError, match="poses.yaml"):
        read_views(tmp_path)


@pytest.mark.slow
def test_localize_depth_png_with_holes(tmp_path):
    """One depth PNG + intrinsics, the plate YAML-free built-in: found at its true pose (camera
    frame), its three holes transferred (one view: the rim fit needs two, so source 'cad')."""
    from peghole.cell.localize_file_job import FileLocalizeJob, run_localize_file
    from peghole.perception.scene_match import SceneMatchConfig, pose_difference

    plate, (png,), cam, T_world_part, (T_world_cam,), _, _ = _plate_depth_scene(tmp_path)
    T_cam_part = spatial.invert(T_world_cam) @ T_world_part
    job = FileLocalizeJob(workpiece="plate", cloud=png, intrinsics=cam, units="mm",
                          match=SceneMatchConfig(plane_threshold_m=0.004))
    rep = run_localize_file(job)
    assert rep["found"], rep["verdict"]
    dt, dr = pose_difference(T_cam_part, np.asarray(rep["T_scan_part"]), plate.mesh.bounds.mean(0))
    assert dt < 0.002 and dr < 1.0, (dt, dr)
    assert rep["support"] > 0.9 and rep["overlap"] > 0.8
    assert [h["name"] for h in rep["holes"]] == [h.name for h in plate.holes]
    for h, truth in zip(rep["holes"], plate.holes):
        assert np.linalg.norm(np.asarray(h["center_m"]) - spatial.apply(T_cam_part, truth.center[None])[0]) < 0.002
        assert h["source"] == "cad"


@pytest.mark.slow
def test_localize_views_folder_reconstructs_and_measures_rims(tmp_path):
    """`--views DIR`: three depth views with poses.yaml (one pose off by 1.5 mm / 0.3 deg, as a
    robot's would be) go through the multiway reconstruction; the plate is found in the base
    frame and its holes are measured on their rims."""
    import yaml

    from peghole.cell.localize_file_job import FileLocalizeJob, run_localize_file
    from peghole.perception.scene_match import SceneMatchConfig, pose_difference

    plate, pngs, cam, T_world_part, T_cams, _, _ = _plate_depth_scene(tmp_path, EYES)
    believed = list(T_cams)
    believed[1] = spatial.transform_from_rotvec(np.radians([0.3, 0.0, 0.0]), [0.0015, 0.0, 0.0]) @ T_cams[1]
    (tmp_path / "poses.yaml").write_text(yaml.safe_dump(
        {"units": "mm", "intrinsics": cam.name,
         "views": [{"cloud": p.name, "T_base_cam": T.tolist()} for p, T in zip(pngs, believed)]}))
    job = FileLocalizeJob(workpiece="plate", views=tmp_path, match=SceneMatchConfig(plane_threshold_m=0.004))
    rep = run_localize_file(job, save=tmp_path / "run")
    assert rep["found"], rep["verdict"]
    assert rep["units"] == "mm" and "3 views" in rep["scan"]
    # --save: the refined poses come out as a poses.yaml that --views reads back, the CAD at the
    # found pose over the scan as matched, the effective config and the report
    from peghole.perception.cloud_io import read_views

    scans, units = read_views(tmp_path / "run")
    assert units == "mm" and len(scans) == 3
    for s, T in zip(scans, rep["T_base_cam_refined"]):
        assert np.allclose(s.T_base_cam, T, atol=1e-9)
    import open3d as o3d

    cad = np.asarray(o3d.io.read_triangle_mesh(str(tmp_path / "run" / "cad_at_estimated_pose.ply")).vertices)
    assert np.allclose(cad * 1e-3, spatial.apply(np.asarray(rep["T_scan_part"]), plate.mesh.vertices), atol=1e-6)
    assert len(o3d.io.read_point_cloud(str(tmp_path / "run" / "scan.ply")).points) > 1000
    assert yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["workpiece"] == "plate"
    dt, dr = pose_difference(T_world_part, np.asarray(rep["T_scan_part"]), plate.mesh.bounds.mean(0))
    assert dt < 0.002 and dr < 1.0, (dt, dr)
    for h, truth in zip(rep["holes"], plate.holes):
        assert np.linalg.norm(np.asarray(h["center_m"]) - spatial.apply(T_world_part, truth.center[None])[0]) < 0.002
    assert any(h["source"] == "rim" for h in rep["holes"]), [h["note"] for h in rep["holes"]]
