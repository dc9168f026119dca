"""The two arms the cycle drives through the same methods: the simulated FR3 (the MuJoCo
workcell, rebuilt per peg, with the truth beside it) and a real one (``peghole.hardware``: a
Franka through franky and a RealSense).

    q, t                       measured joints, robot clock (s)
    move(q, what), hold(s)     free motion within the FR3 limits; standing still
    phase(name, hole, t0)      one entry of the robot-time timeline
    capture(T_flange_cam)      one depth view, posed by the kinematics and the believed hand-eye
    close_on_peg(...)          the gripper closes on the peg in its rack slot
    robot                      the RobotInterface the insertion skill runs on
    recorder(record), judge()  the monitor of one insertion and the verdict on it
"""

from __future__ import annotations

import time

import numpy as np

from peghole import spatial
from peghole.cad.workpiece import Hole, Workpiece
from peghole.cell.cycle_config import CycleJob, RackConfig
from peghole.config import CameraConfig
from peghole.control.motion import joint_move, move_duration
from peghole.errors import RobotError


class _Timeline:
    def __init__(self) -> None:
        from peghole.robots import FR3Model

        self.model_free = FR3Model()  # the hand TCP as tool: free moves and the camera chain
        self.believed_kinematics = None  # the arm's geometry the cell believes (None: the URDF's)
        self.limits = self.model_free.limits
        self.timeline: list[dict] = []
        self.sim_wall = 0.0

    def believe_kinematics(self, kin) -> None:
        """From now on move, aim and pose the camera with the calibrated geometry ``kin``
        (``calibration.arm_kinematics``): the free-motion model and every controller model."""
        from peghole.robots import FR3Model

        self.believed_kinematics = kin
        self.model_free = FR3Model(kinematics=kin)

    def phase(self, name: str, hole: str | None, t0: float) -> None:
        self.timeline.append({"phase": name, "hole": hole, "t_start_s": round(t0, 4), "t_end_s": round(self.t, 4)})

    def _check_target(self, q1: np.ndarray, what: str) -> None:
        lim = self.limits
        if np.any(q1 < lim.q_min) or np.any(q1 > lim.q_max):
            raise RobotError(f"{what}: target configuration outside the FR3 joint limits")


