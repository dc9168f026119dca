"""The compiled kernels of the 1 kHz loop (``peghole.control.kernels``, issue #20) against the
numpy code they replace, on random inputs: each within 1e-12 relative (in practice the same bits,
which the loop needs: the contact simulation amplifies a last-bit change), and the skill's loop
with the kernels against the same loop without them, bit for bit."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from peghole import spatial
from peghole.control import kernels
from peghole.control.admittance import AdmittanceFilter, AdmittanceGains
from peghole.control.clik import AlignmentTask, ClikGains, PositionTask, PostureTask, joint_velocity_bounds, solve_clik
from peghole.control.observer import MomentumObserver, _wrench, normal_force
from peghole.control.surface import SurfacePlane, norm
from peghole.robots import FR3_LIMITS, Q_HOME, FR3Model, Payload
from peghole.robots.interface import RobotState

RTOL = 1e-12


def close(a, b, scale=1.0):
    """Agreement to 1e-12 relative (an absolute floor of 1e-12 of the quantity's scale)."""
    np.testing.assert_allclose(a, b, rtol=RTOL, atol=RTOL * scale)


@pytest.fixture(scope="module")
def model():
    return FR3Model(payload=Payload(0.2, np.array([0.0, 0.0, 0.15])))


def random_q(rng):
    return np.clip(Q_HOME + rng.uniform(-0.6, 0.6, 7), FR3_LIMITS.q_min + 0.05, FR3_LIMITS.q_max - 0.05)


def test_so3_kernels_equal_spatial():
    rng = np.random.default_rng(0)
    for scale in (1e-9, 1e-7, 1e-3, 0.5, 3.0):  # both sides of the series switch at |φ| = 1e-6
        for _ in range(200):
            phi = rng.normal(size=3) * scale
            close(kernels.so3_exp(phi), spatial.so3_exp(phi))
            close(kernels.so3_left_jacobian(phi), spatial.so3_left_jacobian(phi))
            R = spatial.so3_exp(phi)
            close(kernels.so3_log(R), spatial.so3_log(R), scale)
    for R in (np.eye(3), spatial.so3_exp(np.array([np.pi, 0.0, 0.0])), np.diag([1.0, -1.0, -1.0])):
        close(kernels.so3_log(R), spatial.so3_log(R), np.pi)


def test_gesv_is_numpys_solve_and_refuses_a_singular_system():
    rng = np.random.default_rng(1)
    for _ in range(200):
        A, b = rng.normal(size=(6, 6)), rng.normal(size=6)  # not symmetric: the column order matters
        close(kernels.gesv(A, b), np.linalg.solve(A, b), np.abs(np.linalg.solve(A, b)).max())
    with pytest.raises(np.linalg.LinAlgError):
        kernels.gesv(np.zeros((6, 6)), np.ones(6))


def test_observer_and_wrench_kernel_equals_eq9_and_eq12(model):
    rng = np.random.default_rng(2)
    ref = MomentumObserver(model, 1e-3, 50.0)
    fast = MomentumObserver(model, 1e-3, 50.0)
    q0 = random_q(rng)
    ref.reset(q0, np.zeros(7))
    fast.reset(q0, np.zeros(7))
    n_hat = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    damping2 = 1e-6 * np.eye(6)
    h_slow_ref, h_slow = np.zeros(6), np.zeros(6)
    h, v_tip = np.zeros(6), np.zeros(3)
    for k in range(300):
        q, dq, tau = random_q(rng), rng.normal(0, 0.3, 7), rng.normal(0, 3.0, 7)
        periods = 12 if k == 150 else (3 if k % 50 == 7 else 1)  # a bridged gap and one too long to bridge
        if k == 100:
            ref.rezero()
            fast.rezero()
        tau_hat = ref._update(q, dq, tau, periods)
        J = model.jacobian(q)
        h_ref = _wrench(J, tau_hat, damping2)
        h_slow_ref += 0.1 * (h_ref - h_slow_ref)
        M, C, g = model.dynamics_unchecked(q, dq)
        T, J2 = model.kinematics_unchecked(q)
        f_abs, f_n = kernels.observer_wrench(M, C, g, dq, tau, fast.F, fast.K, fast._p0, fast._integral, fast._r,
                                             fast._bias, fast.dt * periods, periods > 10, J2, damping2, n_hat, h,
                                             h_slow, 0.1, v_tip)
        fast._history.append(fast._r.copy())
        scale = np.abs(h_ref).max() + 1.0
        close(fast._r, ref._r, np.abs(ref._r).max() + 1.0)
        close(h, h_ref, scale)
        close(h_slow, h_slow_ref, scale)
        close(v_tip, J[:3] @ dq, 1.0)
        close(f_abs, norm(h_ref[:3]), scale)
        close(f_n, normal_force(h_ref, n_hat), scale)


def test_free_step_kernel_equals_solve_clik_with_alignment_position_and_posture(model):
    rng = np.random.default_rng(3)
    lim = model.limits
    out = np.zeros(7)
    seen = set()
    for k in range(300):
        q = random_q(rng)
        if k % 10 == 0:  # near a position limit: the bounds bind
            q[3] = lim.q_max[3] - rng.uniform(0.0, 1e-4)
        T, J = model.kinematics_unchecked(q)
        axis = -T[:3, 2] + rng.normal(0, 0.05, 3)
        axis /= np.linalg.norm(axis)
        axis = -axis if k % 7 else axis  # mostly along the peg; sometimes against it
        p = T[:3, 3] + rng.normal(0, 0.003 if k % 3 else 0.05, 3)  # far targets: the velocity limits bind
        v, K = rng.normal(0, 0.05, 3), np.array([150.0, 150.0, 150.0])
        q_post = random_q(rng)
        res = kernels.free_step(T, J, axis, 5.0, p, v, K, q, q_post, 2.0, 1e-6 * np.eye(4), lim.q_min, lim.q_max,
                                lim.dq_max, 1e-3, out)
        seen.add(res)
        tasks = [AlignmentTask(axis, 5.0), PositionTask(p, v, K)]
        if res == kernels.AXIS_AGAINST:
            with pytest.raises(Exception, match="against the hole axis"):
                solve_clik(model, q, tasks, 1e-3, posture=PostureTask(q_post, 2.0))
            continue
        ref = solve_clik(model, q, tasks, 1e-3, posture=PostureTask(q_post, 2.0))
        if res == kernels.NEEDS_BOUNDED_SOLVE:  # a position limit binds: the loop calls solve_clik itself
            lb, ub = joint_velocity_bounds(lim, q, 1e-3)
            assert np.all(ref >= lb - 1e-9) and np.all(ref <= ub + 1e-9)
            continue
        close(out, ref, np.abs(ref).max())
    assert {kernels.OK, kernels.SCALED, kernels.AXIS_AGAINST} <= seen


def test_free_pose_step_kernel_equals_solve_clik_with_a_pose_task_and_posture(model):
    from peghole.control.clik import PoseTask

    rng = np.random.default_rng(9)
    lim = model.limits
    out = np.zeros(7)
    seen = set()
    for k in range(200):
        q = random_q(rng)
        T_e, J = model.kinematics_unchecked(q)
        T = spatial.transform_from(spatial.so3_exp(rng.normal(0, 0.05, 3)) @ T_e[:3, :3],
                                   T_e[:3, 3] + rng.normal(0, 0.003 if k % 3 else 0.05, 3))
        twist, gain, q_post = rng.normal(0, 0.05, 6), np.array(ClikGains().Lambda), random_q(rng)
        res = kernels.free_pose_step(T_e, J, T, twist, gain, q, q_post, 2.0, 1e-6 * np.eye(6), lim.q_min, lim.q_max,
                                     lim.dq_max, 1e-3, out)
        seen.add(res)
        if res == kernels.NEEDS_BOUNDED_SOLVE:
            continue
        ref = solve_clik(model, q, [PoseTask(T, twist, gain)], 1e-3, posture=PostureTask(q_post, 2.0))
        close(out, ref, np.abs(ref).max())
    assert {kernels.OK, kernels.SCALED} <= seen


class StillRobot:
    """A robot interface that holds one state and records the commands (for one control period)."""

    dt = 1e-3

    def __init__(self, q, dq, tau):
        self.s = RobotState(q, dq, tau, 0.0)
        self.commands = []

    def state(self):
        return self.s

    def command(self, q_d, dq_d=None):
        self.commands.append((np.array(q_d), None if dq_d is None else np.array(dq_d)))

    def step(self):
        pass

    def release(self):
        pass


def _skill_pair(model, rng):
    from peghole.control.skill import InsertionSkill, SkillConfig

    q = random_q(rng)
    dq, tau = rng.normal(0, 0.2, 7), model.gravity(q) + rng.normal(0, 2.0, 7)
    T = model.fk(q)
    center = T[:3, 3] + T[:3, 2] * 0.01
    cfg = SkillConfig()
    q_r = q + rng.normal(0, 1e-3, 7)
    pair = []
    for use in (False, True):
        robot = StillRobot(q.copy(), dq.copy(), tau.copy())
        sk = InsertionSkill(robot, model, center, -T[:3, 2], cfg)
        sk.use_kernels = use
        sk.observer.reset(q, np.zeros(7))
        sk.q_r, sk.q_posture = q_r.copy(), q.copy()
        pair.append((sk, robot))
    return pair


def test_compliant_step_kernel_equals_admittance_and_eq20(model):
    """``InsertionSkill._compliant_step`` with and without the kernel, from the same state: the
    same commands, reference, filter state and wrench; ceilings, feedforward and spin included."""
    rng = np.random.default_rng(4)
    for trial in range(40):
        (ref, rob_ref), (fast, rob_fast) = _skill_pair(model, rng)
        for sk in (ref, fast):
            sk._sense()
        if trial % 2:  # a fitted surface plane: the ceiling applies
            for sk in (ref, fast):
                sk.plane = SurfacePlane(sk.T_tip[:3, 3] + 0.002 * sk.n_hat, sk.T_tip[:3, 0], sk.T_tip[:3, 1], sk.n_hat)
                sk.plane.coef = np.array([1e-4, 0.01, -0.02])
        for step in range(30):
            T_des = ref.T_tip.copy()
            T_des[:3, :3] = spatial.so3_exp(rng.normal(0, 0.02, 3)) @ T_des[:3, :3]
            T_des[:3, 3] += rng.normal(0, 0.002, 3)
            twist = None if step % 3 == 0 else rng.normal(0, 0.02, 6)
            spin = None if step % 4 else rng.normal(0, 0.3, 3)
            ceiling = 2e-4 if step % 2 else None
            ref.cfg = ref.cfg.model_copy(update={"planned_feedforward": bool(step % 5 == 1)})
            fast.cfg = ref.cfg
            ref.h = ref.h + rng.normal(0, 1.0, 6)  # a wrench that moves the filter
            fast.h[:] = ref.h
            ref._compliant_step(T_des, twist, ceiling=ceiling, spin=spin)
            fast._compliant_step(T_des, twist, ceiling=ceiling, spin=spin)
            (q1, dq1), (q2, dq2) = rob_ref.commands[-1], rob_fast.commands[-1]
            close(q2, q1, 3.0)
            assert (dq1 is None) == (dq2 is None)
            if dq1 is not None:
                close(dq2, dq1, np.abs(dq1).max() + 1e-3)
            close(fast.admittance._s, ref.admittance._s, np.abs(ref.admittance._s).max() + 1e-6)
            close(fast.admittance.T_base_ref, ref.admittance.T_base_ref, 1.0)
            close(fast.admittance.twist_ref, ref.admittance.twist_ref, np.abs(ref.admittance.twist_ref).max() + 1e-6)
            close(fast.h, ref.h, np.abs(ref.h).max() + 1.0)
            close(fast.h_slow, ref.h_slow, np.abs(ref.h_slow).max() + 1.0)
            assert (fast.f_abs, fast.f_n) == pytest.approx((ref.f_abs, ref.f_n), rel=RTOL, abs=RTOL * 100)


def test_link_torque_and_contact_force_kernels_equal_the_numpy_lines():
    rng = np.random.default_rng(5)
    nv, nq = 9, 7
    out = np.zeros(nq)
    for _ in range(200):
        a, p, fr = rng.normal(size=nv), rng.normal(size=nv), rng.normal(size=nq)
        D, qv, qb = rng.normal(size=(nv, nv)), rng.normal(size=nv), rng.normal(size=nv)
        kernels.link_torque(a, p, fr, D, qv, qb, nq, out)
        close(out, a[:nq] + p[:nq] + fr + (D @ (qv - qb))[:nq], 10.0)
        efc = np.concatenate([rng.normal(size=2), fr, rng.normal(size=3)])  # 2 equality rows, then the friction
        out2 = np.zeros(nq)
        kernels.link_torque_dense(a, p, efc, 2, D.ravel(), nv, qv, qb, nq, out2)
        close(out2, out, 10.0)
        J, qc = rng.normal(size=(6, nv)), rng.normal(size=nv)
        Ja = J[:, :nq]
        h = np.linalg.solve(Ja @ Ja.T, Ja @ (qc[:nq] - fr))
        close(kernels.contact_force(J, qc, fr, nq), float(np.linalg.norm(h[:3])), np.abs(h).max())


def test_limit_values_kernel_equals_the_skills_norms():
    rng = np.random.default_rng(6)
    for _ in range(200):
        h, v = rng.normal(size=6), rng.normal(size=3)
        T = spatial.transform_from(spatial.so3_exp(rng.normal(size=3)), rng.normal(size=3))
        c, n = rng.normal(size=3), rng.normal(size=3)
        n /= np.linalg.norm(n)
        d = T[:3, 3] - c
        close(kernels.limit_values(h, T, c, n, v), (norm(h[:3]), norm(h[3:]), norm(d - (d @ n) * n), norm(v)), 10.0)


def test_admittance_contiguous_copies_are_its_matrices():
    f = AdmittanceFilter(AdmittanceGains(), 1e-3)
    assert np.array_equal(f._Ad_c, f._Ad) and np.array_equal(f._Bd_c, f._Bd)
    assert f._Ad_c.flags.c_contiguous and f._Bd_c.flags.c_contiguous


def test_the_loop_with_kernels_is_the_loop_without_them_bit_for_bit():
    """The first 2500 periods of an insertion (approach, contact, search) with and without the
    kernels: the same joint angles, estimated forces, tip and depth, to the last bit."""
    from peghole.cell import insert_job
    from peghole.control import skill as skill_mod

    class Enough(Exception):
        pass

    N = 2500

    runs = []
    for use in (False, True):
        log = []
        orig = skill_mod.InsertionSkill.__init__

        def init(self, *a, _use=use, _log=log, **kw):
            orig(self, *a, **kw)
            self.use_kernels = _use
            mon = self.monitor

            def monitor(phase, _self=self, _mon=mon):
                if _mon is not None:
                    _mon(phase)
                _log.append(np.concatenate([_self.robot.data.qpos[:7], _self.h, _self.T_tip[:3, 3], _self.q_r,
                                            [skill_mod.PHASES.index(phase)]]))
                if len(_log) >= N:
                    raise Enough

            self.monitor = monitor

        skill_mod.InsertionSkill.__init__ = init
        try:
            with pytest.raises(Enough):
                insert_job.run_insert(insert_job.InsertJob(seed=0, start="above", record=False))
        finally:
            skill_mod.InsertionSkill.__init__ = orig
        runs.append(np.asarray(log))
    assert runs[0].shape == runs[1].shape == (N, 24)
    assert skill_mod.PHASES.index("search") in runs[0][:, -1]  # in contact, searching, by the end
    assert np.array_equal(runs[0], runs[1])


def test_kernels_compile_without_a_cache_where_numba_has_no_place_for_one():
    """numba refuses ``cache=True`` at import where no cache directory is writable (here: a
    function without a source file, which no cache locator takes); ``_jit`` compiles in memory."""
    code = textwrap.dedent("""
        import warnings
        from peghole.control.kernels import _jit
        ns = {}
        exec("def f(x):\\n    return 2.0 * x\\n", ns)
        g = _jit(ns["f"])
        assert g(1.5) == 3.0
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-2000:]


def test_surface_plane_kernels_equal_its_numpy_lines():
    rng = np.random.default_rng(7)
    for _ in range(20):
        ex, ey = spatial.so3_exp(rng.normal(size=3))[:, :2].T
        n = np.cross(ex, ey)
        a, b = SurfacePlane(rng.normal(size=3), ex, ey, n), SurfacePlane(rng.normal(size=3), ex, ey, n)
        b.origin = a.origin.copy()
        for k in range(120):
            T = spatial.transform_from(np.eye(3), a.origin + rng.normal(0, 0.01, 3))
            p = T[:3, 3]  # a pose's column, as the skill passes the tip
            a._accumulate(p)
            a._n += 1
            if a._n % 50 == 0:
                a.coef = np.linalg.solve(a.A, a.b)
            b.add(p)
            close(b.A, a.A, np.abs(a.A).max())
            close(b.b, a.b, np.abs(a.b).max() + 1e-9)
            close(np.r_[b._lo, b._hi], np.r_[a._lo, a._hi], 1.0)
            close(b.coef, a.coef, np.abs(a.coef).max() + 1e-9)
            close(b.coordinates(p), a._coordinates(p), 1.0)


def test_unchecked_model_calls_equal_the_checked_ones(model):
    rng = np.random.default_rng(8)
    for _ in range(100):
        q, dq = random_q(rng), rng.normal(0, 0.5, 7)
        T, J = model.kinematics(q)
        T2, J2 = model.kinematics_unchecked(q)
        assert np.array_equal(T, T2) and np.array_equal(J, J2)
        assert T2.flags.c_contiguous and J2.flags.c_contiguous  # the layouts the numpy path had
        M, C, g = model.dynamics(q, dq)
        M2, C2, g2 = model.dynamics_unchecked(q, dq)
        M2[np.tril_indices(7, -1)] = M2.T[np.tril_indices(7, -1)]
        assert np.array_equal(M, M2) and np.array_equal(C, C2) and np.array_equal(g, g2)
        assert M2.flags.c_contiguous and C2.flags.c_contiguous
        T3, J3 = model.kinematics_unchecked(q + 0.1)
        assert np.array_equal(T, T2) and np.array_equal(J, J2)  # fresh arrays, not views into the model's data
