"""The speed work changes no number: the fast paths give the same bits as the ones they replace."""

import numpy as np
import pytest

from peghole.control.linalg import solve


def test_solve_is_bit_identical_to_numpy_on_damped_jacobian_systems():
    rng = np.random.default_rng(3)
    for _ in range(200):
        J = rng.normal(size=(6, 7))
        A = J @ J.T + 1e-6 * np.eye(6)
        b = rng.normal(size=6)
        assert np.array_equal(solve(A, b), np.linalg.solve(A, b))
    A3 = rng.normal(size=(3, 3))
    assert np.array_equal(solve(A3, np.ones(3)), np.linalg.solve(A3, np.ones(3)))


def test_solve_refuses_a_singular_system_like_numpy():
    with pytest.raises(np.linalg.LinAlgError):
        solve(np.zeros((6, 6)), np.ones(6))


def test_solve_keeps_numpys_answer_for_other_inputs():
    A = np.array([[2, 0], [0, 4]])  # integers: numpy's own path
    assert np.array_equal(solve(A, np.array([2, 4])), [1.0, 1.0])


def test_observer_fast_path_equals_the_checked_update():
    from peghole.control.observer import MomentumObserver
    from peghole.robots import Q_HOME, FR3Model

    model = FR3Model()
    rng = np.random.default_rng(0)
    a, b = MomentumObserver(model, 1e-3), MomentumObserver(model, 1e-3)
    a.reset(Q_HOME, np.zeros(7))
    b.reset(Q_HOME, np.zeros(7))
    for _ in range(20):
        q, dq, tau = Q_HOME + rng.normal(0, 0.01, 7), rng.normal(0, 0.1, 7), rng.normal(0, 1.0, 7)
        assert np.array_equal(a.update(q, dq, tau), b._update(q, dq, tau))
    with pytest.raises(Exception, match="tau_measured"):
        a.update(Q_HOME, np.zeros(7), np.zeros(6))


def test_height_map_by_open3d_is_trimesh_ray_casting_bit_for_bit():
    """Open3D picks the triangle, trimesh's own formula and test give the height: the plate's
    height map equals trimesh's ray cast exactly, outline and holes included."""
    from peghole.cad import load_workpiece
    from peghole.sim.scene import top_surface

    wp = load_workpiece("plate")
    cell = 0.002
    xs, ys, H = top_surface(wp, cell)
    mesh = wp.mesh
    lo, hi = mesh.bounds
    X, Y = np.meshgrid(xs, ys)
    origins = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, hi[2] + 0.01)])
    loc, idx, _ = mesh.ray.intersects_location(origins, np.tile([0.0, 0.0, -1.0], (len(origins), 1)),
                                               multiple_hits=False)
    ref = np.full(X.size, lo[2])
    ref[idx] = loc[:, 2]
    assert np.array_equal(H, ref.reshape(X.shape))
    assert (H > lo[2] + 1e-3).sum() > 1000 and (H == lo[2]).sum() > 100  # the part, and around it
    H[0, 0] = 1.0  # the caller's copy: the cache is not changed
    assert top_surface(wp, cell)[2][0, 0] == lo[2]


def test_height_maps_stay_bounded_when_every_trial_fabricates_its_part():
    """A campaign fabricates a new part per trial: the height-map cache keeps at most 16 maps, and
    a map asked again after the cache was cleared is the same map."""
    from peghole.cad import load_workpiece
    from peghole.sim import scene
    from peghole.sim.randomize import fabricate

    wp = load_workpiece("plate")
    first = scene.top_surface(wp, 0.004)[2]
    rng = np.random.default_rng(0)
    for _ in range(20):
        scene.top_surface(fabricate(wp, rng, 0.0015), 0.004)
        assert len(scene._HEIGHT_CACHE) <= 16
    assert np.array_equal(scene.top_surface(wp, 0.004)[2], first)


def test_model_grid_is_built_once_per_model_cloud_and_fpfh_only_for_ransac():
    import open3d as o3d

    from peghole.perception import localize as L

    rng = np.random.default_rng(0)
    P = rng.uniform(-0.05, 0.05, (4000, 3)) * [1, 1, 0.01]
    model = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    model.normals = o3d.utility.Vector3dVector(np.tile([0.0, 0.0, 1.0], (len(P), 1)))
    a, feats = L._model_down(model, 0.01)
    b, feats_b = L._model_down(model, 0.01)
    assert a is b and feats is feats_b and feats == {}  # cached, and no FPFH until RANSAC asks
    ref = model.voxel_down_sample(0.01)
    ref.normalize_normals()
    assert np.array_equal(np.asarray(a.points), np.asarray(ref.points))
    assert np.array_equal(np.asarray(a.normals), np.asarray(ref.normals))
    other = o3d.geometry.PointCloud(model)
    assert L._model_down(other, 0.01)[0] is not a  # another cloud, another entry
