"""CLIK (eq. 15–20) on the FR3 model: convergence, the eq. 18 decoupling check, Jacobians vs
finite differences, joint limits."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from peghole.control.clik import (AlignmentTask, ClikGains, PoseTask, PositionTask, PostureTask, check_conflict,
                                  damped_pinv, solve_clik)
from peghole.errors import ControlError
from peghole.robots import Q_HOME, FR3Model
from peghole.spatial import transform_from

DT = 2e-3


@pytest.fixture(scope="module")
def fr3():
    return FR3Model()


def _approach_tasks(fr3):
    T0 = fr3.fk(Q_HOME)
    n_hat = Rotation.from_euler("xy", [0.25, -0.2]).apply(T0[:3, 2])  # ~18° from the start axis
    return PositionTask(T0[:3, 3] + np.array([0.1, -0.05, -0.1])), AlignmentTask(n_hat)


def _run(fr3, tasks, seconds, **kw):
    q, traj = Q_HOME.copy(), []
    for _ in range(int(round(seconds / DT))):
        dq = solve_clik(fr3, q, tasks, DT, **kw)
        q = q + dq * DT
        traj.append((q, dq))
    return q, traj


def test_table1_gains_are_the_defaults():
    g = ClikGains()
    assert g.K == (150, 150, 150) and g.Lambda == (150, 150, 150, 30, 30, 30) and g.k == 5


def test_approach_converges_to_point_and_axis(fr3):
    pos, align = _approach_tasks(fr3)
    q, traj = _run(fr3, [align, pos], 3.0, posture=PostureTask(Q_HOME, 1.0))
    T = fr3.fk(q)
    angle = np.arccos(np.clip(T[:3, 2] @ align.axis / np.linalg.norm(align.axis), -1, 1))
    print(f"\napproach after 3 s: |p_r − p_e| = {np.linalg.norm(pos.error(fr3, q)):.1e} m, "
          f"axis error {np.degrees(angle):.3f}°")
    assert np.linalg.norm(pos.error(fr3, q)) < 1e-6
    assert np.degrees(angle) < 0.1  # σ_a decays as e^{−k t}: the angle as e^{−k t / 2}
    assert all(fr3.limits.within(qk) for qk, _ in traj)


def test_alignment_decays_at_rate_k(fr3):
    """With the stacked solve, σ̇_a = −k σ_a exactly: σ_a(t) = σ_a(0) e^{−k t} (velocity limits
    off: a 0.15 m step of the position task at K = 150 1/s would saturate them and slow all)."""
    pos, align = _approach_tasks(fr3)
    s0 = align.sigma(fr3, Q_HOME)
    q, _ = _run(fr3, [align, pos], 0.4, damping=1e-6, limits=False)
    assert align.sigma(fr3, q) == pytest.approx(s0 * np.exp(-align.gain * 0.4), rel=0.02)


def test_alignment_jacobian_matches_finite_differences(fr3):
    _, align = _approach_tasks(fr3)
    rng = np.random.default_rng(4)
    eps = 1e-6
    for _ in range(5):
        q = rng.uniform(fr3.limits.q_min, fr3.limits.q_max)
        if fr3.fk(q)[:3, 2] @ align.axis < -0.9:
            continue
        fd = [(align.sigma(fr3, q + eps * e) - align.sigma(fr3, q - eps * e)) / (2 * eps) for e in np.eye(7)]
        np.testing.assert_allclose(align.jacobian(fr3, q)[0], fd, atol=1e-7)


def test_tasks_decoupled_by_the_stacked_solve(fr3):
    """Each task gets exactly its commanded rate, whatever the other commands (decoupling)."""
    pos, align = _approach_tasks(fr3)
    rng = np.random.default_rng(5)
    reports = []
    for _ in range(10):
        q = rng.uniform(fr3.limits.q_min, fr3.limits.q_max)
        if fr3.fk(q)[:3, 2] @ align.axis < -0.9:
            continue
        J_p, rhs_p = pos.rows(fr3, q)
        J_a, rhs_a = align.rows(fr3, q)
        reports.append(check_conflict(fr3, q, pos, align))
        for k in (1.0, 5.0, 50.0):
            align.gain = k
            dq = solve_clik(fr3, q, [align, pos], DT, damping=1e-9, limits=False)
            np.testing.assert_allclose(J_p @ dq, rhs_p, rtol=1e-6, atol=1e-8)
            np.testing.assert_allclose(J_a @ dq, -k * align.sigma(fr3, q), rtol=1e-6, atol=1e-8)
        align.gain = 5.0
    coupling = [r.coupling for r in reports]
    print(f"\neq. 18 on the FR3 peg tip: ‖J_p J_a^†‖ up to {max(r.residual_12 for r in reports):.2f} m, "
          f"‖J_a J_p^†‖ up to {max(r.residual_21 for r in reports):.2f} 1/m, row-space cosine "
          f"{min(coupling):.2f}–{max(coupling):.2f}")
    assert all(r.achievable for r in reports)


@dataclass
class FixedTask:
    J: np.ndarray
    rhs: np.ndarray

    def rows(self, model, q):
        return self.J, self.rhs


def test_sum_is_eq17_and_equals_the_stack_when_eq18_holds(fr3):
    rng = np.random.default_rng(6)
    Q, _ = np.linalg.qr(rng.normal(size=(7, 7)))
    t1 = FixedTask(rng.normal(size=(3, 3)) @ Q[:3], rng.normal(size=3))  # rows in span(Q[:3])
    t2 = FixedTask(rng.normal(size=(1, 1)) @ Q[3:4], rng.normal(size=1))  # orthogonal to them
    rep = check_conflict(fr3, Q_HOME, t1, t2)
    assert rep.decoupled and rep.residual_12 < 1e-12 and rep.residual_21 < 1e-12
    kw = dict(damping=0.0, limits=False)
    np.testing.assert_allclose(solve_clik(fr3, Q_HOME, [t1, t2], DT, method="sum", **kw),
                               solve_clik(fr3, Q_HOME, [t1, t2], DT, method="stack", **kw), atol=1e-12)
    # Coupled rows: eq. 17's sum disturbs task 1 by exactly J_1 J_2^† rhs_2
    t2c = FixedTask(t2.J + 0.5 * Q[0:1], t2.rhs)
    assert not check_conflict(fr3, Q_HOME, t1, t2c).decoupled
    dq = solve_clik(fr3, Q_HOME, [t1, t2c], DT, method="sum", **kw)
    np.testing.assert_allclose(t1.J @ dq - t1.rhs, t1.J @ damped_pinv(t2c.J, 0.0) @ t2c.rhs, atol=1e-12)


def test_pose_task_eq20_converges(fr3):
    T_ref = fr3.fk(Q_HOME) @ transform_from(Rotation.from_rotvec([0.1, -0.15, 0.2]).as_matrix(), [0.03, 0.02, -0.05])
    task = PoseTask(T_ref)
    q, _ = _run(fr3, [task], 1.0, posture=PostureTask(Q_HOME))
    e = task.error(fr3, q)
    assert np.linalg.norm(e[:3]) < 1e-6 and np.linalg.norm(e[3:]) < 1e-6


def test_pose_task_tracks_a_moving_reference_with_feedforward(fr3):
    T0 = fr3.fk(Q_HOME)
    v = np.array([0.02, -0.01, 0.03])  # m/s
    task = PoseTask(T0, twist_ref=np.concatenate([v, np.zeros(3)]))
    q = Q_HOME.copy()
    for k in range(250):
        task.T_base_ref = transform_from(T0[:3, :3], T0[:3, 3] + v * k * DT)
        q = q + solve_clik(fr3, q, [task], DT) * DT
    task.T_base_ref = transform_from(T0[:3, :3], T0[:3, 3] + v * 250 * DT)
    assert np.linalg.norm(task.error(fr3, q)) < 1e-5


def test_joint_limits_hold_for_an_unreachable_target(fr3):
    far = PositionTask(fr3.fk(Q_HOME)[:3, 3] + np.array([0.0, 0.0, 1.5]))  # above the arm's reach
    q, traj = _run(fr3, [far], 1.5)
    for qk, dqk in traj:
        assert fr3.limits.within(qk)
        assert np.all(np.abs(dqk) <= fr3.limits.dq_max + 1e-9)
    assert np.isfinite(q).all()
    # A posture target beyond joint 4's upper limit: the joint closes in on it and stops there.
    q_beyond = Q_HOME.copy()
    q_beyond[3] = fr3.limits.q_max[3] + 0.3
    q, traj = _run(fr3, [PostureTask(q_beyond, 5.0)], 1.0)
    assert all(fr3.limits.within(qk) for qk, _ in traj)
    assert fr3.limits.q_max[3] - q[3] < 1e-3


def test_bad_inputs(fr3):
    T = fr3.fk(Q_HOME)
    with pytest.raises(ControlError, match="against the hole axis"):
        AlignmentTask(-T[:3, 2]).rows(fr3, Q_HOME)
    with pytest.raises(ControlError, match="at least one task"):
        solve_clik(fr3, Q_HOME, [], DT)
    with pytest.raises(ControlError, match="method"):
        solve_clik(fr3, Q_HOME, [PositionTask(T[:3, 3])], DT, method="priority")
