"""Perception: registration, reconstruction, localization, determinism and bad input."""

import numpy as np
import pytest

from peghole import spatial
from peghole.config import LocalizeConfig, LocalizeJob, PerceptionConfig, PoseError, ReconstructConfig
from peghole.errors import PegholeError, RegistrationError, SensorError
from peghole.perception.localize import model_cloud, register_to_cad
from peghole.perception.pipeline import localize, part_region
from peghole.perception.preprocess import preprocess_view
from peghole.perception.reconstruct import reconstruct
from peghole.sensors.camera import View
from peghole.sim.scan import nominal_pose, simulate_scan


def _job(workpiece="panel", shared=False) -> LocalizeJob:
    job = LocalizeJob()
    job.scene.workpiece = workpiece
    if not shared:  # perception alone: no hand-eye error shared by all views
        job.camera_pose.hand_eye = PoseError()
    return job


@pytest.fixture(scope="module")
def panel_scan(panel):
    job = _job()
    return job, simulate_scan(panel, job.scene, job.camera, job.scan, np.random.default_rng(7), pose_errors=job.camera_pose)


def test_registration_recovers_known_transform(panel):
    """A noisy, partial copy of the model moved by a known T comes back within 1 mm / 0.1 deg."""
    import open3d as o3d  # here, not at the top: collecting the suite need not load Open3D

    rng = np.random.default_rng(3)
    model = model_cloud(panel, 0.002)
    T_nom = nominal_pose(panel, _job().scene)
    T_base_part = spatial.transform_from(spatial.rotvec_to_matrix([0, 0, np.radians(14.0)]) @ T_nom[:3, :3],
                                         T_nom[:3, 3] + [0.09, -0.11, 0.0])
    P = np.asarray(model.points)
    keep = P[:, 0] < 0.15  # the scan misses one end of the part
    pts = spatial.apply(T_base_part, P[keep]) + rng.normal(scale=0.0007, size=(keep.sum(), 3))
    scene = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    scene.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.012, max_nn=16))
    scene.orient_normals_to_align_with_direction([0.0, 0.0, 1.0])
    reg = register_to_cad(scene, model, T_nom, LocalizeConfig(), seed=0)
    dt, dr = spatial.pose_error(reg.T_base_part, T_base_part)
    assert dt < 1e-3 and np.degrees(dr) < 0.1
    assert reg.fitness > 0.9


@pytest.mark.slow
def test_reconstruction_aligns_views(panel, panel_scan):
    """The refined camera poses are closer to the truth than the robot's, and the merged cloud
    lies on the true part surface."""
    job, scan = panel_scan
    region = part_region(panel, scan.T_base_part_nominal, 0.15, 0.03, 0.0)
    clouds = [preprocess_view(v, region, 0.0, job.perception.preprocess, i) for i, v in enumerate(scan.views)]
    rec = reconstruct(clouds, [v.T_base_cam for v in scan.views], job.perception.reconstruct)
    probe = np.array([[0.0, 0.0, 0.5]])
    err = lambda Ts: np.mean([np.linalg.norm(spatial.apply(T, probe) - spatial.apply(Tt, probe))  # noqa: E731
                              for T, Tt in zip(Ts, scan.T_base_cam_true)])
    assert err(rec.T_base_cam) < 1.5e-3
    pts_part = spatial.apply(spatial.invert(scan.T_base_part_true), np.asarray(rec.cloud.points))
    d = scan.part_true.distance_to_surface(pts_part[::5])
    assert np.sqrt(np.mean(d**2)) < 2.0e-3 and np.median(d) < 1.0e-3
    # the seed's anchoring on view 0 alone inherits that view's error
    rec0 = reconstruct(clouds, [v.T_base_cam for v in scan.views], ReconstructConfig(anchor="view0"))
    assert err(rec.T_base_cam) < err(rec0.T_base_cam)


@pytest.mark.slow
def test_a_view_that_overlaps_no_neighbour_keeps_the_robots_pose(panel, panel_scan):
    """A view whose cloud shares nothing with its neighbours (moved 1 m off in its own frame): with
    every view tied to the robot's pose the pair is left out with a warning and that view keeps
    its input pose to within the robot's stated accuracy; the seed's anchoring on view 0 alone has
    nothing to hold it and refuses."""
    import open3d as o3d

    from peghole.perception.scan_guard import ScanWarning

    job, scan = panel_scan
    region = part_region(panel, scan.T_base_part_nominal, 0.15, 0.03, 0.0)
    clouds = [preprocess_view(v, region, 0.0, job.perception.preprocess, i) for i, v in enumerate(scan.views)]
    k = len(clouds) // 2
    clouds[k] = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(clouds[k].points) + [1.0, 0.0, 0.0]))
    T_in = [v.T_base_cam for v in scan.views]
    with pytest.warns(ScanWarning, match="do not overlap"):
        rec = reconstruct(clouds, T_in, job.perception.reconstruct)
    dt, dr = spatial.pose_error(rec.T_base_cam[k], T_in[k])
    cfg = job.perception.reconstruct
    assert dt < 3 * cfg.robot_sigma_m and np.degrees(dr) < 3 * cfg.robot_sigma_deg, (dt, np.degrees(dr))
    with pytest.raises(RegistrationError, match="do not overlap"):
        reconstruct(clouds, T_in, ReconstructConfig(anchor="view0"))


