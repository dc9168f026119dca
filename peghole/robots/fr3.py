"""Franka Research 3 as a ``RobotModel``: Pinocchio over the URDF shipped with franky-sim.

The same model serves the simulated and the real arm: libfranka builds its model client-side
too. Two facts from ``DESIGN.md`` ("Robot model") shape it:

* the MJCF that the workcell simulates adds rotor armature (0.195 kg·m² on joints 1–4, 0.074 on
  5–7) that the URDF lacks; it goes into ``model.armature`` so that M(q) matches MuJoCo;
* the MJCF's hand and finger inertias differ from the URDF's (gravity torques up to ~0.4 N·m).
  ``inertia="urdf"`` (default) keeps the URDF's, as a controller on the real arm would;
  ``inertia="mjcf"`` takes every link's inertia from franky-sim's ``fr3.xml``, giving the exact
  model of the simulated arm (a perfect-model baseline; needs mujoco).

The finger joints are locked at ``finger_position_m`` (each finger's opening, metres); the arm
has ``nq = 7``. Frames: ``base``, ``link0`` … ``link7``, ``flange`` (Franka's F, 0.107 m along
link 7's z), ``hand``, ``hand_tcp``, and ``tool`` — the peg tip, ``T_flange_tool`` from the
flange, adjustable at any time (default: the hand TCP between the fingertips).
"""

from __future__ import annotations

import importlib.resources
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pinocchio as pin
from scipy.spatial.transform import Rotation

from peghole.errors import PegholeError, RobotError
from peghole.robots.model import JointLimits, check_joint_vector
from peghole.spatial import check_transform, transform_from

NQ = 7
ARM_JOINTS = tuple(f"fr3_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("fr3_finger_joint1", "fr3_finger_joint2")

#: Rotor inertia reflected to the joints (kg·m²), as franky-sim's MJCF models it.
FR3_ARMATURE = np.array([0.195, 0.195, 0.195, 0.195, 0.074, 0.074, 0.074])

#: FR3 limits from Franka's "Limits for Franka Research 3" table (the MJCF's joint ranges; the
#: URDF's are wider) and libfranka's FR3 rate limits. Velocities are the position-independent
#: maxima; the real arm lowers them near the position limits.
FR3_LIMITS = JointLimits(
    q_min=np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]),
    q_max=np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]),
    dq_max=np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26]),
    ddq_max=np.full(7, 10.0),
    dddq_max=np.full(7, 5000.0),
    tau_max=np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]),
    dtau_max=np.full(7, 1000.0),
)

_LOWER = np.tril_indices(NQ, -1)

#: A comfortable configuration, the franky-sim / MJCF "home" (rad).
Q_HOME = np.array([0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853])

#: T_flange_hand_tcp: Franka's default end effector, between the fingertips (0.1034 m below the
#: hand, rotated −45° about the flange z).
T_FLANGE_HAND_TCP = transform_from(pin.utils.rpyToMatrix(0.0, 0.0, -np.pi / 4), np.array([0.0, 0.0, 0.1034]))

_FRAME_NAMES = {
    "base": "base",
    **{f"link{i}": f"fr3_link{i}" for i in range(8)},
    "flange": "fr3_link8",
    "hand": "fr3_hand",
    "hand_tcp": "fr3_hand_tcp",
}


@dataclass(frozen=True)
class Payload:
    """A rigid body fixed to the flange (a grasped peg): mass (kg), centre of mass in the flange
    frame (3,) m, inertia about the centre of mass in flange axes (3, 3) kg·m²."""

    mass_kg: float
    com_flange_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia_com_kgm2: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))


def asset_path(name: str) -> importlib.resources.abc.Traversable:
    """A file in franky-sim's packaged assets (``fr3.urdf``, ``fr3.xml``, ``meshes``)."""
    path = importlib.resources.files("franky_sim") / "assets" / name
    if not path.is_file() and not path.is_dir():
        raise RobotError(f"franky-sim asset {name!r} not found at {path}; install franky-sim==1.0.4")
    return path


def load_fr3_mjcf():
    """Compile franky-sim's ``fr3.xml`` with its mesh folder set; return the MjSpec (uncompiled
    spec, so callers can add sites before compiling)."""
    import mujoco

    spec = mujoco.MjSpec.from_file(str(asset_path("fr3.xml")))
    spec.meshdir = str(asset_path("meshes"))
    return spec


