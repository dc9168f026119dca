"""An uncalibrated FR3's geometry (issue #18's hard world): per-joint zero offsets and link offset
errors, drawn once per run, applied to the *simulated* arm only; the controller, the IK and the
camera chain keep the nominal model (``FR3Model``), as a real cell that was never calibrated does,
unless the cell calibrates the arm on its hand-eye board (``calibration.arm_kinematics``; then
``FR3Model(kinematics=...)`` carries the estimate).

The nominal chain is franky-sim's ``fr3.xml`` (the MJCF the workcell steps; its kinematics agree
with the URDF's, ``tests/test_kinematic_errors.py`` checks it against ``FR3Model``): link i's body
sits at ``body_pos[i]`` / ``body_quat[i]`` in its parent and turns about its own z by the joint
angle. An arm with errors has every body offset moved by ``δp_i`` (link lengths and lateral
offsets) and every joint turned by ``−δq_i`` at a reading q_i (the encoder's zero is off:
true angle = q_i − δq_i; MuJoCo's joint ``ref``).

Pure functions over numpy arrays: ``perturbed_kinematics`` (the draw), ``chain_fk`` (the flange
pose of a chain), ``flange_errors`` (true vs believed flange over configurations), and
``apply_to_spec`` (the one place a simulated arm gets them, before compiling).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole import spatial

#: franky-sim fr3.xml: body pos (parent frame, m) and quat (w, x, y, z) of fr3_link1 ... fr3_link7
#: (every joint axis is its body's z, at its origin), and the flange 0.107 m along link 7's z
_S = np.sqrt(0.5)
NOMINAL_BODY_POS = np.array([[0.0, 0.0, 0.333], [0.0, 0.0, 0.0], [0.0, -0.316, 0.0], [0.0825, 0.0, 0.0],
                             [-0.0825, 0.384, 0.0], [0.0, 0.0, 0.0], [0.088, 0.0, 0.0]])
NOMINAL_BODY_QUAT = np.array([[1.0, 0.0, 0.0, 0.0], [_S, -_S, 0.0, 0.0], [_S, _S, 0.0, 0.0], [_S, _S, 0.0, 0.0],
                              [_S, -_S, 0.0, 0.0], [_S, _S, 0.0, 0.0], [_S, _S, 0.0, 0.0]])
FLANGE_POS = np.array([0.0, 0.0, 0.107])


@dataclass(frozen=True)
class ArmKinematics:
    """The FR3's geometry: body offsets (7, 3) m, body rotations (7, 4) wxyz in the parent frame,
    joint zero offsets (7,) rad (true angle = reading − joint_ref)."""

    body_pos: np.ndarray
    body_quat: np.ndarray
    joint_ref: np.ndarray

    @staticmethod
    def nominal() -> "ArmKinematics":
        return ArmKinematics(NOMINAL_BODY_POS.copy(), NOMINAL_BODY_QUAT.copy(), np.zeros(7))


def perturbed_kinematics(nominal: ArmKinematics, rng: np.random.Generator, cfg) -> ArmKinematics:
    """An uncalibrated arm: every joint's zero off by N(0, cfg.joint_offset_deg), every link
    offset moved by N(0, cfg.link_offset_m) per axis (``cfg``: a ``config.KinematicErrors``, where
    the sizes and their sources are). Draws from ``rng`` in that order (7, then 7 x 3)."""
    dq = rng.normal(0.0, np.radians(cfg.joint_offset_deg), 7)
    dp = rng.normal(0.0, cfg.link_offset_m, (7, 3))
    return ArmKinematics(nominal.body_pos + dp, nominal.body_quat.copy(), nominal.joint_ref + dq)


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rot_z(a: float) -> np.ndarray:
    """The rotation by ``a`` rad about z (3, 3): a joint's turn about its own axis."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def chain_fk(kin: ArmKinematics, q: np.ndarray) -> np.ndarray:
    """T_base_flange of the chain ``kin`` at joint readings ``q`` (7,): body by body, its offset and
    rotation in the parent, then its joint's turn about z by q_i − joint_ref_i."""
    return chain_fk_many(kin, np.asarray(q, np.float64)[None])[0]


def chain_fk_many(kin: ArmKinematics, qs: np.ndarray) -> np.ndarray:
    """``chain_fk`` at many readings ``qs`` (M, 7) at once: (M, 4, 4)."""
    qs = np.atleast_2d(np.asarray(qs, np.float64))
    M = len(qs)
    T = np.broadcast_to(np.eye(4), (M, 4, 4)).copy()
    for i in range(7):
        a = qs[:, i] - kin.joint_ref[i]
        c, s = np.cos(a), np.sin(a)
        B = np.zeros((M, 4, 4))
        R0 = _quat_matrix(kin.body_quat[i])
        Rz = np.zeros((M, 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        B[:, :3, :3] = R0 @ Rz
        B[:, :3, 3], B[:, 3, 3] = kin.body_pos[i], 1.0
        T = T @ B
    return T @ spatial.transform_from(p=FLANGE_POS)


def unseen_base_motion(true: ArmKinematics, believed: ArmKinematics) -> np.ndarray:
    """G with chain_fk(true, q) ≈ G chain_fk(believed, q) when links 2-7 agree: joint 1's zero and
    link 1's offset, which a camera on the arm looking at a fixed target cannot tell from a move of
    the target (joint 1's axis is the base z): G = Tr(p1) Rz(−Δq1) Tr(−p̂1)."""
    Rz = rot_z(-float(true.joint_ref[0] - believed.joint_ref[0]))
    R1t, R1b = _quat_matrix(true.body_quat[0]), _quat_matrix(believed.body_quat[0])
    return (spatial.transform_from(R1t @ Rz, true.body_pos[0])
            @ spatial.invert(spatial.transform_from(R1b, believed.body_pos[0])))


def flange_errors(true: ArmKinematics, believed: ArmKinematics, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per configuration (N, 7): the flange position error (m) and rotation error (rad) of the arm
    ``true`` against the model ``believed`` at the same joint readings."""
    errors = np.array([spatial.pose_error(chain_fk(true, q), chain_fk(believed, q)) for q in qs])
    return errors[:, 0], errors[:, 1]


def flange_error_rms(true: ArmKinematics, believed: ArmKinematics) -> tuple[float, float]:
    """How far ``believed`` puts the flange from ``true``: RMS position (mm) and rotation (deg)
    over 50 fixed configurations uniform within the FR3's joint limits (seed 0, not a run's
    stream), the figure each cycle states its arm by."""
    from peghole.robots.fr3 import FR3_LIMITS

    qs = random_configurations(np.random.default_rng(0), 50, FR3_LIMITS.q_min, FR3_LIMITS.q_max)
    pos, rot = flange_errors(true, believed, qs)
    return float(np.sqrt(np.mean(pos**2)) * 1e3), float(np.degrees(np.sqrt(np.mean(rot**2))))


def random_configurations(rng: np.random.Generator, n: int, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(n, 7) joint readings uniform within [lower, upper]."""
    return rng.uniform(lower, upper, (n, len(lower)))


def apply_to_spec(spec, kin: ArmKinematics) -> None:
    """Give the MjSpec's FR3 (franky-sim's body and joint names) the geometry ``kin``: body offsets
    and joint references (MuJoCo: the body sits at its offset when qpos = ref, so a reading q
    turns the joint by q − ref)."""
    for i in range(7):
        spec.body(f"fr3_link{i + 1}").pos = kin.body_pos[i].tolist()
        spec.joint(f"fr3_joint{i + 1}").ref = float(kin.joint_ref[i])