@pytest.mark.slow
@pytest.mark.parametrize("workpiece,seed", [("panel", 1), ("panel", 2), ("plate", 1)])
def test_localization_finds_every_hole(request, workpiece, seed):
    wp = request.getfixturevalue(workpiece)
    job = _job(workpiece)
    scan = simulate_scan(wp, job.scene, job.camera, job.scan, np.random.default_rng(seed), pose_errors=job.camera_pose)
    res = localize(scan.views, wp, scan.T_base_part_nominal, 0.0, job.perception, seed).require_all()
    truth = {h.name: h for h in scan.holes_true}
    errors = [np.linalg.norm(h.hole.center - truth[h.name].center) for h in res.holes]
    axes = [np.degrees(spatial.angle_between(h.hole.axis, truth[h.name].axis)) for h in res.holes]
    assert max(errors) < 2.5e-3 and np.mean(errors) < 1.5e-3, errors
    assert max(axes) < 0.3
    assert sum(h.source == "rim" for h in res.holes) >= 2  # holes are measured, not only transferred


@pytest.mark.slow
def test_same_seed_same_holes(panel, panel_scan):
    job, scan = panel_scan
    a = localize(scan.views, panel, scan.T_base_part_nominal, 0.0, job.perception, seed=5)
    b = localize(scan.views, panel, scan.T_base_part_nominal, 0.0, job.perception, seed=5)
    # Open3D's multithreaded reductions may change the last bits; everything else is seeded.
    for ha, hb in zip(a.holes, b.holes):
        assert ha.source == hb.source and ha.n_views == hb.n_views
        assert np.allclose(ha.hole.center, hb.hole.center, rtol=0, atol=1e-9)
        assert np.allclose(ha.hole.axis, hb.hole.axis, rtol=0, atol=1e-9)
    assert np.allclose(a.T_base_part, b.T_base_part, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_empty_and_invalid_views_are_refused(panel, panel_scan):
    job, scan = panel_scan
    T_nom = scan.T_base_part_nominal
    with pytest.raises(SensorError, match="no views"):
        localize([], panel, T_nom, 0.0, job.perception)
    K, T = scan.views[0].K, scan.views[0].T_base_cam
    nan_views = [View(np.full((K.height, K.width), np.nan), K, T) for _ in range(4)]
    with pytest.raises(SensorError, match="NaN"):
        localize(nan_views, panel, T_nom, 0.0, job.perception)
    zero_views = [View(np.zeros((K.height, K.width)), K, T) for _ in range(4)]
    with pytest.raises(SensorError, match="no valid pixel"):
        localize(zero_views, panel, T_nom, 0.0, job.perception)


@pytest.mark.slow
def test_part_outside_every_view_is_refused(panel, panel_scan):
    job, scan = panel_scan
    far = scan.T_base_part_nominal.copy()
    far[1, 3] += 1.0  # the cell believes the part lies a metre away from where it was scanned
    with pytest.raises(SensorError, match="not in this view"):
        localize(scan.views, panel, far, 0.0, job.perception)


@pytest.mark.slow
def test_wrong_workpiece_does_not_converge(plate, panel_scan):
    job, scan = panel_scan
    with pytest.raises(RegistrationError):
        localize(scan.views, plate, scan.T_base_part_nominal, 0.0, job.perception)


@pytest.mark.slow
def test_hole_outside_scan_is_reported_not_localized(panel):
    """Views that miss one end of the part: that hole is reported, the others still returned."""
    job = _job()
    job.scan.arc_deg = 20.0
    scan = simulate_scan(panel, job.scene, job.camera, job.scan, np.random.default_rng(4), pose_errors=job.camera_pose)
    for v in scan.views:  # blank the image columns that see h3's end of the part (x > 0.06 m in the part)
        from peghole.sensors.camera import points_from_depth

        p_cam, idx = points_from_depth(v.depth, v.K)
        p_part = spatial.apply(spatial.invert(scan.T_base_part_true) @ v.T_base_cam, p_cam)
        flat = v.depth.reshape(-1)
        flat[idx[p_part[:, 0] > 0.06]] = 0.0
    res = localize(scan.views, panel, scan.T_base_part_nominal, 0.0, job.perception, 0)
    status = {h.name: h for h in res.holes}
    assert not status["h3"].localized and "no points" in status["h3"].note
    assert status["h1"].localized and status["h2"].localized
    with pytest.raises(PegholeError, match="h3"):
        res.require_all()


def test_perception_config_rejects_unknown_keys():
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        PerceptionConfig.model_validate({"preprocess": {"voxel": 0.004}})


@pytest.mark.slow
def test_one_bad_view_is_skipped_not_fatal(panel, panel_scan):
    """Leveling and preprocessing both skip a view without data; the others still localize."""
    job, scan = panel_scan
    views = list(scan.views)
    views[3] = View(np.full_like(views[3].depth, np.nan), views[3].K, views[3].T_base_cam)
    res = localize(views, panel, scan.T_base_part_nominal, 0.0, job.perception, seed=5).require_all()
    assert res.used_views == [0, 1, 2, 4, 5, 6, 7]
    truth = {h.name: h for h in scan.holes_true}
    assert max(np.linalg.norm(h.hole.center - truth[h.name].center) for h in res.holes) < 2.5e-3