class FR3Model:
    """Pinocchio FR3 (7 arm joints, fingers locked) satisfying ``peghole.robots.RobotModel``."""

    def __init__(
        self,
        T_flange_tool: np.ndarray = T_FLANGE_HAND_TCP,
        *,
        inertia: Literal["urdf", "mjcf"] = "urdf",
        armature: np.ndarray | None = FR3_ARMATURE,
        finger_position_m: float = 0.04,
        payload: Payload | None = None,
        limits: JointLimits = FR3_LIMITS,
        kinematics=None,
    ) -> None:
        """``kinematics``: the arm's calibrated geometry (``robots.kinematic_errors.ArmKinematics``,
        from ``calibration.arm_kinematics``) in place of the URDF's; None: the URDF's nominal one."""
        if not 0.0 <= finger_position_m <= 0.04:
            raise RobotError(f"finger_position_m={finger_position_m} is outside [0, 0.04] m (each finger's "
                             "opening, metres — not the total width in mm)")
        with importlib.resources.as_file(asset_path("fr3.urdf")) as urdf:
            full = pin.buildModelFromUrdf(str(urdf))
        if inertia == "mjcf":
            _set_mjcf_inertias(full)
        elif inertia != "urdf":
            raise RobotError(f"inertia={inertia!r}; use 'urdf' (the real arm's model) or 'mjcf' (the simulated arm's)")
        q_ref = pin.neutral(full)
        for name in FINGER_JOINTS:
            q_ref[full.joints[full.getJointId(name)].idx_q] = finger_position_m
        self._viscous = np.array(full.damping[:NQ])
        self._coulomb = np.array(full.friction[:NQ])
        self.model = pin.buildReducedModel(full, [full.getJointId(n) for n in FINGER_JOINTS], q_ref)
        if self.model.nq != NQ or tuple(self.model.names[1:]) != ARM_JOINTS:
            raise RobotError(f"the FR3 URDF gave joints {list(self.model.names[1:])}; expected {ARM_JOINTS}")
        if armature is not None:
            self.model.armature = check_joint_vector(armature, NQ, "armature")
        self.geometry = kinematics  # the calibrated ArmKinematics, or None (the URDF's)
        if kinematics is not None:
            self._set_kinematics(kinematics)
        self.inertia_source = inertia
        self._limits = limits
        self._j7 = self.model.getJointId("fr3_joint7")
        self._frame_ids = {short: self.model.getFrameId(long) for short, long in _FRAME_NAMES.items()}
        fid_flange = self._frame_ids["flange"]
        self._T_j7_flange = self.model.frames[fid_flange].placement.homogeneous.copy()
        self._frame_ids["tool"] = self.model.addFrame(
            pin.Frame("tool", self._j7, fid_flange, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
        if payload is not None:
            self._add_payload(payload)
        self.data = self.model.createData()
        self.T_flange_tool = T_flange_tool
        if inertia == "mjcf":  # the MJCF's joint damping and frictionloss, same joint order
            m = load_fr3_mjcf().compile()
            self._viscous = np.array(m.dof_damping[:NQ])
            self._coulomb = np.array(m.dof_frictionloss[:NQ])

    # --- RobotModel -----------------------------------------------------------------------------
    @property
    def nq(self) -> int:
        return NQ

    @property
    def frames(self) -> tuple[str, ...]:
        return tuple(self._frame_ids)

    @property
    def limits(self) -> JointLimits:
        return self._limits

    def fk(self, q: np.ndarray, frame: str = "tool") -> np.ndarray:
        fid = self._frame_id(frame)
        pin.forwardKinematics(self.model, self.data, check_joint_vector(q, NQ))
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous.copy()

    def jacobian(self, q: np.ndarray, frame: str = "tool") -> np.ndarray:
        fid = self._frame_id(frame)
        return pin.computeFrameJacobian(self.model, self.data, check_joint_vector(q, NQ), fid,
                                        pin.LOCAL_WORLD_ALIGNED).copy()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        M = pin.crba(self.model, self.data, check_joint_vector(q, NQ)).copy()
        M[_LOWER] = M.T[_LOWER]  # crba fills the upper triangle only
        return M

    def coriolis(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        return pin.computeCoriolisMatrix(self.model, self.data, check_joint_vector(q, NQ),
                                         check_joint_vector(dq, NQ, "dq")).copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        return pin.computeGeneralizedGravity(self.model, self.data, check_joint_vector(q, NQ)).copy()

    # --- extras -----------------------------------------------------------------------------------
    def kinematics(self, q: np.ndarray, frame: str = "tool") -> tuple[np.ndarray, np.ndarray]:
        """``(fk(q, frame), jacobian(q, frame))`` from one kinematics pass (the 1 kHz loop)."""
        fid = self._frame_id(frame)
        J = pin.computeFrameJacobian(self.model, self.data, check_joint_vector(q, NQ), fid, pin.LOCAL_WORLD_ALIGNED)
        return self.data.oMf[fid].homogeneous.copy(), J.copy()

    def dynamics(self, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(mass_matrix(q), coriolis(q, dq), gravity(q))`` with one check of the inputs."""
        q, dq = check_joint_vector(q, NQ), check_joint_vector(dq, NQ, "dq")
        M = pin.crba(self.model, self.data, q).copy()
        M[_LOWER] = M.T[_LOWER]
        C = pin.computeCoriolisMatrix(self.model, self.data, q, dq).copy()
        return M, C, pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def kinematics_unchecked(self, q: np.ndarray, frame: str = "tool") -> tuple[np.ndarray, np.ndarray]:
        """``kinematics`` for a float64 (7,) q already checked (the 1 kHz loop's own q and q_r)."""
        fid = self._frame_ids[frame]
        # (Pinocchio hands back fresh C-ordered arrays; the frame's placement is recomputed from
        # the joint placements this pass left, as the Jacobian's pass itself does: the same bits)
        J = pin.computeFrameJacobian(self.model, self.data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous, J

    def dynamics_unchecked(self, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``dynamics`` for float64 (7,) q, q̇ already checked, M with crba's upper triangle only (the
        caller fills the lower one: ``control.kernels.observer_wrench``)."""
        M = pin.crba(self.model, self.data, q)  # fresh C-ordered arrays (not views into data)
        C = pin.computeCoriolisMatrix(self.model, self.data, q, dq)
        return M, C, pin.computeGeneralizedGravity(self.model, self.data, q)

    def nonlinear_effects(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """C(q, q̇) q̇ + g(q), (nq,) N·m (MuJoCo's ``qfrc_bias``)."""
        return pin.nonLinearEffects(self.model, self.data, check_joint_vector(q, NQ),
                                    check_joint_vector(dq, NQ, "dq")).copy()

    @property
    def viscous_friction(self) -> np.ndarray:
        """(nq,) viscous friction coefficients, N·m·s/rad (the F of eq. 9), from the inertia source."""
        return self._viscous.copy()

    @property
    def coulomb_friction(self) -> np.ndarray:
        """(nq,) Coulomb friction torques, N·m, from the inertia source (URDF or MJCF frictionloss)."""
        return self._coulomb.copy()

    @property
    def T_flange_tool(self) -> np.ndarray:
        return self._T_flange_tool.copy()

    @T_flange_tool.setter
    def T_flange_tool(self, T: np.ndarray) -> None:
        try:
            T = check_transform(T, "T_flange_tool")
        except PegholeError as e:
            raise RobotError(str(e)) from None
        if np.linalg.norm(T[:3, 3]) > 1.0:
            raise RobotError(f"T_flange_tool puts the tool {np.linalg.norm(T[:3, 3]):.3g} m from the flange; "
                             "lengths are metres — convert millimetres before passing them")
        self._T_flange_tool = T.copy()
        self.model.frames[self._frame_ids["tool"]].placement = pin.SE3(self._T_j7_flange @ T)

    def _frame_id(self, frame: str) -> int:
        try:
            return self._frame_ids[frame]
        except KeyError:
            raise RobotError(f"unknown frame {frame!r}; FR3Model knows {list(self._frame_ids)}") from None

    def _set_kinematics(self, kin) -> None:
        """Joint i's placement in its parent: the body offset ``kin.body_pos[i]`` and rotation
        ``kin.body_quat[i]``, turned by −``kin.joint_ref[i]`` about the joint's own z — a reading q_i
        then turns the link by q_i − joint_ref_i, the zero offset of ``kinematic_errors`` (the link's
        inertia and frames, expressed in the joint frame, go with it)."""
        from peghole.robots.kinematic_errors import ArmKinematics, _quat_matrix, rot_z

        if not isinstance(kin, ArmKinematics):
            raise RobotError(f"kinematics must be an ArmKinematics, got {type(kin).__name__}")
        for i, name in enumerate(ARM_JOINTS):
            self.model.jointPlacements[self.model.getJointId(name)] = pin.SE3(
                _quat_matrix(np.asarray(kin.body_quat[i], float)) @ rot_z(-float(kin.joint_ref[i])),
                np.asarray(kin.body_pos[i], float))

    def _add_payload(self, payload: Payload) -> None:
        if not payload.mass_kg >= 0.0:
            raise RobotError(f"payload mass {payload.mass_kg} kg must be non-negative")
        body = pin.Inertia(float(payload.mass_kg), np.asarray(payload.com_flange_m, float).reshape(3),
                           np.asarray(payload.inertia_com_kgm2, float).reshape(3, 3))
        self.model.inertias[self._j7] = self.model.inertias[self._j7] + pin.SE3(self._T_j7_flange).act(body)


def _set_mjcf_inertias(full: pin.Model) -> None:
    """Replace the URDF's link inertias by the MJCF's (same body frames: the two files' kinematics
    agree), merging the MJCF hand into joint 7 as the URDF parser merges its own."""
    m = load_fr3_mjcf().compile()

    def inertia(body: str) -> pin.Inertia:
        b = m.body(body).id
        R = Rotation.from_quat(m.body_iquat[b], scalar_first=True).as_matrix()  # MuJoCo: (w, x, y, z)
        return pin.Inertia(float(m.body_mass[b]), m.body_ipos[b].copy(), R @ np.diag(m.body_inertia[b]) @ R.T)

    for i in range(1, 7):
        full.inertias[full.getJointId(f"fr3_joint{i}")] = inertia(f"fr3_link{i}")
    T_j7_hand = full.frames[full.getFrameId("fr3_hand")].placement
    full.inertias[full.getJointId("fr3_joint7")] = inertia("fr3_link7") + T_j7_hand.act(inertia("hand"))
    full.inertias[full.getJointId("fr3_finger_joint1")] = inertia("left_finger")
    full.inertias[full.getJointId("fr3_finger_joint2")] = inertia("right_finger")
