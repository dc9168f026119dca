"""FR3Model (Pinocchio, URDF) against MuJoCo on franky-sim's fr3.xml, and against itself
(Jacobians vs finite differences of fk, Ṁ − 2C skew-symmetric)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from peghole.errors import RobotError
from peghole.robots import FR3_LIMITS, Q_HOME, FR3Model, Payload, RobotModel
from peghole.robots.fr3 import load_fr3_mjcf
from peghole.spatial import invert, transform_from

N_CONFIGS = 20
FINGER = 0.04
# A peg tip that is not the hand TCP: 0.15 m out, tilted, offset — exercises T_flange_tool.
T_FLANGE_TOOL = transform_from(Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix(), [0.01, -0.02, 0.15])
T_FLANGE_HAND = transform_from(Rotation.from_euler("z", -np.pi / 4).as_matrix())


def _site(body, name: str, T_body_site: np.ndarray) -> None:
    body.add_site(name=name, pos=T_body_site[:3, 3],
                  quat=Rotation.from_matrix(T_body_site[:3, :3]).as_quat(scalar_first=True))


@pytest.fixture(scope="module")
def mj():
    spec = load_fr3_mjcf()
    _site(spec.body("fr3_link7"), "flange", transform_from(p=[0.0, 0.0, 0.107]))
    _site(spec.body("hand"), "tool", invert(T_FLANGE_HAND) @ T_FLANGE_TOOL)
    m = spec.compile()
    return m, mujoco.MjData(m)


@pytest.fixture(scope="module")
def exact():
    return FR3Model(T_FLANGE_TOOL, inertia="mjcf", finger_position_m=FINGER)


@pytest.fixture(scope="module")
def urdf():
    return FR3Model(T_FLANGE_TOOL, finger_position_m=FINGER)


def _configs(n: int = N_CONFIGS, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [(rng.uniform(FR3_LIMITS.q_min, FR3_LIMITS.q_max), rng.normal(scale=1.0, size=7)) for _ in range(n)]


def _mj_state(m, d, q, dq):
    d.qpos[:7], d.qpos[7:] = q, FINGER
    d.qvel[:7], d.qvel[7:] = dq, 0.0
    mujoco.mj_forward(m, d)


def _mj_T(d, kind: str, name: str) -> np.ndarray:
    if kind == "site":
        return transform_from(d.site(name).xmat.reshape(3, 3), d.site(name).xpos)
    return transform_from(d.body(name).xmat.reshape(3, 3), d.body(name).xpos)


def _mj_jac(m, d, kind: str, name: str) -> np.ndarray:
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    if kind == "site":
        mujoco.mj_jacSite(m, d, jp, jr, d.site(name).id)
    else:
        mujoco.mj_jacBody(m, d, jp, jr, d.body(name).id)
    return np.vstack([jp, jr])[:, :7]


FRAMES = [("site", "tool", "tool"), ("site", "flange", "flange"), ("body", "hand", "hand")] + [
    ("body", f"fr3_link{i}", f"link{i}") for i in range(1, 8)]


def test_protocol_and_frames(urdf):
    assert isinstance(urdf, RobotModel)
    assert urdf.nq == 7 and {"flange", "tool", "hand_tcp"} <= set(urdf.frames)
    np.testing.assert_allclose(urdf.fk(Q_HOME, "flange") @ urdf.T_flange_tool, urdf.fk(Q_HOME, "tool"), atol=1e-12)
    np.testing.assert_allclose(urdf.model.armature, [0.195] * 4 + [0.074] * 3)
    assert FR3_LIMITS.within(Q_HOME)


def test_kinematics_match_mujoco(mj, urdf):
    m, d = mj
    err_p = err_R = err_J = 0.0
    for q, _ in _configs():
        _mj_state(m, d, q, np.zeros(7))
        for kind, mj_name, frame in FRAMES:
            T_mj, T_pin = _mj_T(d, kind, mj_name), urdf.fk(q, frame)
            err_p = max(err_p, np.abs(T_mj[:3, 3] - T_pin[:3, 3]).max())
            err_R = max(err_R, np.abs(T_mj[:3, :3] - T_pin[:3, :3]).max())
            err_J = max(err_J, np.abs(_mj_jac(m, d, kind, mj_name) - urdf.jacobian(q, frame)).max())
    print(f"\nFK vs MuJoCo: max |Δp| {err_p * 1e3:.2e} mm, max |ΔR| {err_R:.1e}; max |ΔJ| {err_J:.1e}")
    assert err_p < 1e-6 and err_R < 1e-6 and err_J < 1e-6


def test_dynamics_match_mujoco(mj, exact, urdf):
    """With the MJCF's inertias the Pinocchio model *is* the simulated arm (tight); the URDF's
    inertias differ by the hand/finger data (DESIGN.md: up to ~0.44 N·m of gravity)."""
    m, d = mj
    M_mj = np.zeros((m.nv, m.nv))
    err_M = err_b = err_Cg = err_M_urdf = err_g_urdf = 0.0
    M_scale = 0.0
    for q, dq in _configs():
        _mj_state(m, d, q, dq)
        mujoco.mj_fullM(m, d, M_mj)
        M_arm, bias = M_mj[:7, :7], d.qfrc_bias[:7]
        M_scale = max(M_scale, np.abs(M_arm).max())
        err_M = max(err_M, np.abs(exact.mass_matrix(q) - M_arm).max())
        err_b = max(err_b, np.abs(exact.nonlinear_effects(q, dq) - bias).max())
        err_Cg = max(err_Cg, np.abs(exact.coriolis(q, dq) @ dq + exact.gravity(q) - bias).max())
        err_M_urdf = max(err_M_urdf, np.abs(urdf.mass_matrix(q) - M_arm).max())
        _mj_state(m, d, q, np.zeros(7))
        err_g_urdf = max(err_g_urdf, np.abs(urdf.gravity(q) - d.qfrc_bias[:7]).max())
    print(f"\nM vs mj_fullM: max |ΔM| {err_M:.1e} kg·m² (largest entry {M_scale:.2f}); "
          f"bias vs qfrc_bias: {err_b:.1e} N·m, C q̇ + g: {err_Cg:.1e} N·m; "
          f"URDF inertias: |ΔM| {err_M_urdf:.3f}, |Δg| {err_g_urdf:.3f} N·m")
    assert err_M < 1e-6 and err_b < 1e-6 and err_Cg < 1e-6
    assert err_M_urdf < 0.1 and err_g_urdf < 0.6  # the documented URDF/MJCF mismatch, bounded


def test_armature_is_what_mujoco_adds(mj):
    m, d = mj
    q = Q_HOME
    no_arm = FR3Model(T_FLANGE_TOOL, inertia="mjcf", armature=None, finger_position_m=FINGER)
    _mj_state(m, d, q, np.zeros(7))
    M_mj = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M_mj)
    np.testing.assert_allclose(M_mj[:7, :7] - no_arm.mass_matrix(q), np.diag(m.dof_armature[:7]), atol=1e-9)


def test_jacobian_matches_finite_differences(urdf):
    eps = 1e-6
    for q, _ in _configs(5, seed=1):
        for frame in ("tool", "flange", "link4"):
            J = urdf.jacobian(q, frame)
            J_fd = np.zeros((6, 7))
            for i in range(7):
                e = np.zeros(7)
                e[i] = eps
                Tp, Tm = urdf.fk(q + e, frame), urdf.fk(q - e, frame)
                J_fd[:3, i] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * eps)
                J_fd[3:, i] = Rotation.from_matrix(Tp[:3, :3] @ Tm[:3, :3].T).as_rotvec() / (2 * eps)
            np.testing.assert_allclose(J, J_fd, atol=1e-7)


def test_coriolis_is_skew_compatible(exact):
    """Ṁ − 2C is skew-symmetric (the property eq. 9–10 rely on); Ṁ by central differences."""
    eps = 1e-6
    for q, dq in _configs(5, seed=2):
        M_dot = (exact.mass_matrix(q + eps * dq) - exact.mass_matrix(q - eps * dq)) / (2 * eps)
        N = M_dot - 2 * exact.coriolis(q, dq)
        np.testing.assert_allclose(N, -N.T, atol=1e-6)


def test_payload_adds_gravity(urdf):
    peg = FR3Model(urdf.T_flange_tool, payload=Payload(0.2, np.array([0.0, 0.0, 0.05])), finger_position_m=FINGER)
    q = Q_HOME.copy()
    q[1] = 0.5
    # A point mass on the flange: extra gravity torque = J_com^T (m g) with the flange-z offset.
    T = peg.fk(q, "flange")
    J = urdf.jacobian(q, "flange")
    r = T[:3, :3] @ np.array([0.0, 0.0, 0.05])
    J_com = J[:3] - np.cross(r, J[3:].T).T  # v_com = v + ω × r
    np.testing.assert_allclose(peg.gravity(q) - urdf.gravity(q), J_com.T @ np.array([0, 0, 0.2 * 9.81]), atol=1e-5)


def test_bad_inputs_are_refused(urdf):
    with pytest.raises(RobotError, match="shape"):
        urdf.fk(np.zeros(9))
    with pytest.raises(RobotError, match="NaN"):
        urdf.gravity(np.full(7, np.nan))
    with pytest.raises(RobotError, match="unknown frame"):
        urdf.fk(Q_HOME, "camera")
    with pytest.raises(RobotError, match="millimetres"):
        urdf.T_flange_tool = transform_from(p=[0.0, 0.0, 150.0])
