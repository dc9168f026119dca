"""The simulated workcell: the one stateful wrapper around MuJoCo (model + data).

It is stepped in lockstep with the controller (no wall clock) and offers what the real FR3
offers, through the ``peghole.control.skill.RobotInterface`` protocol:

* ``state()`` — joint positions q, velocities q̇ and the link-side joint torque sensors τ_J
  (noise and a small bias included), nothing at the wrist;
* ``command(q_d, dq_d)`` — the 1 kHz joint position interface: the robot's own joint impedance
  ``τ = K (q_d − q) + D (q̇_d − q̇) + g(q)`` tracks it (gravity compensated by the "robot");
* ``step()`` — one 1 ms physics step; ``release()`` — open the gripper.

τ_J is what a torque sensor behind the gearbox reads: the motor torque (impedance + gravity
compensation) plus the joint friction and damping that MuJoCo applies, i.e. everything except
the rotor inertia, which the controller's model carries (``FR3Model`` armature), and the
external contact torques, which the observer is there to estimate.

The truth (for reports and tests only, never for the controller): ``true_tip_pose``,
``contact_force`` (from ``qfrc_constraint`` on the peg), ``hole_depth``, ``robot_in_contact``.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from peghole import spatial
from peghole.cad.workpiece import Hole, Workpiece
from peghole.robots.interface import RobotState
from peghole.errors import ConfigError, RobotError
from peghole.robots.fr3 import NQ, T_FLANGE_HAND_TCP
from peghole.sim.randomize import resting_pose
from peghole.sim.modules import ROBOT_BIT, ContactMaterial, PegGeometry
from peghole.sim.scene import SceneSpec, build_spec, module_geometry

try:  # the compiled torque sensor and contact force (the same bits as the numpy code they stand for)
    from peghole.control import kernels as _kernels
except ImportError:  # pragma: no cover - an install without numba
    _kernels = None

#: The FR3's default joint impedance (libfranka ``setJointImpedance``), N·m/rad, and a damping of
#: a tenth of it (N·m·s/rad, as franky-sim's servos): ~30–40 kN/m at the tip.
FRANKA_JOINT_STIFFNESS = (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0)
FRANKA_JOINT_DAMPING = (300.0, 300.0, 300.0, 250.0, 250.0, 200.0, 200.0)


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class GraspConfig(_Cfg):
    """How the peg sits in the hand: nominally along the hand TCP's z, ``stickout_m`` beyond the
    fingertip centre; the true grasp is off by ``offset_m`` and ``tilt_deg`` (random directions)."""

    stickout_m: float = Field(0.03, gt=0.0, lt=0.1, description="tip beyond the TCP along its z, m")
    offset_m: float = Field(0.0, ge=0.0, le=0.005, description="true tip offset from the nominal one, m")
    tilt_deg: float = Field(0.0, ge=0.0, le=5.0, description="true peg axis tilt from the nominal one, deg")

    def nominal_T_flange_tip(self) -> np.ndarray:
        """T_flange_tip the controller believes (metres)."""
        return T_FLANGE_HAND_TCP @ spatial.transform_from(p=[0.0, 0.0, self.stickout_m])

    def true_T_flange_tip(self, rng: np.random.Generator) -> np.ndarray:
        """The nominal tip moved by ``offset_m`` in a random direction and tilted by ``tilt_deg``
        about a random axis normal to the peg (about the tip)."""
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        a = rng.normal(size=2)
        axis = np.array([a[0], a[1], 0.0]) / np.linalg.norm(a)
        R = spatial.rotvec_to_matrix(axis * np.radians(self.tilt_deg))
        return self.nominal_T_flange_tip() @ spatial.transform_from(R, d * self.offset_m)


class TorqueSensorConfig(_Cfg):
    """Joint torque sensors τ_J: white noise and a constant bias per joint (drawn once)."""

    noise_Nm: float = Field(0.02, ge=0.0, le=1.0, description="standard deviation per sample, N·m")
    bias_Nm: float = Field(0.1, ge=0.0, le=2.0, description="bias drawn uniform in ±bias, N·m")


class WorkcellConfig(_Cfg):
    """The simulated cell (SI units; ``clearance_m`` is diametral: peg = hole − clearance)."""

    part_xy_m: tuple[float, float] = Field((0.5, 0.0), description="part frame origin on the table, m")
    part_yaw_deg: float = 0.0
    table_z_m: float = 0.0
    clearance_m: float = Field(0.0005, gt=0.0, lt=0.005, description="diametral clearance, m (0.5 mm)")
    chamfer_m: float = Field(0.0005, gt=0.0, lt=0.003)
    peg_length_m: float = Field(0.05, gt=0.01, lt=0.2)
    friction: float = Field(0.2, gt=0.0, le=1.5)
    solref: tuple[float, float] = (0.002, 1.0)
    solimp: tuple[float, float, float] = (0.0, 0.99, 0.0002)
    n_segments: int = Field(32, ge=24, le=128)
    grasp: GraspConfig = Field(default_factory=GraspConfig)
    torque_sensor: TorqueSensorConfig = Field(default_factory=TorqueSensorConfig)
    joint_stiffness: tuple[float, ...] = FRANKA_JOINT_STIFFNESS
    joint_damping: tuple[float, ...] = FRANKA_JOINT_DAMPING
    friction_residual: float = Field(0.2, ge=0.0, le=1.0, description="share of the MJCF joint friction the "
                                     "robot does not compensate (the FR3 compensates gravity and friction)")
    key_clearance_m: float = Field(0.0004, gt=0.0, lt=0.002, description="a keyed bore's peg: its key rib is "
                                   "the slot less this, in width and in reach (plug A's 2.6 mm rib in B's 3.0 mm "
                                   "slot, cad/plugs.py)")
    key_length_m: float = Field(0.03, gt=0.0, lt=0.2, description="a keyed peg's rib length from its tip, m")
    key_chamfer_m: float = Field(0.0005, ge=0.0, lt=0.002, description="a keyed peg's rib: its tip edges chamfered "
                                 "45° this much, as the peg's tip (a machined key's lead-in); 0: a sharp box (plug A "
                                 "of the plug cell, as measured there)")
    dt_s: float = Field(1e-3, gt=0.0, le=0.005)
    visual: bool = Field(False, description="keep the arm's visual meshes (rendering only; +1-2 s to compile)")
    multiccd: bool = Field(True, description="several contact points per convex pair (flat faces, line contacts)")

    @model_validator(mode="after")
    def _check(self):
        if len(self.joint_stiffness) != NQ or len(self.joint_damping) != NQ:
            raise ValueError(f"joint_stiffness and joint_damping need {NQ} entries (one per FR3 joint)")
        if self.clearance_m > 0.003:
            raise ValueError(f"clearance_m={self.clearance_m} looks like millimetres; give metres (0.0005)")
        return self


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """Evenly spaced indices as a slice (a cheaper assignment at 1 kHz), others as they are."""
    if len(idx) < 2:
        return idx
    step = int(idx[1] - idx[0])
    if step > 0 and np.array_equal(idx, idx[0] + step * np.arange(len(idx))):
        return slice(int(idx[0]), int(idx[-1]) + 1, step)
    return idx


class Workcell:
    """MuJoCo model + data of one trial, stepped by the controller (``RobotInterface``)."""

    #: callables ``hook(workcell)`` run after every physics step of every workcell (a video
    #: recorder: ``cell.video.filming``); empty by default
    step_hooks: list = []

    def __init__(self, workpiece: Workpiece, hole_name: str, config: WorkcellConfig | None = None,
                 rng: np.random.Generator | None = None, T_base_part: np.ndarray | None = None,
                 T_flange_tip_true: np.ndarray | None = None, kinematics=None, obstacles=()) -> None:
        """``T_flange_tip_true``: the grasp as a pick left it (the cycle); None draws it from
        ``config.grasp`` (offset and tilt in random directions). ``kinematics``: the simulated
        arm's own geometry (``robots.kinematic_errors.ArmKinematics``, an uncalibrated arm); None:
        the nominal FR3 of the MJCF. ``obstacles``: other objects on the table, (name, mesh,
        T_base_mesh) each (``SceneSpec.obstacles``)."""
        import mujoco

        self._mj = mujoco
        self.config = cfg = config or WorkcellConfig()
        rng = rng if rng is not None else np.random.default_rng(0)
        self.workpiece = workpiece
        self.hole = workpiece.hole(hole_name)  # part frame
        self.T_base_part = (resting_pose(workpiece, cfg.part_xy_m, np.radians(cfg.part_yaw_deg), cfg.table_z_m)
                            if T_base_part is None else spatial.check_transform(T_base_part, "T_base_part"))
        peg_radius = 0.5 * (self.hole.diameter - cfg.clearance_m)
        peg_half = None  # a square/rect hole gets a box peg, each side the hole's less the clearance
        if self.hole.size is not None:
            peg_half = tuple(0.5 * (s - cfg.clearance_m) for s in self.hole.size)
            peg_radius = float(np.hypot(*peg_half))
        if peg_radius <= cfg.chamfer_m or (peg_half is not None and min(peg_half) <= cfg.chamfer_m):
            raise ConfigError(f"clearance_m={cfg.clearance_m} leaves no peg for hole {hole_name!r} "
                              f"(diameter {self.hole.diameter} m)")
        self.T_flange_tip_nominal = cfg.grasp.nominal_T_flange_tip()
        self.T_flange_tip_true = (cfg.grasp.true_T_flange_tip(rng) if T_flange_tip_true is None
                                  else spatial.check_transform(T_flange_tip_true, "T_flange_tip_true"))
        self.scene = SceneSpec(
            workpiece=workpiece, T_base_part=self.T_base_part,
            peg=PegGeometry(peg_radius, cfg.peg_length_m, cfg.chamfer_m, half_size=peg_half, key=self._peg_key(),
                            key_length=min(cfg.key_length_m, 0.8 * cfg.peg_length_m), key_chamfer=cfg.key_chamfer_m),
            T_flange_peg=self.T_flange_tip_true,
            joint_stiffness=np.asarray(cfg.joint_stiffness), joint_damping=np.asarray(cfg.joint_damping),
            material=ContactMaterial(cfg.friction, tuple(cfg.solref), tuple(cfg.solimp)),
            n_segments=cfg.n_segments, finger_opening=min(0.04, peg_radius if peg_half is None else peg_half[1]),
            table_z=cfg.table_z_m, dt=cfg.dt_s,
            friction_residual=cfg.friction_residual, visual=cfg.visual, obstacles=tuple(obstacles))
        self.spec = build_spec(self.scene)
        if kinematics is not None:  # the hard world's arm: its links and joint zeros off the nominal
            from peghole.robots.kinematic_errors import apply_to_spec

            apply_to_spec(self.spec, kinematics)
        self.model = self.spec.compile()
        if not cfg.multiccd:
            self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._pos_act = np.array([m.actuator(f"position{i + 1}").id for i in range(NQ)])
        self._vel_act = np.array([m.actuator(f"velocity{i + 1}").id for i in range(NQ)])
        self._peg_body = m.body("peg").id
        self._tip_site = m.site("peg_tip").id
        self._flange_site = m.site("flange").id
        self._robot_geoms = np.array([g for g in range(m.ngeom) if m.geom_contype[g] & ROBOT_BIT])
        self._peg_geoms = np.array([m.geom("peg_tip").id, m.geom("peg_shaft").id]
                                   + ([m.geom("peg_key").id] if self.scene.peg.key is not None else []))
        self._tau_bias = rng.uniform(-1.0, 1.0, NQ) * cfg.torque_sensor.bias_Nm
        self._rng = rng
        self._tau_J = np.zeros(NQ)
        # qDeriv (sparse, MuJoCo's ∂f/∂q̇ of the implicit step) scattered into a dense (nv, nv)
        rows = np.repeat(np.arange(m.nv), m.D_rownnz)
        self._d_rows, self._d_cols = rows, m.D_colind.copy()
        self._qderiv = np.zeros((m.nv, m.nv))
        self._qderiv_dense = bool(m.nD == m.nv * m.nv and np.array_equal(m.D_colind, np.tile(np.arange(m.nv), m.nv)))
        self._fric = np.zeros(m.nv)
        self._fric_in_order = False
        self._jac = np.zeros((6, m.nv))
        self._jacp, self._jacr = self._jac[:3], self._jac[3:]  # mj_jacSite's two outputs, views into _jac
        self._released = False
        # the 1 kHz path: views into mjData (stable for the data's life) and the actuators' slices
        d = self.data
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._qfrc_actuator, self._qfrc_passive = d.qfrc_actuator, d.qfrc_passive
        self._qfrc_constraint = d.qfrc_constraint
        self._q_arm, self._dq_arm = d.qpos[:NQ], d.qvel[:NQ]
        self._dq_before = np.zeros(m.nv)
        self._qDeriv, self._nv = d.qDeriv, int(m.nv)  # (qDeriv's size is fixed: nD)
        self._pos_sl, self._vel_sl = _as_slice(self._pos_act), _as_slice(self._vel_act)
        self.use_kernels = _kernels is not None
        self.T_base_hole = self.T_base_part @ self.hole.frame()  # the truth: centre and axis
        self.module = module_geometry(self.hole, self.scene)

    def _peg_key(self) -> tuple[float, float] | None:
        """A keyed bore's peg rib (width, outer radius): the slot less ``key_clearance_m`` in both."""
        if self.hole.key is None:
            return None
        kw, kd = self.hole.key
        c = self.config.key_clearance_m
        return (kw - c, 0.5 * self.hole.diameter + kd - c)

    def key_misalignment_deg(self) -> float | None:
        """The truth: the angle about the bore axis from the true key slot to the peg's rib (deg,
        signed, right hand about the hole axis); None without a key."""
        if self.hole.key is None:
            return None
        a = self.T_base_hole[:3, 2]
        x_rib = self.true_tip_pose()[:3, 0]
        x_rib = x_rib - (x_rib @ a) * a
        x_key = self.T_base_hole[:3, 0]
        return float(np.degrees(np.arctan2(a @ np.cross(x_key, x_rib), x_key @ x_rib)))

    # --- RobotInterface -----------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def time(self) -> float:
        return float(self.data.time)

    def reset(self, q: np.ndarray, t0: float = 0.0) -> None:
        """Put the arm at rest at q (7,), commanding q; the clock starts at ``t0`` (s: a cycle
        that rebuilds the cell for the next peg keeps its robot time)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (NQ,):
            raise RobotError(f"Workcell.reset needs q of shape ({NQ},), got {q.shape}")
        self._mj.mj_resetData(self.model, self.data)
        self.data.qpos[:NQ] = q
        self.data.ctrl[self._pos_act] = q
        self.data.ctrl[self._vel_act] = 0.0
        self.data.time = float(t0)
        self._mj.mj_forward(self.model, self.data)
        if self.robot_in_contact():
            raise RobotError("Workcell.reset: the arm or peg starts in contact with the part; start higher up")
        self._tau_J = self._link_torque(self.data.qvel.copy())

    def state(self) -> RobotState:
        """q, q̇, τ_J (noisy, biased) and time, as the FR3 reports them."""
        noise_Nm = self.config.torque_sensor.noise_Nm
        tau = self._tau_J + self._tau_bias
        if noise_Nm:  # (τ_J + bias) + noise, as ever: the same bits with one array fewer
            tau += self._rng.normal(0.0, noise_Nm, NQ)
        return RobotState(self._q_arm.copy(), self._dq_arm.copy(), tau, self.data.time)

    def command(self, q_d: np.ndarray, dq_d: np.ndarray | None = None) -> None:
        """Joint position (and velocity) command for the next period."""
        q_d = np.asarray(q_d, dtype=np.float64)
        if q_d.shape != (NQ,) or not math.isfinite(q_d.dot(q_d)):
            raise RobotError(f"command: q_d must be {NQ} finite joint positions (rad), got {q_d}")
        self._ctrl[self._pos_sl] = q_d
        self._ctrl[self._vel_sl] = 0.0 if dq_d is None else dq_d

    def step(self) -> None:
        """One physics period; τ_J is the torque that acted over it (the observer pairs it with
        the state after the step). Then each of ``Workcell.step_hooks`` sees the cell."""
        if self.use_kernels:  # kernels.link_torque: _link_torque's bits
            dq_before = self._dq_before
            dq_before[:] = self._qvel
            d = self.data
            self._mj.mj_step(self.model, d)
            if self._qderiv_dense and self._fric_in_order and d.nf == NQ:  # _friction_rows' first branch
                _kernels.link_torque_dense(self._qfrc_actuator, self._qfrc_passive, d.efc_force, d.ne, self._qDeriv,
                                           self._nv, self._qvel, dq_before, NQ, self._tau_J)
            else:
                _kernels.link_torque(self._qfrc_actuator, self._qfrc_passive, self._friction_rows(),
                                     self._qderiv_matrix(), self._qvel, dq_before, NQ, self._tau_J)
        else:
            dq_before = self.data.qvel.copy()
            self._mj.mj_step(self.model, self.data)
            self._tau_J = self._link_torque(dq_before)
        for hook in Workcell.step_hooks:
            hook(self)

    def release(self) -> None:
        """Open the gripper: the peg stays where it is (it becomes part of the scene's truth) and
        the hand no longer carries it."""
        if self._released:
            return
        m = self.model
        self.released_T_base_tip = self.true_tip_pose()
        self.released_depth = self.hole_depth()
        for g in self._peg_geoms:
            m.geom_contype[g] = 0
            m.geom_conaffinity[g] = 0
            m.geom_rgba[g, 3] = 0.3
        m.body_mass[self._peg_body] = 1e-9
        m.body_inertia[self._peg_body] = 1e-12
        self._released = True

    @property
    def released(self) -> bool:
        return self._released

    # --- the truth (reports and tests only) -----------------------------------------------------
    def _link_torque(self, dq_before: np.ndarray) -> np.ndarray:
        """The joint torque that acted over the last step, as a link-side sensor reads it:
        actuators (impedance + gravity compensation) + damping + joint friction. MuJoCo's
        implicit integration applies the velocity-dependent part at the new velocity, so
        ``qDeriv (q̇⁺ − q̇)`` is added (qDeriv = ∂f/∂q̇, −D where an actuator is not clamped):
        without it the observer sees D·dt·q̈ (0.2–0.3 N·m per rad/s², more than the wrist's
        inertia) as an external torque. The momentum balance is then exact to 1e-13 N·m."""
        d = self.data
        D = self._qderiv_matrix()
        return (d.qfrc_actuator[:NQ] + d.qfrc_passive[:NQ] + self._friction_rows()
                + (D @ (d.qvel - dq_before))[:NQ])

    def _qderiv_matrix(self) -> np.ndarray:
        """qDeriv of the last step as a dense (nv, nv) matrix."""
        if self._qderiv_dense:  # the arm's qDeriv is stored dense, row by row
            return self.data.qDeriv.reshape(self.model.nv, self.model.nv)
        D = self._qderiv
        D[self._d_rows, self._d_cols] = self.data.qDeriv
        return D

    def true_tip_pose(self) -> np.ndarray:
        """T_base_tip of the true peg tip (z out of the tip)."""
        d = self.data
        return spatial.transform_from(d.site_xmat[self._tip_site].reshape(3, 3), d.site_xpos[self._tip_site])

    def true_flange_pose(self) -> np.ndarray:
        """T_base_flange of the simulated arm (the truth the eye-in-hand camera hangs from)."""
        d = self.data
        return spatial.transform_from(d.site_xmat[self._flange_site].reshape(3, 3), d.site_xpos[self._flange_site])

    def hole_depth(self) -> float:
        """How far the true tip is below the hole's entry face, along the true axis (m; < 0 above)."""
        if self._released:
            return float(self.released_depth)
        p = self.data.site_xpos[self._tip_site]
        return float((self.T_base_hole[:3, 3] - p) @ self.T_base_hole[:3, 2])

    def lateral_offset(self) -> float:
        """Distance of the true tip from the true hole axis, m."""
        p = self.data.site_xpos[self._tip_site] - self.T_base_hole[:3, 3]
        z = self.T_base_hole[:3, 2]
        return float(np.linalg.norm(p - (p @ z) * z))

    def contact_force(self) -> float:
        """Magnitude of the contact force on the robot (N): ``qfrc_constraint`` on the arm joints
        (joint friction removed) mapped to a wrench at the true tip, ``τ_c = Jᵀ h`` — cheap, ideal."""
        d = self.data
        if not d.ncon:
            return 0.0
        J = self._jac
        if self.use_kernels:  # kernels.contact_force: the numpy lines below, the same bits
            self._mj.mj_jacSite(self.model, d, self._jacp, self._jacr, self._tip_site)
            return _kernels.contact_force(J, self._qfrc_constraint, self._friction_rows(), NQ)
        tau_c = d.qfrc_constraint[:NQ] - self._friction_rows()
        self._mj.mj_jacSite(self.model, d, J[:3], J[3:], self._tip_site)
        Ja = J[:, :NQ]
        h = np.linalg.solve(Ja @ Ja.T, Ja @ tau_c)  # τ_c = Jᵀ h at the tip, least squares
        return float(np.linalg.norm(h[:3]))

    def _friction_rows(self) -> np.ndarray:
        """Joint friction torques of the last step (the frictionloss rows: one per dof), as a view
        to read at once (mjData's rows or a scratch buffer: the next step or call overwrites it)."""
        d = self.data
        ne, nf = d.ne, d.nf
        if nf == NQ and self._fric_in_order:  # one row per arm dof, in dof order (checked once)
            return d.efc_force[ne:ne + nf]
        out = self._fric
        out[:] = 0.0
        if nf:
            ids = d.efc_id[ne:ne + nf]
            out[ids] = d.efc_force[ne:ne + nf]
            self._fric_in_order = nf == NQ and bool(np.array_equal(ids, np.arange(NQ)))
        return out[:NQ]

    def robot_in_contact(self) -> bool:
        """True when any robot geom (links, hand, fingers, held peg) touches the part or table."""
        d = self.data
        if not d.ncon:
            return False
        c = d.contact
        g = np.concatenate([c.geom1[: d.ncon], c.geom2[: d.ncon]])
        return bool(np.isin(g, self._robot_geoms).any())

    def estimated_hole(self, position_error_m: float, axis_error_deg: float,
                       rng: np.random.Generator, yaw_error_deg: float = 0.0) -> Hole:
        """This cell's hole as a perception estimate would give it (``estimated_hole``)."""
        return estimated_hole(self.hole, self.T_base_part, position_error_m, axis_error_deg, rng, yaw_error_deg)


def estimated_hole(hole: Hole, T_base_part: np.ndarray, position_error_m: float, axis_error_deg: float,
                   rng: np.random.Generator, yaw_error_deg: float = 0.0) -> Hole:
    """``hole`` (part frame) of the part at ``T_base_part`` as a perception estimate would give it
    (base frame): the true centre moved in the entry plane by ``position_error_m`` in a random
    direction, the axis tilted by ``axis_error_deg`` about a random in-plane axis; a hole with a
    yaw (square/rect, keyed) has its x_axis turned by ``yaw_error_deg`` about the axis, the sign
    drawn last (a round hole draws nothing more)."""
    T = T_base_part @ hole.frame()
    phi = rng.uniform(0.0, 2 * np.pi)
    c = T[:3, 3] + spatial.rotate(T, np.array([np.cos(phi), np.sin(phi), 0.0])) * position_error_m
    psi = rng.uniform(0.0, 2 * np.pi)
    R = spatial.rotvec_to_matrix(spatial.rotate(T, np.array([np.cos(psi), np.sin(psi), 0.0]))
                                 * np.radians(axis_error_deg))
    if hole.x_axis is None:
        return hole.moved(c, R @ T[:3, 2])
    est = hole.transformed(T_base_part).moved(c, R @ T[:3, 2])
    sign = 1.0 if rng.uniform() < 0.5 else -1.0
    return est.turned(sign * np.radians(yaw_error_deg))
