"""The 1 kHz control law as compiled kernels over preallocated buffers (issue #20).

The readable, paper-like implementations stay where they were — ``observer.MomentumObserver``
(eq. 8–9), ``observer.wrench_from_torque`` (eq. 12), ``admittance.AdmittanceFilter`` (eq. 13–14),
``clik.solve_clik`` with ``PoseTask`` (eq. 20) and ``AlignmentTask`` + ``PositionTask`` (eq. 15–17)
and ``spatial.so3_exp`` / ``so3_log`` / ``so3_left_jacobian``; the skill's loop calls these
kernels instead, and ``tests/test_control_kernels.py`` checks each against the reference on
random inputs.

Same bits, not just close: the insertion's contact simulation amplifies a last-bit change (a
1e-15 relative change of the wrench moved the joint trace of seed 0 by up to 1e-6 rad and the
estimated force by 0.3 N), so every operation here repeats the reference's in the same order:

* matrix and vector products go through ``np.dot``, which numba sends to the same OpenBLAS
  kernels numpy's ``@`` calls (gemv, gemm; numpy's syrk for ``J @ J.T`` gives gemm's bits), with
  each operand in the memory layout it has in the reference (gemv's two kernels, ``N`` and
  ``T``, sum in different orders: a transposed view stays a transposed view here);
* ``np.linalg.solve`` and ``np.linalg.svd`` are LAPACK's ``gesv`` and ``gesdd``, as in numpy;
* the 3-vector dot products are sequential sums, as OpenBLAS's ``ddot`` below 16 entries;
* no ``fastmath``: no reassociation and no fused multiply-adds; powers through ``math.pow``
  (libm's, as Python's ``**`` on floats), so ``θ**3`` is not two rounded products.

Validation belongs to the edges (``InsertionSkill.run``, ``robot.command``): the kernels trust
their float64 inputs' shapes. ``cache=True`` keeps the compiled code under numba's cache (next
to this file, or ``NUMBA_CACHE_DIR``); where neither is writable numba compiles in memory.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types
from numba.extending import overload
from numba.np.linalg import F_INT_nptype, _LAPACK



def _jit(f):
    """``njit(cache=True)``; where numba finds no writable cache directory (``NUMBA_CACHE_DIR``, next
    to this file, the user's cache) it refuses ``cache=True`` at import: then compiled in memory,
    once per process."""
    try:
        return njit(cache=True)(f)
    except RuntimeError:  # "cannot cache function ...: no locator available"
        return njit(f)


def gesv(a, b):
    """x with a x = b for float64 a (n, n), b (n,): LAPACK's ``gesv``, the routine behind numpy's
    ``np.linalg.solve`` (the same bits), without numba's checks around it (a tenth of its compile
    time). A singular ``a`` raises ``LinAlgError``; a NaN propagates."""
    return np.linalg.solve(a, b)


@overload(gesv)
def _gesv_impl(a, b):
    xgesv = _LAPACK().numba_xgesv(types.float64)
    kind = ord("d")

    def impl(a, b):
        n = a.shape[0]
        acpy = np.empty((n, n))  # a copy (LAPACK overwrites it) in LAPACK's column order: a's transpose in C order
        for i in range(n):
            for j in range(n):
                acpy[j, i] = a[i, j]
        x = b.copy()
        ipiv = np.empty(n, dtype=F_INT_nptype)
        if xgesv(kind, n, 1, acpy.ctypes, n, ipiv.ctypes, x.ctypes, n) != 0:
            raise np.linalg.LinAlgError("Singular matrix")
        return x

    return impl


#: results of the CLIK kernels
OK, SCALED, NEEDS_BOUNDED_SOLVE, AXIS_AGAINST = 0, 1, 2, 3


# --- SO(3), as peghole.spatial writes it ---------------------------------------------------------------
@_jit
def dot3(a, b):
    """a · b for 3-vectors, summed in order (OpenBLAS ddot's order below 16 entries)."""
    s = 0.0
    for i in range(a.shape[0]):
        s += a[i] * b[i]
    return s


@_jit
def skew(v):
    S = np.zeros((3, 3))
    S[0, 1], S[0, 2] = -v[2], v[1]
    S[1, 0], S[1, 2] = v[2], -v[0]
    S[2, 0], S[2, 1] = -v[1], v[0]
    return S


@_jit
def so3_exp(phi):
    """``spatial.so3_exp``: I + sin θ/θ S + (1 − cos θ)/θ² S S, the products in its order."""
    theta = math.sqrt(dot3(phi, phi))
    S = skew(phi)
    I3 = np.eye(3)
    if theta < 1e-6:
        return I3 + S + np.dot(0.5 * S, S)
    return I3 + (math.sin(theta) / theta) * S + np.dot(((1.0 - math.cos(theta)) / math.pow(theta, 2.0)) * S, S)


@_jit
def so3_left_jacobian(phi):
    """``spatial.so3_left_jacobian``: T(φ)."""
    theta = math.sqrt(dot3(phi, phi))
    S = skew(phi)
    I3 = np.eye(3)
    if theta < 1e-6:
        return I3 + 0.5 * S + np.dot(S, S) / 6.0
    return (I3 + ((1.0 - math.cos(theta)) / math.pow(theta, 2.0)) * S
            + np.dot(((theta - math.sin(theta)) / math.pow(theta, 3.0)) * S, S))


@_jit
def so3_log(R):
    """``spatial.so3_log``: the rotation vector of R (Shepperd's quaternion)."""
    r00, r01, r02 = R[0, 0], R[0, 1], R[0, 2]
    r10, r11, r12 = R[1, 0], R[1, 1], R[1, 2]
    r20, r21, r22 = R[2, 0], R[2, 1], R[2, 2]
    tr = r00 + r11 + r22
    if tr >= max(r00, r11, r22):
        w = 0.5 * math.sqrt(max(1.0 + tr, 0.0))
        x, y, z = (r21 - r12) / (4 * w), (r02 - r20) / (4 * w), (r10 - r01) / (4 * w)
    elif r00 >= r11 and r00 >= r22:
        x = 0.5 * math.sqrt(max(1.0 + r00 - r11 - r22, 0.0))
        w, y, z = (r21 - r12) / (4 * x), (r01 + r10) / (4 * x), (r02 + r20) / (4 * x)
    elif r11 >= r22:
        y = 0.5 * math.sqrt(max(1.0 - r00 + r11 - r22, 0.0))
        w, x, z = (r02 - r20) / (4 * y), (r01 + r10) / (4 * y), (r12 + r21) / (4 * y)
    else:
        z = 0.5 * math.sqrt(max(1.0 - r00 - r11 + r22, 0.0))
        w, x, y = (r10 - r01) / (4 * z), (r02 + r20) / (4 * z), (r12 + r21) / (4 * z)
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    out = np.empty(3)
    if s < 1e-12:
        out[0], out[1], out[2] = 2.0 * x, 2.0 * y, 2.0 * z
        return out
    k = 2.0 * math.atan2(s, w) / s
    out[0], out[1], out[2] = x * k, y * k, z * k
    return out


# --- eq. 8–9 and eq. 12: the observer and the wrench at the tip ------------------------------------------
@_jit
def observer_wrench(M, C, g, dq, tau, F, K, p0, integral, r, bias, dt_periods, bridge,
                    J, damping2, n_hat, h, h_slow, alpha, v_tip):
    """One period of ``MomentumObserver._update`` (eq. 8–9) and ``observer._wrench`` (eq. 12),
    then the skill's reading of it. In place: ``M`` (crba's upper triangle → symmetric),
    ``integral``, ``r`` (the raw estimate), ``h`` (ĥ), ``h_slow`` (its low-pass), ``v_tip``
    (J[:3] q̇). Returns (|f̂|, the force along n̂)."""
    n = M.shape[0]
    for i in range(n):  # crba fills the upper triangle
        for j in range(i):
            M[i, j] = M[j, i]
    p = np.dot(M, dq)  # eq. 8: v = M(q) q̇
    beta = np.dot(C.T, dq) - F * dq - g  # eq. 9's Cᵀ q̇ − F q̇ − g
    if bridge:  # a gap too long to bridge: the estimate held, the integral restarts
        integral[:] = p - p0 - r / K
    else:
        integral += (beta + tau + r) * dt_periods
    r[:] = K * (p - p0 - integral)
    tau_hat = r - bias
    # eq. 12: ĥ = (J Jᵀ + λ² I)⁻¹ J τ̂
    h[:] = gesv(np.dot(J, J.T) + damping2, np.dot(J, tau_hat))
    v_tip[:] = np.dot(J[:3], dq)
    f_abs = math.sqrt(dot3(h[:3], h[:3]))
    f_n = -dot3(h[:3], n_hat) / math.sqrt(dot3(n_hat, n_hat))
    h_slow += alpha * (h - h_slow)
    return f_abs, f_n


# --- joint limits as bounds on q̇ (clik.joint_velocity_bounds) and solve_clik's fallbacks -----------------
@_jit
def _within(dq, q, q_min, q_max, dq_max, dt, position_gain):
    lb = np.maximum(-dq_max, position_gain * (q_min - q) / dt)
    ub = np.maximum(np.minimum(dq_max, position_gain * (q_max - q) / dt), lb)
    return bool(np.all(dq >= lb) and np.all(dq <= ub)), lb, ub


@_jit
def _limit(dq, q, q_min, q_max, dq_max, dt, position_gain, out):
    """``solve_clik``'s limits: dq as it is, or slowed alike on every joint when only velocity
    limits bind; else NEEDS_BOUNDED_SOLVE (the caller's bounded least squares)."""
    ok, lb, ub = _within(dq, q, q_min, q_max, dq_max, dt, position_gain)
    if ok:
        out[:] = dq
        return OK
    over = np.abs(dq) > dq_max
    if np.any(over):
        scaled = dq * np.min(dq_max[over] / np.abs(dq[over]))
        if np.all(scaled >= lb) and np.all(scaled <= ub):
            out[:] = scaled
            return SCALED
    return NEEDS_BOUNDED_SOLVE


# --- in contact: eq. 13–14, then eq. 20 ----------------------------------------------------------------
@_jit
def compliant_step(h, T_des, twist_des, s, Ad, Bd, has_ceiling, ceiling, plane_E, plane_origin,
                   plane_coef, n_hat, T_e, J, damping2, pose_gain, q_r, q_min, q_max, dq_max, dt,
                   has_ff, spin, has_spin, T_ref, twist_ref, dq_r, dq_ff):
    """``AdmittanceFilter.step`` (eq. 13, ZOH), its ``T_base_ref`` and ``twist_ref`` (eq. 14),
    the skill's ceiling over the surface plane, and eq. 20 with ``solve_clik``'s limits. In place: ``s`` (the filter's
    state), ``T_ref``, ``twist_ref``, ``dq_r``, ``dq_ff`` (when the return's second entry is
    True). Returns (the CLIK result: OK, SCALED or NEEDS_BOUNDED_SOLVE; dq_ff set)."""
    R_d = T_des[:3, :3].copy()
    p_d = T_des[:3, 3].copy()
    # eq. 13's input: the wrench in the desired frame, its moment mapped by T(φ)ᵀ
    u = np.empty(6)
    u[:3] = np.dot(R_d.T, h[:3].copy())
    u[3:] = np.dot(so3_left_jacobian(s[3:6].copy()).T, np.dot(R_d.T, h[3:].copy()))  # T(φ) before the step
    s[:] = np.dot(Ad, s) + np.dot(Bd, u)
    # eq. 14 inverted: p_r = p_d + R_d Δp, R_r = R_d exp([φ]×)
    T_ref[:, :] = 0.0
    T_ref[3, 3] = 1.0
    T_ref[:3, :3] = np.dot(R_d, so3_exp(s[3:6].copy()))
    dp_base = np.dot(R_d, s[:3].copy())
    T_ref[:3, 3] = p_d + dp_base
    v_d, w_d = twist_des[:3].copy(), twist_des[3:].copy()
    twist_ref[:3] = v_d + np.dot(skew(w_d), dp_base) + np.dot(R_d, s[6:9].copy())
    twist_ref[3:] = w_d + np.dot(R_d, np.dot(so3_left_jacobian(s[3:6].copy()), s[9:12].copy()))
    if has_ceiling:  # the reference rises at most ``ceiling`` above the plane (SurfacePlane.coordinates)
        c = np.dot(plane_E, T_ref[:3, 3].copy() - plane_origin)
        depth = c[2] - (plane_coef[0] + plane_coef[1] * c[0] + plane_coef[2] * c[1])
        above = -depth - ceiling
        if above > 0.0:
            T_ref[:3, 3] += n_hat * above
            d = dot3(twist_ref[:3].copy(), n_hat)
            twist_ref[:3] -= d * n_hat * (1.0 if d < 0 else 0.0)
    # eq. 20: q̇_r = J^† (ẋ_r + Λ (x_r − x_e)), the orientation error as the rotation vector of R_r R_eᵀ
    R_e = T_e[:3, :3].copy()
    e = np.empty(6)
    e[:3] = T_ref[:3, 3] - T_e[:3, 3]
    e[3:] = so3_log(np.dot(T_ref[:3, :3].copy(), R_e.T))
    JJt = np.dot(J, J.T) + damping2
    dq = np.dot(J.T, gesv(JJt, twist_ref + pose_gain * e))
    res = _limit(dq, q_r, q_min, q_max, dq_max, dt, 0.5, dq_r)
    ff = False
    if has_ff:  # the planned motion's velocity only (J^† of the desired twist)
        dq_ff[:] = np.dot(J.T, gesv(JJt, twist_des))
        ff = True
    if has_spin:  # the rotation search's own turn rate
        w = np.zeros(6)
        w[3:] = spin
        spin_ff = np.dot(J.T, gesv(JJt, w))
        if ff:
            dq_ff[:] = dq_ff + spin_ff
        else:
            dq_ff[:] = spin_ff
        ff = True
    return res, ff


# --- free motion: eq. 15–17 with the posture in the null space -------------------------------------------
@_jit
def free_step(T_e, J, axis, k, p_target, v_target, K, q, q_posture, posture_gain, damping2,
              q_min, q_max, dq_max, dt, dq_out):
    """``solve_clik(model, q, [AlignmentTask(axis, k), PositionTask(p_target, v_target, K)], dt,
    posture=PostureTask(q_posture, posture_gain))`` from one kinematics pass (T_e, J at q).
    ``damping2``: λ² I (4, 4). In place: ``dq_out``. Returns OK, SCALED, NEEDS_BOUNDED_SOLVE or
    AXIS_AGAINST (the peg points against n̂: the reference raises there)."""
    z_e = T_e[:3, 2].copy()
    n_hat = axis / math.sqrt(dot3(axis, axis))  # AlignmentTask's _unit
    if dot3(z_e, n_hat) < -0.999:
        return AXIS_AGAINST
    Js = np.empty((4, J.shape[1]))
    rhs = np.empty(4)
    # eq. 16: J_a = 2 (n̂ − z_e)ᵀ S(z_e) J_o; eq. 15: σ_a = (z_e − n̂)ᵀ (z_e − n̂), rate −k σ_a
    Js[0] = np.dot(np.dot(2.0 * (n_hat - z_e), skew(z_e)), J[3:].copy())
    d = z_e - n_hat
    rhs[0] = -k * dot3(d, d)
    # eq. 17: ṗ_r + K (p_r − p_e)
    Js[1:] = J[:3]
    rhs[1:] = v_target + K * (p_target - T_e[:3, 3])
    return _stack_with_posture(Js, rhs, damping2, q, q_posture, posture_gain, q_min, q_max, dq_max, dt, dq_out)


@_jit
def _stack_with_posture(Js, rhs, damping2, q, q_posture, posture_gain, q_min, q_max, dq_max, dt, dq_out):
    """``solve_clik``'s "stack" with the posture in the tasks' null space, then its limits."""
    dq = np.dot(Js.T, gesv(np.dot(Js, Js.T) + damping2, rhs))
    # the posture in the tasks' null space: N = I − J⁺ J (numpy's pinv: SVD, 1e-15 cut-off)
    u, sv, vt = np.linalg.svd(Js, full_matrices=False)
    cutoff = 1e-15 * np.max(sv)
    for i in range(sv.shape[0]):
        sv[i] = 1.0 / sv[i] if sv[i] > cutoff else 0.0
    pinv = np.dot(vt.T, sv.reshape(-1, 1) * u.T)
    N = np.eye(Js.shape[1]) - np.dot(pinv, Js)
    dq = dq + np.dot(N, posture_gain * (q_posture - q))
    return _limit(dq, q, q_min, q_max, dq_max, dt, 0.5, dq_out)


@_jit
def free_pose_step(T_e, J, T_target, twist_target, gain, q, q_posture, posture_gain, damping2,
                   q_min, q_max, dq_max, dt, dq_out):
    """``solve_clik(model, q, [PoseTask(T_target, twist_target, gain)], dt, posture=PostureTask(
    q_posture, posture_gain))`` from one kinematics pass (T_e, J at q): the free motion over a
    square/rect hole, its yaw too. ``damping2``: λ² I (6, 6). Returns OK, SCALED or
    NEEDS_BOUNDED_SOLVE."""
    # eq. 20: ẋ_r + Λ (x_r − x_e), the orientation error as the rotation vector of R_r R_eᵀ
    e = np.empty(6)
    e[:3] = T_target[:3, 3] - T_e[:3, 3]
    e[3:] = so3_log(np.dot(T_target[:3, :3].copy(), T_e[:3, :3].copy().T))
    rhs = twist_target + gain * e
    return _stack_with_posture(J, rhs, damping2, q, q_posture, posture_gain, q_min, q_max, dq_max, dt, dq_out)


# --- the simulated arm's torque sensor (sim.workcell.Workcell._link_torque) ------------------------------
@_jit
def link_torque(qfrc_actuator, qfrc_passive, friction, qDeriv, qvel, dq_before, nq, out):
    """τ_J = actuators + passive + joint friction + qDeriv (q̇⁺ − q̇), the arm's nq rows."""
    corr = np.dot(qDeriv, qvel - dq_before)
    out[:] = qfrc_actuator[:nq] + qfrc_passive[:nq] + friction + corr[:nq]


@_jit
def link_torque_dense(qfrc_actuator, qfrc_passive, efc_force, ne, qDeriv, nv, qvel, dq_before, nq, out):
    """``link_torque`` where the friction rows are the nq arm dofs in order after the ``ne``
    equality rows of ``efc_force`` and ``qDeriv`` is stored dense (the FR3 cell's case)."""
    corr = np.dot(qDeriv.reshape((nv, nv)), qvel - dq_before)
    out[:] = qfrc_actuator[:nq] + qfrc_passive[:nq] + efc_force[ne:ne + nq] + corr[:nq]


@_jit
def contact_force(J, qfrc_constraint, friction, nq):
    """``Workcell.contact_force``'s |h[:3]| with τ_c = Jᵀ h at the tip in least squares
    (J (6, nv) from ``mj_jacSite``, its arm columns)."""
    tau_c = qfrc_constraint[:nq] - friction
    Ja = np.ascontiguousarray(J[:, :nq])
    h = gesv(np.dot(Ja, Ja.T), np.dot(Ja, tau_c))
    return math.sqrt(dot3(h[:3], h[:3]))


# --- the surface plane the search fits (control.surface.SurfacePlane) ---------------------------------------
@_jit
def plane_coordinates(E, origin, coef, p):
    """``SurfacePlane.coordinates``: (x, y, depth below the fitted plane along n̂)."""
    c = np.dot(E, p - origin)
    return c[0], c[1], c[2] - (coef[0] + coef[1] * c[0] + coef[2] * c[1])


@_jit
def plane_accumulate(E, origin, p, lo, hi, A, b):
    """``SurfacePlane.add``'s sums, in place: the (x, y) extent, A += φ φᵀ, b += φ z with φ = (1, x, y)."""
    c = np.dot(E, p - origin)
    x, y, z = c[0], c[1], c[2]
    lo[0], lo[1] = min(lo[0], x), min(lo[1], y)
    hi[0], hi[1] = max(hi[0], x), max(hi[1], y)
    phi = np.array([1.0, x, y])
    for i in range(3):
        for j in range(3):
            A[i, j] += phi[i] * phi[j]
        b[i] += phi[i] * z


# --- the search's desired pose (InsertionSkill._search: eq. 19 in the x_e–y_e plane) ----------------------
@_jit
def search_desired(T_des, ex, ey, n_hat, xy, press, w, v_xy, omega):
    """In place T_des[:3, 3] += ex x + ey y + n̂ press; returns the desired twist
    [(1 − w)(ex v_x + ey v_y); ω] (a new array)."""
    T_des[:3, 3] += ex * xy[0] + ey * xy[1] + n_hat * press
    tw = np.empty(6)
    tw[:3] = (1.0 - w) * (ex * v_xy[0] + ey * v_xy[1])
    tw[3:] = omega
    return tw


# --- the skill's limits (InsertionSkill._check_limits) ---------------------------------------------------
@_jit
def limit_values(h_slow, T_tip, center, n_hat, v_tip):
    """(|f|, |m| of the low-passed wrench, the tip's distance from the estimated axis, |v_tip|)."""
    d = T_tip[:3, 3] - center
    lateral = d - dot3(d, n_hat) * n_hat
    return (math.sqrt(dot3(h_slow[:3], h_slow[:3])), math.sqrt(dot3(h_slow[3:], h_slow[3:])),
            math.sqrt(dot3(lateral, lateral)), math.sqrt(dot3(v_tip, v_tip)))


def warm_up() -> None:
    """Call every kernel once with the argument types of the loop (numba compiles, or loads from
    its cache, at the first call of each: a process pays it here instead of in its first period)."""
    f, z3, z6, z7 = np.float64, np.zeros(3), np.zeros(6), np.zeros(7)
    lo, hi, dq_max = np.full(7, -2.0), np.full(7, 2.0), np.full(7, 3.0)
    for a in (lo, hi, dq_max):
        a.setflags(write=False)  # JointLimits' arrays are read-only
    I4, I6, J = np.eye(4), np.eye(6), np.eye(6, 7)
    observer_wrench(np.eye(7), np.eye(7), z7.copy(), z7.copy(), z7.copy(), z7.copy(), np.ones(7), z7.copy(), z7.copy(),
                    z7.copy(), z7.copy(), f(1e-3), False, J, 1e-6 * I6, np.array([0.0, 0.0, 1.0]), z6.copy(), z6.copy(),
                    0.5, z3.copy())
    compliant_step(z6.copy(), I4, z6.copy(), np.zeros(12), np.eye(12), np.eye(12, 6), True, 0.0, np.eye(3), z3.copy(),
                   z3.copy(), np.array([0.0, 0.0, 1.0]), I4, J, 1e-6 * I6, np.ones(6), z7.copy(), lo, hi,
                   dq_max, 1e-3, True, z3.copy(), True, np.eye(4), z6.copy(), z7.copy(), z7.copy())
    free_step(I4, J, np.array([0.0, 0.0, 1.0]), 5.0, z3.copy(), z3.copy(), np.ones(3), z7.copy(), z7.copy(), 2.0,
              1e-6 * np.eye(4), lo, hi, dq_max, 1e-3, z7.copy())
    free_pose_step(I4, J, np.eye(4), z6.copy(), np.ones(6), z7.copy(), z7.copy(), 2.0, 1e-6 * I6, lo, hi, dq_max,
                   1e-3, z7.copy())
    link_torque(np.zeros(9), np.zeros(9), z7.copy(), np.eye(9), np.zeros(9), np.zeros(9), 7, z7.copy())
    contact_force(np.eye(6, 9), np.zeros(9), z7.copy(), 7)
    link_torque_dense(np.zeros(9), np.zeros(9), np.zeros(9), 2, np.zeros(81), 9, np.zeros(9), np.zeros(9), 7, z7.copy())
    search_desired(np.eye(4), I4[:3, 0], I4[:3, 1], z3.copy(), np.zeros(2), 0.0, 0.0, np.zeros(2), z3.copy())
    so3_exp(z3.copy())
    for p in (I4[:3, 3], z3.copy()):  # a pose's column (the tip) or an array of its own
        plane_coordinates(np.eye(3), z3.copy(), z3.copy(), p)
        plane_accumulate(np.eye(3), z3.copy(), p, z3[:2].copy(), z3[:2].copy(), np.eye(3), z3.copy())
    limit_values(z6.copy(), I4, z3.copy(), np.array([0.0, 0.0, 1.0]), z3.copy())
