"""Hand–eye solvers (OpenCV AX = XB and AX = ZB), E of seed 002 eq. 3, the Fig. 4 filtering and the
degenerate-input checks, on synthetic pose sets (no images)."""

import numpy as np
import pytest

from peghole import spatial
from peghole.calibration import handeye as he
from peghole.calibration.diagnostics import CalibrationWarning
from peghole.errors import CalibrationError

X_IN_HAND = spatial.transform_from_rotvec([0.02, -0.03, -0.78], [0.05, -0.05, 0.03])  # T_flange_cam
Y_IN_HAND = spatial.transform_from_rotvec([np.pi, 0.0, 0.0], [0.40, 0.0, 0.001])  # T_base_target
X_TO_HAND = spatial.look_at([1.1, 0.1, 0.75], [0.5, 0.0, 0.4])  # T_base_cam
Y_TO_HAND = spatial.transform_from_rotvec([np.pi, 0.0, 0.0], [-0.1, 0.08, 0.015])  # T_flange_target


def _samples(mount, rng, n=20, sigma_t=0.0, sigma_r=0.0):
    """Flange poses with 15-40° tilts and the target poses the camera sees from them."""
    T_ref = spatial.transform_from_rotvec([np.pi, 0, 0], [0.45, 0.0, 0.45])
    A, B = [], []
    for _ in range(n):
        T_bf = T_ref @ spatial.transform_from_rotvec(rng.normal(0, 0.35, 3), rng.normal(0, 0.08, 3))
        if mount == "in-hand":
            T_ct = spatial.invert(T_bf @ X_IN_HAND) @ Y_IN_HAND
        else:
            T_ct = spatial.invert(X_TO_HAND) @ T_bf @ Y_TO_HAND
        A.append(T_bf)
        B.append(spatial.perturb(T_ct, rng, sigma_t, sigma_r) if sigma_t or sigma_r else T_ct)
    return np.array(A), np.array(B)


def _truth(mount):
    return (X_IN_HAND, Y_IN_HAND) if mount == "in-hand" else (X_TO_HAND, Y_TO_HAND)


@pytest.mark.parametrize("mount", he.MOUNTS)
@pytest.mark.parametrize("method", he.METHODS)
def test_noise_free_data_recover_X_and_Y(mount, method, rng):
    A, B = _samples(mount, rng, n=10)
    sol = he.solve_hand_eye(A, B, mount, method)
    X, Y = _truth(mount)
    assert np.abs(sol.X - X).max() < 1e-6
    assert np.abs(sol.Y - Y).max() < 1e-6
    E, dev = he.reprojection_error(sol.X, A, B, mount, np.zeros((1, 3)))
    assert E < 1e-9 and dev.shape == (10,)


def test_E_is_the_spread_of_a_fixed_point_eq_3(rng):
    A, B = _samples("to-hand", rng, n=12, sigma_t=0.0002)
    X, _ = _truth("to-hand")
    P = np.array([[0.1, 0.08, 0.0]])
    p = he.loop_points(X, A, B, "to-hand", P)[:, 0]  # eq. 2: in the flange frame
    E_expected = np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1)))
    E, dev = he.reprojection_error(X, A, B, "to-hand", P)
    assert E == pytest.approx(E_expected, rel=1e-12)
    assert 0.1e-3 < E < 0.6e-3  # σ = 0.2 mm per axis: E ≈ √3 · 0.2 mm
    assert np.allclose(dev, np.linalg.norm(p - p.mean(axis=0), axis=1))


@pytest.mark.parametrize("mount", he.MOUNTS)
def test_filtering_removes_the_injected_outlier_and_no_good_sample(mount, rng):
    A, B = _samples(mount, rng, n=20, sigma_t=0.0001, sigma_r=0.0002)
    A[7] = spatial.transform_from_rotvec([0.0, 0.03, 0.0], [0.004, -0.002, 0.0]) @ A[7]  # 4.5 mm, 1.7° off
    P = np.array([[0.11, 0.08, 0.0]])
    res = he.filter_samples(A, B, mount, "park", P, max_removed=5)
    assert res.removed == (7,)
    assert res.E_history_m[0] > 5 * res.E_m
    raw = he.solve_hand_eye(A, B, mount, "park")
    X, _ = _truth(mount)
    assert he.mount_error(res.solution.X, X)[0] < 0.3 * he.mount_error(raw.X, X)[0]
    assert he.mount_error(res.solution.X, X)[0] < 0.5e-3
    # the seed's literal rule (E_min <= E) keeps dropping good samples until k
    literal = he.filter_samples(A, B, mount, "park", P, max_removed=3, min_relative_improvement=0.0)
    assert literal.removed[0] == 7 and len(literal.removed) == 3


