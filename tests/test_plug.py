"""Plug cell: workpieces, structured-light camera, SOR / SAC-IA / pose on a fixed scene, the
whole cycle."""

import numpy as np
import pytest

from peghole import spatial
from peghole.perception.plug_pose import PoseConfig, estimate_pose, sac_ia, statistical_outlier_removal, table_plane_in_camera
from peghole.perception.segment.dataset import render_sample
from peghole.perception.segment.scene import PlugSceneConfig
from peghole.sensors.camera import points_from_depth


def test_plug_workpieces_are_closed_and_annotated():
    from peghole.cad import load_workpiece

    b, a = load_workpiece("plug_b"), load_workpiece("plug_a")
    assert b.mesh.is_watertight and a.mesh.is_watertight
    bore = b.hole("bore")
    assert bore.diameter == pytest.approx(0.0195) and np.allclose(bore.axis, [0, 0, 1])
    # the bore is open: a point on the axis 5 mm below the entry is outside the material, and the key slot too
    assert not b.mesh.contains([[0, 0, bore.center[2] - 0.005], [0, 0.0105, bore.center[2] - 0.005]]).any()
    assert b.mesh.contains([[0, -0.0105, bore.center[2] - 0.005]]).all()  # no slot on the other side
    assert np.allclose(a.hole("mate").axis, [0, 0, -1])


def test_structured_light_noise_is_small_and_casts_projector_shadows():
    import trimesh

    from peghole.sensors.noise import DepthNoise
    from peghole.sensors.render import RaycastScene
    from peghole.sensors.structured_light import StructuredLightConfig, render_depth

    cfg = StructuredLightConfig()
    s = float(cfg.sigma_z(0.45))
    d435 = 0.45**2 * DepthNoise().sigma_disparity_px / (615.0 * DepthNoise().baseline_m)
    assert 2e-5 < s < 6e-5 and d435 > 10 * s
    rc = RaycastScene()
    floor = trimesh.creation.box((1.0, 1.0, 0.01))
    rc.add(floor.vertices, floor.faces, spatial.transform_from(p=[0, 0, -0.005]), "floor")
    tower = trimesh.creation.box((0.02, 0.02, 0.08))
    rc.add(tower.vertices, tower.faces, spatial.transform_from(p=[0, 0, 0.04]), "tower")
    T_world_cam = spatial.look_at([0, 0, 0.45], [0, 0, 0], up=[0, 1, 0])
    depth, gid = render_depth(rc, T_world_cam, cfg, np.random.default_rng(0), downsample=4)
    floor_px = (gid == 0) & (depth > 0)
    assert abs(np.std(depth[floor_px][:5000] - 0.45) - s) < 0.3 * s  # flat floor facing the camera
    # the projector (at +x of the camera) leaves a shadow of the tower on the floor on the camera's -x side
    K = cfg.intrinsics(4)
    row = depth[int(K.cy)]
    u_tower = np.nonzero(gid[int(K.cy)] == 1)[0]
    left = row[u_tower.min() - 25:u_tower.min()]
    right = row[u_tower.max() + 1:u_tower.max() + 26]
    assert (left == 0).mean() > 0.5 and (right == 0).mean() < 0.1


def test_statistical_outlier_removal_eq5():
    rng = np.random.default_rng(0)
    pts = np.vstack([rng.normal(scale=0.01, size=(500, 3)), [[0.2, 0.2, 0.2]]])
    keep = statistical_outlier_removal(pts, 10, 2.0)
    assert not keep[-1] and keep[:-1].mean() > 0.9
    blob = pts[:-1]
    both = statistical_outlier_removal(blob, 10, 1.0, two_sided=True)
    upper = statistical_outlier_removal(blob, 10, 1.0)
    assert both.sum() < upper.sum()  # the lower bound of eq. 5 drops the densest points too
    dense = np.linalg.norm(blob, axis=1) < 0.005  # near the blob's centre
    assert both[dense].mean() < upper[dense].mean()


def test_sac_ia_recovers_a_known_transform():
    from peghole.perception.plug_pose import _model, _normals_and_fpfh

    cfg = PoseConfig()
    _, coarse_m, feat_m, _ = _model("plug_b", cfg.model_points, cfg.voxel_m, cfg.fpfh_radius_m, cfg.normal_radius_m)
    P = np.asarray(coarse_m.points)
    T_true = spatial.transform_from_rotvec([0.3, -0.2, 1.0], [0.01, 0.02, 0.4])  # part -> "camera"
    Q = spatial.apply(T_true, P)
    from peghole.perception.plug_pose import _pcd

    q = _pcd(Q, spatial.rotate(T_true, np.asarray(coarse_m.normals)))
    feat_q, _ = _normals_and_fpfh(q, cfg)
    T, _ = sac_ia(Q, feat_q, P, feat_m, cfg, np.random.default_rng(0), top=1)
    t, r = spatial.pose_error(spatial.invert(T_true), T[0])
    assert t < 0.003 and np.degrees(r) < 5.0


@pytest.fixture(scope="module")
def fixed_scene():
    cfg = PlugSceneConfig()
    depth, label, T_cam_part, _ = render_sample(cfg, 0, 450, 1)
    return cfg, depth, label, T_cam_part


@pytest.mark.slow
def test_segmentation_and_pose_recover_the_known_pose(fixed_scene):
    pytest.importorskip("torch")
    from peghole.perception.segment.metrics import confusion, dice
    from peghole.perception.segment.predict import load_segmenter, segment_full

    cfg, depth, label, T_cam_part = fixed_scene
    mask = segment_full(load_segmenter("attention_unet"), depth, 8)  # the shipped model
    assert dice(*confusion(mask, label > 0)) > 0.85  # full resolution: the 8x8 blocks miss the rim band
    pts, idx = points_from_depth(depth, cfg.camera.intrinsics())
    for method in ("sac_ia", "ransac"):
        r = estimate_pose(pts[mask.ravel()[idx]], PoseConfig(method=method), table_plane_cam=table_plane_in_camera(cfg.T_base_cam()))
        t, a = spatial.pose_error(T_cam_part, r.T_cam_part)
        assert t < 0.5e-3 and np.degrees(a) < 0.5, (method, t, np.degrees(a))


@pytest.mark.slow
def test_plug_cycle_inserts_and_writes_its_run_folder(tmp_path):
    import json

    from peghole.cell.plug_job import PlugJob, run_plug

    rep = run_plug(PlugJob(seed=1, segmenter="geometric", calibration="error"), out=tmp_path)
    assert rep["pose_translation_error_mm"] < 0.5 and rep["hole_error_mm"] < 1.0
    assert rep["success"], rep["insertion"]["failure_reason"]
    assert rep["insertion"]["key_aligned"] and abs(rep["insertion"]["key_misalignment_deg"]) < 2.5  # keyed (issue #22)
    assert [p["phase"] for p in rep["insertion"]["timeline"]][-1] == "retract"
    assert json.loads((tmp_path / "report.json").read_text())["cell"] == "plug"
    import yaml

    job = PlugJob(**yaml.safe_load((tmp_path / "config.yaml").read_text()))  # the run folder's config loads back
    assert job.seed == 1 and job.segmenter == "geometric" and job.pose.method == "ransac"
