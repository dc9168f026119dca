"""The registration toolkit (peghole.perception.registration): known transforms and planes
recovered within stated tolerances."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from peghole import spatial
from peghole.errors import SensorError
from peghole.perception import registration as reg


@pytest.fixture(scope="module")
def plate_samples():
    """The plate's surface sampled at ~1.5 mm with normals (part frame, metres)."""
    import open3d as o3d

    from peghole.cad import load_workpiece

    mesh = load_workpiece("plate").mesh
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces))
    m.compute_triangle_normals()
    o3d.utility.random.seed(0)
    pcd = m.sample_points_uniformly(60000, use_triangle_normal=True).voxel_down_sample(0.0015)
    pcd.normalize_normals()
    return np.asarray(pcd.points), np.asarray(pcd.normals)


def _cloud(P, N=None):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    if N is not None:
        pcd.normals = o3d.utility.Vector3dVector(N)
    return pcd


@pytest.mark.parametrize("seed", [0, 1])
def test_fpfh_ransac_then_icp_recover_a_random_transform(plate_samples, seed):
    """A sampled mesh moved by a random rotation (any axis and angle) and 0.3 m, with 0.2 mm of
    noise: FPFH + RANSAC finds the basin, both point-to-plane ICPs land within 1 mm / 0.2 deg."""
    P, N = plate_samples
    rng = np.random.default_rng(seed)
    T_scene_part = spatial.transform_from(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-0.3, 0.3, 3))
    S = spatial.apply(T_scene_part, P) + rng.normal(scale=0.0002, size=P.shape)
    v = 0.004
    src, fs = reg.voxel_fpfh(_cloud(S, spatial.rotate(T_scene_part, N)), v, 5 * v)
    dst, fd = reg.voxel_fpfh(_cloud(P, N), v, 5 * v)
    g = reg.ransac_on_features(src, dst, fs, fd, 1.5 * v, 100000, 0.999, mutual_filter=True, seed=seed)
    T_part_scene_true = spatial.invert(T_scene_part)
    off = np.linalg.norm(spatial.apply(np.asarray(g.transformation) @ T_scene_part, P.mean(0)[None]) - P.mean(0))
    assert off < 0.005 and np.degrees(spatial.pose_error(np.asarray(g.transformation), T_part_scene_true)[1]) < 5.0  # the basin
    r = reg.icp_point_to_plane_o3d(_cloud(S), _cloud(P, N), g.transformation, (3 * v, 0.002), 50)
    dt, dr = spatial.pose_error(np.asarray(r.transformation), T_part_scene_true)
    assert dt < 0.001 and np.degrees(dr) < 0.2, (dt, np.degrees(dr))
    X = reg.icp_point_to_plane_repeatable(S, P, N, cKDTree(P), np.asarray(g.transformation), 3 * v, "tukey",
                                          3 * v, 50)
    dt, dr = spatial.pose_error(X, T_part_scene_true)
    assert dt < 0.001 and np.degrees(dr) < 0.2, (dt, np.degrees(dr))
    X2 = reg.icp_point_to_plane_repeatable(S, P, N, cKDTree(P), np.asarray(g.transformation), 3 * v, "tukey",
                                           3 * v, 50)
    assert np.array_equal(X, X2)  # bit-for-bit repeatable
    r = reg.icp_o3d(_cloud(S), _cloud(P, N), np.asarray(g.transformation), 2 * v, 50, 1e-8, point_to_plane=True)
    dt, dr = spatial.pose_error(np.asarray(r.transformation), T_part_scene_true)
    assert dt < 0.001 and np.degrees(dr) < 0.2, (dt, np.degrees(dr))


def test_kabsch_recovers_a_transform_exactly():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(4, 10, 3))
    T = np.stack([spatial.transform_from(Rotation.random(random_state=k).as_matrix(), rng.normal(size=3)) for k in range(4)])
    B = np.einsum("mij,mkj->mki", T[:, :3, :3], A) + T[:, None, :3, 3]
    np.testing.assert_allclose(reg.kabsch_batch(A, B), T, atol=1e-12)
    np.testing.assert_allclose(reg.kabsch(A[0], B[0]), T[0], atol=1e-12)
    # a reflection is never returned: a mirrored set gets a proper rotation
    assert np.linalg.det(reg.kabsch(A[0], A[0] * [1, 1, -1])[:3, :3]) == pytest.approx(1.0)


def _plane_points(rng, n, d, count=3000, noise=0.0005, outliers=600):
    F = spatial.frame_from_axis(n)
    uv = rng.uniform(-0.3, 0.3, (count, 2))
    P = spatial.apply(F, np.column_stack([uv, rng.normal(scale=noise, size=count)])) - d * n
    return np.vstack([P, rng.uniform(-0.3, 0.3, (outliers, 3)) + [0, 0, 0.1]])