class SimArm(_Timeline):
    """The simulated FR3: the current workcell (rebuilt per peg), free moves streamed to its 1 kHz
    joint interface, the camera ray cast from the true pose."""

    def __init__(self, job: CycleJob, part_true: Workpiece, T_base_part: np.ndarray, rng_cell, rng_camera,
                 q0: np.ndarray | None = None, t0: float = 0.0, others: list | None = None, kinematics=None,
                 T_base_table: np.ndarray | None = None) -> None:
        """``kinematics``: the simulated arm's own geometry (an uncalibrated arm,
        ``robots.kinematic_errors.ArmKinematics``; None: nominal), the same for every workcell built;
        ``T_base_table``: the table the camera sees (its top at z = 0; None: level at table_z_m)."""
        from peghole.robots import Q_HOME

        super().__init__()
        self.kinematics, self.T_base_table = kinematics, T_base_table
        self.others = list(others or [])  # (mesh, T_base_object): objects the camera sees (not simulated in MuJoCo)
        self.job, self.part, self.T_base_part, self.rng, self.rng_camera = job, part_true, T_base_part, rng_cell, rng_camera
        self.cell = self.build(part_true.holes[0].name, None, q=Q_HOME if q0 is None else q0, t0=t0)
        self.T_flange_cam_true = self.cell.scene.T_flange_camera
        self._camera = None
        self.tare_px = 0.0  # the depth's disparity offset the cell measured (calibration.tare), taken out of every frame

    def build(self, hole_name: str, T_flange_tip_true, q, t0):
        from peghole.sim.workcell import Workcell

        wcfg = self.job.workcell.model_copy(deep=True)
        if self.job.friction is not None:
            wcfg.friction = self.job.friction
        cell = Workcell(self.part, hole_name, wcfg, self.rng, T_base_part=self.T_base_part,
                        T_flange_tip_true=T_flange_tip_true, kinematics=self.kinematics)
        cell.reset(q, t0)
        return cell

    @property
    def t(self) -> float:
        return self.cell.time

    @property
    def q(self) -> np.ndarray:
        return self.cell.state().q

    @property
    def robot(self):
        return self.cell

    def controller_model(self, T_flange_tool: np.ndarray, payload=None):
        """The insertion skill's model of the simulated arm: the URDF with the MJCF's rotor
        inertia (the workcell's τ_J is the actuator torque of a model with rotors)."""
        from peghole.robots import FR3Model

        return FR3Model(T_flange_tool=T_flange_tool, payload=payload, kinematics=self.believed_kinematics)

    def move(self, q1: np.ndarray, what: str) -> None:
        """Joint-space minimum-jerk move to q1 at the configured share of the FR3 limits; refuses
        to start towards a configuration outside the joint limits, stops on a collision."""
        self._check_target(q1, what)
        q0 = self.q
        T = move_duration(q0, q1, self.limits, self.job.motion.speed_factor)
        t0, w0 = self.t, time.perf_counter()
        while self.t - t0 < T:
            q, dq = joint_move(q0, q1, T, self.t - t0 + self.cell.dt)
            self.cell.command(q, dq)
            self.cell.step()
            if self.cell.data.ncon and self.cell.robot_in_contact():
                self.hold(0.05)
                raise RobotError(f"{what}: the arm touched the part or the table (move stopped)")
        self.sim_wall += time.perf_counter() - w0

    def hold(self, seconds: float) -> None:
        q = self.cell.data.ctrl[self.cell._pos_act].copy()
        t0, w0 = self.t, time.perf_counter()
        while self.t - t0 < seconds:
            self.cell.command(q, np.zeros_like(q))
            self.cell.step()
        self.sim_wall += time.perf_counter() - w0

    def drive_and_report(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For a calibration session: move to q, settle, and return the true flange pose (the
        simulator's), the one the robot reports (its kinematics at the measured joints) and those
        joint readings.
        Between poses the hand goes up, across and down (a straight joint-space move between two
        views of a board on the table can sweep the fingers into the table)."""
        from peghole.control.motion import ik_any

        q = np.asarray(q, float)
        for T_from in (self.model_free.fk(self.q, "tool"), self.model_free.fk(q, "tool")):
            T_up = T_from.copy()
            T_up[2, 3] = max(T_up[2, 3] + 0.10, 0.45)
            sol = ik_any(self.model_free, T_up, [self.q, q])
            if sol.converged:
                self.move(sol.q, "calibration: up")
        self.move(q, "calibration pose")
        self.hold(self.job.motion.settle_s)
        q_read = self.q
        return self.cell.true_flange_pose(), self.model_free.fk(q_read, "flange"), q_read

    def capture(self, T_flange_cam: np.ndarray):
        """Ray cast from where the camera really is (the simulated flange and the true mount); the
        view carries where the cell believes it is (kinematics at the measured joints, believed
        hand-eye). In the hard world the D435's artifacts come around the camera's own noise."""
        from peghole.sensors.artifacts import captured
        from peghole.sensors.camera import View

        if self._camera is None:
            self._camera = camera_scene(self.part, self.T_base_part, self.job.scene.table_z_m, self.job.camera,
                                        self.others, self.T_base_table)
        scene, K = self._camera
        T_cam_true = self.cell.true_flange_pose() @ self.T_flange_cam_true
        T_cam_believed = self.model_free.fk(self.q, "flange") @ T_flange_cam
        depth, cos, _ = scene.render(T_cam_true, K)
        cam, art = self.job.camera, self.job.world.camera_artifacts()
        img = captured(depth, cos, K.fx, art, self.rng_camera, lambda z: cam.noisy(z, cos, K.fx, self.rng_camera),
                       self.job.scan.frames_per_view)
        if self.tare_px:
            from peghole.calibration.tare import untare

            img = untare(img, self.tare_px, K.fx, art.baseline_m)
        return View(img, K, T_cam_believed)

    def board_depth(self, T_cam_board_true: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, object]:
        """The depth frame (and the depth camera's intrinsics) of a calibration board seen from
        ``T_cam_board_true``: the board's plane, ray cast analytically like the board's image, through
        the same camera noise, artifacts and frame averaging as a scan view, with draws from ``rng``."""
        from peghole.calibration.tare import pixel_rays, plane_depth
        from peghole.sensors.artifacts import captured
        from peghole.sensors.camera import Intrinsics

        cam, art = self.job.camera, self.job.world.camera_artifacts()
        K = Intrinsics.from_fov(cam.width, cam.height, cam.hfov_deg)
        depth = plane_depth(T_cam_board_true, K)
        rays = pixel_rays(K)
        cos = np.abs(rays @ T_cam_board_true[:3, 2]) / np.linalg.norm(rays, axis=-1)
        img = captured(depth, cos, K.fx, art, rng, lambda z: cam.noisy(z, cos, K.fx, rng), self.job.scan.frames_per_view)
        return img, K

    def close_on_peg(self, hole: Hole, out, rng_grasp, T_turn: np.ndarray | None = None) -> None:
        """The fingers close (the arm holds still) and the peg is in the hand as the slot left it
        (``grasp_from_rack``; ``T_turn``: taken with the wrist turned, a keyed peg's 180 deg about
        its axis): the workcell is rebuilt with it, q and the clock carried over."""
        from peghole.robots.fr3 import T_FLANGE_HAND_TCP

        self.hold(self.job.rack.close_s)
        T_flange_tip_true, off, tilt = grasp_from_rack(T_FLANGE_HAND_TCP, self.job.workcell.grasp.stickout_m,
                                                       self.job.rack, rng_grasp)
        if T_turn is not None:
            T_flange_tip_true = T_flange_tip_true @ T_turn
        out.grasp_offset_mm, out.grasp_tilt_deg = off * 1e3, tilt
        self.cell = self.build(hole.name, T_flange_tip_true, self.q, self.t)

    def peg_radius(self, hole: Hole) -> float:
        return self.cell.scene.peg.radius

    def recorder(self, record: bool):
        from peghole.cell.insert_job import _Recorder

        return _Recorder(self.cell, record)

    def judge(self, res, rec, estimate: Hole, out, min_depth_m: float) -> bool:
        """The truth on the insertion: depth (at least ``min_depth_m``), released, out of contact;
        the hand's touch of the part."""
        from peghole.cell.insert_job import hand_overlap_m3, judge_insertion

        inserted, _, failure, depth = judge_insertion(self.cell, res, min_depth_m)
        out.failure_reason, out.depth_mm = failure, depth * 1e3
        out.peak_true_force_n = float(rec.peak_true_force)
        out.arrival_mm = float(rec.arrival_offset_m) * 1e3
        # the simulated hand collides only with the hole modules and the table: its touch of the part measured
        out.hand_overlap_mm3 = 1e9 * hand_overlap_m3(self.part.mesh, self.T_base_part, rec.T_base_flange,
                                                     self.cell.scene.finger_opening)
        if self.job.record:
            out.traces = rec.traces(res.log.arrays(), estimate)
        return inserted


class HardwareArm(_Timeline):
    """A real cell: ``robot`` (``peghole.hardware.franka.FrankaRobot``: RobotInterface + gripper +
    ``move_joints``) and ``camera`` (``peghole.hardware.realsense.RealSenseCamera``). The same
    cycle, the same skill; no truth, so a hole's verdict is the skill's own."""

    def __init__(self, job: CycleJob, robot, camera) -> None:
        super().__init__()
        self.job, self._robot, self.camera = job, robot, camera
        self._t0 = time.perf_counter()

    @property
    def t(self) -> float:
        return time.perf_counter() - self._t0  # the wall clock is the robot's time here

    @property
    def q(self) -> np.ndarray:
        return self._robot.state().q

    @property
    def robot(self):
        return self._robot

    def controller_model(self, T_flange_tool: np.ndarray, payload=None):
        """The insertion skill's model of this arm: without rotor inertia where the robot measures
        τ_J on the link side (a real Franka), with it where a simulator reports motor torque."""
        from peghole.robots import FR3Model

        return FR3Model(T_flange_tool=T_flange_tool, payload=payload,
                        armature=getattr(self._robot, "controller_armature", None), kinematics=self.believed_kinematics)

    def move(self, q1: np.ndarray, what: str) -> None:
        self._check_target(q1, what)
        try:
            self._robot.move_joints(np.asarray(q1, float), speed_factor=self.job.motion.speed_factor)
        except RobotError as e:
            raise RobotError(f"{what}: {e}") from e

    def hold(self, seconds: float) -> None:
        time.sleep(seconds)

    def drive_and_report(self, q: np.ndarray):
        raise RobotError("hand_eye.mode 'calibrate' is simulation only; on a real cell run `peghole calibrate "
                         "hand-eye --images DIR --robot-poses FILE` and pass --calibration FILE")

    def capture(self, T_flange_cam: np.ndarray):
        from peghole.sensors.camera import View

        depth = self.camera.capture()
        return View(depth, self.camera.intrinsics, self.model_free.fk(self.q, "flange") @ T_flange_cam)

    def close_on_peg(self, hole: Hole, out, rng_grasp, T_turn: np.ndarray | None = None) -> None:
        """The gripper closes on the peg (the wrist already turned by ``T_turn`` at the pick)."""
        peg_d = hole.diameter - self.job.workcell.clearance_m
        if not self._robot.grasp(peg_d, 20.0):
            raise RobotError(f"no peg for {hole.name} in its rack slot (the gripper closed on nothing)")

    def peg_radius(self, hole: Hole) -> float:
        return 0.5 * (hole.diameter - self.job.workcell.clearance_m)

    def recorder(self, record: bool):
        return None

    def judge(self, res, rec, estimate: Hole, out, min_depth_m: float) -> bool:
        out.failure_reason = res.failure_reason
        out.depth_mm = float(res.depth_m * 1e3)
        return bool(res.success)


def grasp_from_rack(T_flange_tcp: np.ndarray, stickout_m: float, rc: RackConfig,
                    rng: np.random.Generator) -> tuple[np.ndarray, float, float]:
    """T_flange_tip of a peg picked from its slot (``RackConfig``): play along the pads (TCP x),
    a centred remainder across them (TCP y, the closing direction), a tilt about the closing axis
    (the pads leave that rotation free). Returns (T_flange_tip, offset m, tilt deg)."""
    r, phi = rc.play_m * np.sqrt(rng.uniform()), rng.uniform(0.0, 2 * np.pi)
    off = np.array([r * np.cos(phi), rc.centring * r * np.sin(phi), 0.0])
    tilt = rng.uniform(-1.0, 1.0) * np.radians(rc.max_tilt_deg)
    T = (T_flange_tcp @ spatial.transform_from(p=off) @ spatial.transform_from(spatial.rotvec_to_matrix([0.0, tilt, 0.0]))
         @ spatial.transform_from(p=[0.0, 0.0, stickout_m]))
    nominal_tip = T_flange_tcp @ spatial.transform_from(p=[0.0, 0.0, stickout_m])
    return T, float(np.linalg.norm(T[:3, 3] - nominal_tip[:3, 3])), float(np.degrees(abs(tilt)))


def camera_scene(part: Workpiece, T_base_part: np.ndarray, table_z_m: float, camera: CameraConfig,
                 others: list | None = None, T_base_table: np.ndarray | None = None):
    """The ray-cast world of the simulated camera (table + the fabricated part + ``others``, the
    distractors as (mesh, T_base_object)) and its intrinsics. ``T_base_table``: the table's pose,
    its top at z = 0 (a tilted table); None: level at ``table_z_m``."""
    import trimesh

    from peghole.sensors.camera import Intrinsics
    from peghole.sensors.render import RaycastScene

    rs = RaycastScene()
    table = trimesh.creation.box((2.0, 2.0, 0.05))
    T_table = spatial.transform_from(p=[0.0, 0.0, table_z_m]) if T_base_table is None else T_base_table
    rs.add(table.vertices, table.faces, T_table @ spatial.transform_from(p=[0.5, 0.0, -0.025]), "table")
    rs.add(part.mesh.vertices, part.mesh.faces, T_base_part, "part")
    for k, (mesh, T) in enumerate(others or []):
        rs.add(mesh.vertices, mesh.faces, T, f"distractor{k}")
    return rs, Intrinsics.from_fov(camera.width, camera.height, camera.hfov_deg)