def test_filtering_keeps_clean_data_whole(rng):
    A, B = _samples("in-hand", rng, n=20, sigma_t=0.0001, sigma_r=0.0002)
    res = he.filter_samples(A, B, "in-hand", "tsai", np.array([[0.1, 0.1, 0.0]]))
    assert res.removed == ()


def test_point_to_point_error_is_zero_for_the_true_chain_and_mm_for_a_shifted_X(rng):
    A, B = _samples("in-hand", rng, n=5)
    P = np.array([[0.0, 0.0, 0.0], [0.2, 0.15, 0.0]])
    truth = np.array([spatial.apply(Y_IN_HAND, P) for _ in range(5)])
    T_base_cam = A @ X_IN_HAND
    assert he.point_to_point_error(T_base_cam, B, P, truth).max() < 1e-12
    X_bad = X_IN_HAND @ spatial.transform_from(p=[0.002, 0.0, 0.0])
    d = he.point_to_point_error(A @ X_bad, B, P, truth)
    assert np.allclose(d, 0.002)


def test_too_few_and_too_similar_poses_are_explained(rng):
    A, B = _samples("in-hand", rng, n=2)
    with pytest.raises(CalibrationError, match="at least 3"):
        he.check_rotation_diversity(A)
    with pytest.raises(CalibrationError, match="at least 3 samples"):
        he.solve_hand_eye(A, B, "in-hand", "tsai")
    # pure translations: no rotation between the poses
    T0 = spatial.transform_from_rotvec([np.pi, 0, 0], [0.4, 0, 0.4])
    A = np.array([spatial.transform_from(p=rng.normal(0, 0.05, 3)) @ T0 for _ in range(10)])
    with pytest.raises(CalibrationError, match="too similar.*0.00°"):
        he.check_rotation_diversity(A)
    # every motion about the same axis
    A = np.array([T0 @ spatial.transform_from_rotvec([0, 0, a], rng.normal(0, 0.05, 3)) for a in np.linspace(0, 1, 10)])
    with pytest.raises(CalibrationError, match="nearly one axis"):
        he.check_rotation_diversity(A)


def test_duplicated_poses_are_named(rng):
    A, _ = _samples("in-hand", rng, n=6)
    A[4] = A[1]
    with pytest.warns(CalibrationWarning, match="pose_1 = pose_4"):
        he.check_rotation_diversity(A, names=[f"pose_{i}" for i in range(6)])


def test_bad_inputs_raise(rng):
    A, B = _samples("in-hand", rng, n=6)
    with pytest.raises(CalibrationError, match="6 robot poses but 5 target poses"):
        he.solve_hand_eye(A, B[:5], "in-hand", "tsai")
    with pytest.raises(CalibrationError, match="unknown hand-eye method"):
        he.solve_hand_eye(A, B, "in-hand", "magic")
    with pytest.raises(CalibrationError, match="mount"):
        he.solve_hand_eye(A, B, "on-head", "tsai")
    A[2, 0, 0] = np.nan
    with pytest.raises(CalibrationError, match="finite"):
        he.solve_hand_eye(A, B, "in-hand", "tsai")


def test_refinement_recovers_the_target_scale():
    """A target printed at 0.8 of its specified size: the robot's translations fix the scale."""
    import cv2

    rng = np.random.default_rng(3)
    A, B_true = _samples("in-hand", rng, n=12)
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    gx, gy = np.meshgrid(np.arange(8), np.arange(6))
    P_spec = np.column_stack([gx.ravel() * 0.03, gy.ravel() * 0.03, np.zeros(48)])  # what the file says
    P_real = 0.8 * P_spec  # what was printed
    uv = [cv2.projectPoints(P_real, cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K, None)[0].reshape(-1, 2) for T in B_true]
    # PnP with the specified (wrong) size puts every target 1.25 times too far
    B = []
    for u in uv:
        _, r, t = cv2.solvePnP(P_spec, u, K, None, flags=cv2.SOLVEPNP_IPPE)
        B.append(spatial.transform_from(cv2.Rodrigues(r)[0], t.ravel()))
    sol = he.solve_hand_eye(A, np.array(B), "in-hand", "daniilidis")
    ref = he.refine_reprojection(sol, A, uv, [P_spec] * len(uv), K, np.zeros(5), estimate_scale=True)
    assert ref.scale == pytest.approx(0.8, abs=1e-6)
    assert ref.rms_px < 1e-6
    assert he.mount_error(ref.solution.X, X_IN_HAND)[0] < 1e-6
