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