def test_plane_fits_recover_a_known_plane():
    """A 0.6 m square plane tilted 20 deg, 0.5 mm noise, 17 % outliers above it: RANSAC (numpy
    and Open3D) within 0.2 deg and 0.3 mm, the inliers found; the least-squares fit of the
    inliers alone as close."""
    rng = np.random.default_rng(4)
    n = Rotation.from_rotvec([np.radians(20), 0.0, 0.0]).apply([0.0, 0.0, 1.0])
    d = -0.05  # n.p + d = 0
    P = _plane_points(rng, n, d)
    truth = np.zeros(len(P), bool)
    truth[:3000] = True

    def check(plane):
        plane = plane * np.sign(plane[:3] @ n)
        assert np.degrees(spatial.angle_between(plane[:3], n)) < 0.2
        assert abs(plane[3] - d) < 0.0003

    plane, inl = reg.fit_plane_ransac(P, 0.002, 200, np.random.default_rng(0))
    check(plane)
    assert (inl & truth).sum() > 0.99 * 3000 and (inl & ~truth).sum() < 30
    plane2, _ = reg.fit_plane_ransac(P, 0.002, 200, np.random.default_rng(0))
    assert np.array_equal(plane, plane2)  # repeatable for a seed
    plane, idx = reg.fit_plane_o3d(P, 0.002, 500, 0)
    check(plane)
    assert len(idx) > 0.99 * 3000
    normal, centroid = reg.fit_plane_lsq(P[:3000])
    check(np.append(normal, -normal @ centroid))
    with pytest.raises(SensorError, match="fewer than 3"):
        reg.fit_plane_ransac(P[:2], 0.002, 10, np.random.default_rng(0))


def test_height_plane_ignores_what_stands_on_it():
    """z = 0.01 x - 0.02 y + 0.3 with a box standing on it: the Tukey fit started from the flat
    guess recovers the slope to 1e-4 and the offset to 0.1 mm; the box gets no weight."""
    rng = np.random.default_rng(6)
    xy = rng.uniform(-0.4, 0.4, (4000, 2))
    z = 0.01 * xy[:, 0] - 0.02 * xy[:, 1] + 0.3 + rng.normal(scale=0.0005, size=len(xy))
    box = np.column_stack([rng.uniform(0, 0.1, (500, 2)), np.full(500, 0.32)])
    P = np.vstack([np.column_stack([xy, z]), box])
    coef, w = reg.fit_height_plane_tukey(P, np.array([0.0, 0.0, 0.3]), 0.005)
    np.testing.assert_allclose(coef, [0.01, -0.02, 0.3], atol=1e-4)
    assert np.all(w[4000:] == 0.0)


def test_height_plane_agrees_with_lstsq_and_survives_no_weight():
    """The fit solves its 3 x 3 normal equations: the same plane as lstsq on the weighted N x 3
    system (to 1e-12 on this one); points all beyond the Tukey width of the start leave no weight,
    and the minimum-norm answer (0, 0, 0) comes back as lstsq's did, not a singular-matrix error."""
    rng = np.random.default_rng(7)
    xy = rng.uniform(-0.4, 0.4, (3000, 2))
    P = np.column_stack([xy, 0.005 * xy[:, 0] + 0.2 + rng.normal(scale=0.001, size=len(xy))])
    coef, w = reg.fit_height_plane_tukey(P, np.array([0.0, 0.0, 0.2]), 0.004, 1)
    A = np.column_stack([P[:, 0], P[:, 1], np.ones(len(P))])
    u = (P[:, 2] - 0.2) / 0.004
    w0 = np.where(np.abs(u) < 1.0, (1.0 - u**2) ** 2, 0.0)
    ref = np.linalg.lstsq(A * w0[:, None], P[:, 2] * w0, rcond=None)[0]
    np.testing.assert_allclose(coef, ref, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(w, w0)
    coef, w = reg.fit_height_plane_tukey(P, np.array([0.0, 0.0, 0.5]), 0.004)
    assert np.all(w == 0.0)
    np.testing.assert_array_equal(coef, [0.0, 0.0, 0.0])


def test_spacing_and_noise_of_a_noisy_grid():
    """A 2 mm grid with 0.3 mm of normal noise: spacing 2 mm (within 5 %), surface noise of the
    order of the noise (the RMS about a local plane fit, below the noise: the fit absorbs some)."""
    g = np.arange(0, 0.2, 0.002)
    U, V = np.meshgrid(g, g)
    rng = np.random.default_rng(8)
    P = np.column_stack([U.ravel(), V.ravel(), rng.normal(scale=0.0003, size=U.size)])
    assert reg.point_spacing(P) == pytest.approx(0.002, rel=0.05)
    sigma = reg.surface_noise(_cloud(P))
    assert 0.00015 < sigma < 0.0003


def test_verify_along_rays_counts_support_and_seen_through_points():
    """A 100 mm cube seen from 1 m above: points on its top are support; points 2 cm under the
    top inside its footprint are seen through material (free space); points beside it are out of
    its region and count for neither."""
    import open3d as o3d
    import trimesh

    box = trimesh.creation.box((0.1, 0.1, 0.1))
    rs = o3d.t.geometry.RaycastingScene()
    rs.add_triangles(o3d.core.Tensor(np.asarray(box.vertices, np.float32)), o3d.core.Tensor(np.asarray(box.faces, np.uint32)))
    rng = np.random.default_rng(0)
    top = np.column_stack([rng.uniform(-0.04, 0.04, (300, 2)), np.full(300, 0.05)])
    under = np.column_stack([rng.uniform(-0.04, 0.04, (100, 2)), np.full(100, 0.03)])
    beside = np.column_stack([rng.uniform(0.2, 0.3, (500, 2)), np.zeros(500)])
    origin = np.array([0.0, 0.0, 1.0])
    v = reg.verify_along_rays(rs, np.vstack([top, beside]), origin, 0.004)
    assert v["support"] == pytest.approx(1.0) and v["free_space"] == 0.0 and v["region"] == 300
    assert v["rmse"] < 1e-6
    v = reg.verify_along_rays(rs, np.vstack([top, under, beside]), origin, 0.004)
    assert v["region"] == 400 and v["support"] == pytest.approx(0.75) and v["free_space"] == pytest.approx(0.25)
