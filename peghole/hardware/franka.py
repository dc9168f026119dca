"""The Franka FR3 behind ``peghole.control.skill.RobotInterface``, on franky-control 2.0.

``FrankaRobot`` offers what the simulated workcell offers — ``dt``, ``state()`` (q, q̇, τ_J, robot
time), ``command(q_d, dq_d)``, ``step()``, ``release()`` — plus what the assembly cycle needs on a
real cell: ``grasp``, ``open_gripper``, ``move_joints`` (point-to-point with the vendor's motion
generator), ``model_terms`` (the model libfranka provides), ``recover``, ``reconnect``, ``close``.
The insertion law runs unchanged on it::

    with FrankaRobot("172.16.0.2") as robot:
        robot.move_joints(q_above_hole, speed_factor=0.1)
        result = InsertionSkill(robot=robot, model=FR3Model(T_flange_tip, armature=robot.controller_armature),
                                ...).run()

**Why franky, and which real-time mode.** franky-control ships libfranka in a wheel and offers, as
motions, an online *joint impedance* controller whose reference is published from a user thread
(``JointImpedanceTrackingMotion.set_reference(JointReference(q, dq))``). That is exactly the
interface the skill and the simulation use (a joint impedance tracking ``q_d``, ``q̇_d``, gravity
compensated by the robot), and it keeps Python *out of* the 1 kHz loop: franky's C++ control
thread computes τ = K (q_d − q) + D (q̇_d − q̇) + Coriolis every millisecond from the latest
reference, rate-limits it (``max_delta_tau``), adds soft joint-limit repulsion, and the robot adds
gravity. A Python hiccup (GC, a slow Pinocchio call) therefore holds the last reference for a
period instead of missing a packet. The alternatives were worse: pylibfranka's
``readOnce``/``writeOnce`` loop (and franky's per-tick callbacks in torque mode) put the
interpreter inside the deadline — every late period counts against
``control_command_success_rate`` and ends in ``communication_constraints_violation`` — and
pylibfranka deadlocks with franky-sim in one process (DESIGN.md); a joint *position* motion
generator needs a jerk-limited signal that CLIK output at 1 kHz does not guarantee
(``joint_motion_generator_*_discontinuity`` reflexes).

How the skill's loop maps onto it: the first ``command()`` starts the tracking motion
asynchronously (its reference set first, so it starts where the arm is); every ``command()``
validates and publishes the reference; ``step()`` blocks until franky reports the *next* control
tick (a per-cycle callback, relayed by franky to a Python thread outside the RT loop) and raises
if the motion died (reflex, network). ``state()`` is the state of the last tick; its ``t`` is the
robot's own clock; the skill's timeouts run in the skill's clock, robot time less the ticks its loop
missed (caveat 2). Any non-streaming call
(``move_joints``, ``close``) first ends the stream with ``TorqueStopMotion`` (a damped ramp-down).

**Real-time caveats.** (1) The robot PC needs a PREEMPT_RT kernel for the 1 kHz loop
(``realtime: enforce``, the default; ``ignore`` only for simulators). (2) The skill's period is
1 ms *nominal*: if one iteration of Python takes longer than a period, ``step()`` returns at the
next tick franky relays. The law runs in its own periods: the skill's clock advances one ``dt`` per
iteration (the missed ticks are left out of it and counted in ``SkillResult.periods_slipped``), so
a slow loop slows the motion down instead of letting the trajectory run ahead of the integrated
reference (which then demanded joint speeds past the guard) — keep the machine otherwise idle;
``ticks_missed`` counts the skipped ticks.
(3) The joint impedance is a client-side torque law, so its gains must be discrete-time stable
with the rotor inertia (D·dt/I < 2): the defaults are libfranka's joint-impedance example gains
(600…50 N·m/rad, critical damping), lower than the simulated workcell's (the robot's internal
controller, 3000…2000). (4) On Ctrl-C a SIGINT handler (installed while streaming or moving, main
thread only) ends the motion — ``TorqueStopMotion`` while streaming, the vendor's stop motion in a
PTP move — and then raises ``KeyboardInterrupt``. It is no safety function: the enabling device
and the robot's own collision reflexes (thresholds set at connect) are.

**Safety checks before every command** (``RobotError`` with the value and the limit): finite
values of the right shape; joints inside the FR3 limits minus a margin; the commanded joint speed
below a fraction of the FR3's limits; consecutive references at most ``max_reference_step_rad``
apart (a glitch or a unit error, not a motion); the reference within ``max_tracking_error_rad`` of the measured joints; the flange inside the configured
workspace box; the external force the robot estimates (``O_F_ext_hat_K``) below
``max_external_force_N``. Connect sets the collision thresholds and runs the automatic error
recovery when the robot reports errors; a reflex during a motion is recovered automatically once
(``recover_on_reflex``) and reported.
"""

from __future__ import annotations

import math
import signal
import socket
import threading
import time
from contextlib import contextmanager
from typing import Any, Iterator

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from peghole.robots.interface import RobotState
from peghole.errors import RobotError

NQ = 7
FCI_PORT = 1337  # libfranka's command port on the robot (the gripper's is 1338)
#: libfranka's joint-impedance example gains, N·m/rad (damping: critical, 2 sqrt(K)).
DEFAULT_JOINT_STIFFNESS = (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0)
STANDSTILL_WINDOW_S = 0.05  # robot time over which "at rest" (standstill_rad_s) is judged


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CollisionConfig(_Cfg):
    """The robot's collision reflex thresholds (``set_collision_behavior``): contact is flagged
    above the lower, the reflex stops the arm above the upper. Joint torques N·m, wrench N / N·m."""

    lower_torque_Nm: tuple[float, ...] = (20.0,) * NQ
    upper_torque_Nm: tuple[float, ...] = (40.0,) * NQ
    lower_force_N: tuple[float, ...] = (20.0,) * 6
    upper_force_N: tuple[float, ...] = (40.0,) * 6

    @model_validator(mode="after")
    def _sizes(self) -> "CollisionConfig":
        if len(self.lower_torque_Nm) != NQ or len(self.upper_torque_Nm) != NQ:
            raise ValueError(f"collision torque thresholds need {NQ} values (one per joint)")
        if len(self.lower_force_N) != 6 or len(self.upper_force_N) != 6:
            raise ValueError("collision force thresholds need 6 values (fx fy fz mx my mz)")
        if any(lo > up for lo, up in zip(self.lower_torque_Nm + self.lower_force_N,
                                         self.upper_torque_Nm + self.upper_force_N)):
            raise ValueError("every lower collision threshold must be <= its upper threshold")
        return self


class FrankaConfig(_Cfg):
    """How ``FrankaRobot`` connects, streams and what it refuses."""

    realtime: str = Field("enforce", pattern="^(enforce|ignore)$",
                          description="enforce: fail without a real-time kernel; ignore: simulators only")
    torque_side: str = Field("link", pattern="^(link|motor)$",
                             description="where tau_J is measured. link: behind the gearbox, as on a real Franka "
                                         "— the controller's model then carries no rotor inertia (with it, "
                                         "-I_a q'' reads as external torque); motor: the actuator torque of a "
                                         "simulator that models the rotors (franky-sim simulates the MJCF)")
    connect_timeout_s: float = Field(3.0, gt=0.0, le=60.0, description="TCP probe of the FCI port before libfranka")
    relative_dynamics_factor: float = Field(0.1, gt=0.0, le=1.0,
                                            description="default speed/acceleration/jerk fraction of PTP moves")
    ptp_tolerance_rad: float = Field(0.01, gt=0.0, le=0.1, description="a PTP move must end this close (per joint)")
    ptp_settle_s: float = Field(1.0, ge=0.0, le=10.0,
                                description="wait at most this long (robot time) for the arm to come to rest")
    standstill_rad_s: float = Field(0.005, gt=0.0, le=0.1,
                                    description="a PTP move has ended when every joint's mean speed over 50 ms is below this")
    collision: CollisionConfig = CollisionConfig()
    joint_stiffness: tuple[float, ...] = DEFAULT_JOINT_STIFFNESS
    joint_damping: tuple[float, ...] | None = Field(None, description="None: critical damping 2 sqrt(K)")
    max_speed_fraction: float = Field(0.5, gt=0.0, le=1.0, description="of the FR3 joint speed limits")
    joint_margin_rad: float = Field(0.02, ge=0.0, le=0.2, description="kept from every joint limit")
    max_reference_step_rad: float = Field(0.01, gt=0.0, le=0.1, description="|q_d - previous q_d| per period")
    max_tracking_error_rad: float = Field(0.1, gt=0.0, le=0.5, description="|q_d - q| allowed per joint")
    max_external_force_N: float = Field(60.0, gt=0.0, le=200.0, description="estimated |f_ext| at the EE")
    workspace_min_m: tuple[float, float, float] = (-0.95, -0.95, -0.05)
    workspace_max_m: tuple[float, float, float] = (0.95, 0.95, 1.3)
    state_timeout_s: float = Field(0.2, gt=0.0, le=5.0, description="step() fails without a tick for this long")
    stop_timeout_s: float = Field(3.0, gt=0.0, le=60.0, description="the stream's damped ramp-down must end within "
                                  "this (wall clock); else a hard stop, waited on as long again")
    recover_on_reflex: bool = True
    gripper: bool = True
    gripper_speed_m_s: float = Field(0.05, gt=0.0, le=0.2)
    grasp_epsilon_m: float = Field(0.004, ge=0.0, le=0.04, description="held: fingers within this of the part width")
    grasp_squeeze_m: float = Field(0.01, gt=0.0, le=0.04, description="the hand's target is this much narrower")
    max_grasp_force_N: float = Field(70.0, gt=0.0, le=140.0, description="Franka Hand: 70 N continuous")

    @model_validator(mode="after")
    def _check(self) -> "FrankaConfig":
        if len(self.joint_stiffness) != NQ or (self.joint_damping is not None and len(self.joint_damping) != NQ):
            raise ValueError(f"joint_stiffness / joint_damping need {NQ} values")
        if any(a >= b for a, b in zip(self.workspace_min_m, self.workspace_max_m)):
            raise ValueError("workspace_min_m must be below workspace_max_m on every axis")
        return self


# --- franky's exceptions as messages an integrator can act on -----------------------------------------------
def explain(e: BaseException, host: str) -> RobotError:
    """A RobotError that says what went wrong with the robot at ``host`` and what to do."""
    import franky

    msg = str(e).strip() or type(e).__name__
    low = msg.lower()
    if isinstance(e, franky.IncompatibleVersionException):
        return RobotError(f"robot {host}: {msg}. The libfranka inside franky-control {_franky_version()} does not "
                          "speak this robot's system version; install the franky-control build for your firmware "
                          "(see docs/hardware.md) or update the robot")
    if isinstance(e, franky.RealtimeException):
        return RobotError(f"robot {host}: {msg}. The control PC has no real-time kernel or the user may not set "
                          "real-time priority: install a PREEMPT_RT kernel and add the user to the 'realtime' group "
                          "(limits.conf rtprio 99), or set realtime: ignore for simulators only")
    if "refused" in low:
        return RobotError(f"robot {host} refused the FCI connection ({msg}). FCI is not enabled: open Desk "
                          f"(https://{host}), unlock the joints and activate FCI (sidebar → Activate FCI); "
                          "make sure the FCI feature is installed and no other program is connected")
    if isinstance(e, franky.NetworkException) or "timeout" in low or "unreachable" in low:
        return RobotError(f"robot {host} is unreachable ({msg}). Check the Ethernet cable goes to the Control's "
                          "LAN port (not the arm base), that this PC has a static address in the robot's subnet "
                          f"(e.g. 172.16.0.1/24), and `ping {host}`")
    if "current mode" in low or "not possible" in low or "brake" in low:
        return RobotError(f"robot {host} rejected the command ({msg}). The brakes are probably locked, the user stop "
                          "is pressed or the robot is not in Execution mode: unlock the joints in Desk, release the "
                          "external enabling/user stop (lights blue/white) and retry")
    if isinstance(e, franky.ControlException):
        return RobotError(f"robot {host}: motion aborted ({msg}). A reflex stopped the arm (collision threshold, "
                          "joint or Cartesian limit, or a discontinuous command); check the path, the collision "
                          "thresholds and the load, then call recover()")
    if isinstance(e, franky.GripperException):
        return RobotError(f"gripper at {host}: {msg}. Check the Franka Hand is attached, homed (Desk) and not blocked")
    return RobotError(f"robot {host}: {type(e).__name__}: {msg}")


def _franky_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("franky-control")
    except PackageNotFoundError:
        return "?"


def probe_fci(host: str, timeout_s: float = 3.0, port: int = FCI_PORT) -> str | None:
    """None when something accepts TCP on the FCI port of ``host``; else why not (one line)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except ConnectionRefusedError:
        return (f"robot {host} refused a connection on the FCI port {port}: FCI is not enabled (Desk → Activate "
                "FCI) or the address is not the robot's Control")
    except (socket.timeout, TimeoutError):
        return (f"robot {host} did not answer on port {port} within {timeout_s:.1f} s: it is unreachable — check the "
                f"cable (Control LAN port), this PC's static address in the robot's subnet and `ping {host}`")
    except OSError as e:
        return (f"robot {host} is unreachable ({e.strerror or e}): check the cable, this PC's network settings and "
                f"`ping {host}`")


def _join_stop(robot: Any, timeout_s: float) -> bool:
    """``join_motion`` for a stop motion queued here or by the Ctrl-C handler: the motion it
    preempted reports "Move command preempted" when joined — that is the stop working, not a
    fault — so wait on for the stop motion itself. (Joined before the stop motion has ended,
    which on a busy machine is often, that report used to surface as a reflex.)"""
    import franky

    end = time.monotonic() + timeout_s
    while True:
        try:
            return bool(robot.join_motion(max(0.0, end - time.monotonic())))
        except franky.ControlException as e:
            if "preempted" not in str(e).lower() or time.monotonic() > end:
                raise


# --- the driver ------------------------------------------------------------------------------------------------
class FrankaRobot:
    """One FR3 (and its Franka Hand) over FCI, as a ``RobotInterface``. See the module docstring."""

    @property
    def controller_armature(self):
        """The rotor inertia the controller's model of this robot must carry (``FR3Model(armature=)``):
        none for a link-side τ_J (a real Franka), the MJCF's for a simulator's motor-side torque."""
        from peghole.robots.fr3 import FR3_ARMATURE

        return None if self.config.torque_side == "link" else FR3_ARMATURE

    def __init__(self, host: str, config: FrankaConfig | None = None) -> None:
        from peghole.robots.fr3 import FR3_LIMITS, FR3Model

        self.host = str(host)
        self.config = config or FrankaConfig()
        self.limits = FR3_LIMITS
        self._kin = FR3Model()  # flange kinematics for the workspace check
        self._lock = threading.Condition()
        self._robot: Any = None
        self._gripper: Any = None
        self._motion: Any = None
        self._tick: Any = None  # the franky RobotState of the last relayed tick
        self._tick_seq = 0
        self._seen_seq = 0
        self._last_t = -1.0
        self._q_cmd: np.ndarray | None = None
        self._old_sigint: Any = None
        self.ticks_missed = 0
        self.recoveries = 0
        self.connect()

    # --- connection --------------------------------------------------------------------------------
    def connect(self) -> None:
        """Probe the FCI port, connect, set the collision thresholds, recover from errors, open
        the gripper connection. RobotError with what to do when any of it fails."""
        import franky

        cfg = self.config
        why = probe_fci(self.host, cfg.connect_timeout_s)
        if why is not None:
            raise RobotError(why)
        rt = franky.RealtimeConfig.Enforce if cfg.realtime == "enforce" else franky.RealtimeConfig.Ignore
        try:
            # the global factor multiplies every motion's own; PTP moves pass theirs (move_joints)
            self._robot = franky.Robot(self.host, relative_dynamics_factor=1.0, realtime_config=rt)
            c = cfg.collision
            self._robot.set_collision_behavior(list(c.lower_torque_Nm), list(c.upper_torque_Nm),
                                               list(c.lower_force_N), list(c.upper_force_N))
            if self._robot.has_errors:
                self._robot.recover_from_errors()
                self.recoveries += 1
        except Exception as e:  # franky raises its own types; all become one clear RobotError
            self._robot = None
            raise explain(e, self.host) from e
        if cfg.gripper:
            try:
                self._gripper = franky.Gripper(self.host)
            except Exception as e:
                self._robot = None
                raise RobotError(f"{explain(e, self.host)} (set gripper: false to run without the hand)") from e

    def reconnect(self) -> None:
        """Close and connect again (after a network loss or a restart of the robot)."""
        self.close()
        self.connect()

    def close(self) -> None:
        """End any motion and drop the connection (idempotent)."""
        if self._robot is not None:
            try:
                self.stop_streaming()
            finally:
                self._restore_sigint()
                self._robot = self._gripper = self._motion = None

    def __enter__(self) -> "FrankaRobot":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self._robot is not None

    def _live(self) -> Any:
        if self._robot is None:
            raise RobotError(f"robot {self.host} is not connected (closed); call reconnect()")
        return self._robot

    # --- RobotInterface ------------------------------------------------------------------------------
    @property
    def dt(self) -> float:
        return 0.001

    @property
    def streaming(self) -> bool:
        return self._motion is not None

    def state(self) -> RobotState:
        """q, q̇, τ_J (link-side torque sensors) and the robot's clock t (s): of the last control
        tick while streaming, else read now."""
        s = self._tick if (self.streaming and self._tick is not None) else self._read()
        return RobotState(np.array(s.q, dtype=np.float64), np.array(s.dq, dtype=np.float64),
                          np.array(s.tau_J, dtype=np.float64), s.time.to_sec())

    def raw_state(self) -> Any:
        """franky's full RobotState (O_T_EE, O_F_ext_hat_K, errors, robot_mode, …), read now."""
        return self._read()

    def _read(self) -> Any:
        try:
            return self._live().state
        except RobotError:
            raise
        except Exception as e:
            raise explain(e, self.host) from e

    def command(self, q_d: np.ndarray, dq_d: np.ndarray | None = None) -> None:
        """Joint positions (rad) and velocities (rad/s) the joint impedance tracks from the next
        tick; checked first (module docstring). Starts the 1 kHz stream on first use."""
        import franky

        q_d = np.asarray(q_d, dtype=np.float64).reshape(-1)
        dq_d = np.zeros(NQ) if dq_d is None else np.asarray(dq_d, dtype=np.float64).reshape(-1)
        s = self._tick if (self.streaming and self._tick is not None) else self._read()
        self.check_command(q_d, dq_d, s)
        ref = franky.JointReference(q_d, dq_d)
        if not self.streaming:
            self._start_stream(ref)
        else:
            try:
                self._motion.set_reference(ref)
            except Exception as e:
                raise explain(e, self.host) from e
        self._q_cmd = q_d

    def step(self) -> None:
        """Block until the robot's next control tick (robot time advances by >= 1 ms); raise if
        the stream died (reflex, network) or no tick came within ``state_timeout_s``."""
        if not self.streaming:  # nothing commanded yet: let a period pass on the wall clock
            time.sleep(self.dt)
            return
        deadline = time.monotonic() + self.config.state_timeout_s
        with self._lock:
            while self._tick_seq <= self._seen_seq:
                left = deadline - time.monotonic()
                if left <= 0.0 or not self._lock.wait(min(left, 0.02)):
                    self._check_motion_alive()
                    if time.monotonic() >= deadline:
                        raise RobotError(f"robot {self.host}: no control tick for {self.config.state_timeout_s} s "
                                         "while streaming; the connection or the control loop stalled")
            self.ticks_missed += self._tick_seq - self._seen_seq - 1
            self._seen_seq = self._tick_seq

    def release(self) -> None:
        """Open the gripper (the skill's release)."""
        self.open_gripper()

    # --- the gripper -----------------------------------------------------------------------------------
    def _hand(self) -> Any:
        self._live()
        if self._gripper is None:
            raise RobotError(f"robot {self.host} was connected without the gripper (gripper: false)")
        return self._gripper

    def open_gripper(self) -> None:
        g = self._hand()
        with self._sigint_guard():
            try:
                ok = g.open(self.config.gripper_speed_m_s)
            except Exception as e:
                raise explain(e, self.host) from e
        if not ok:
            raise RobotError(f"gripper at {self.host} did not open (width {g.width * 1e3:.1f} mm); is it blocked?")

    def grasp(self, width_m: float, force_N: float) -> bool:
        """Close on a part ``width_m`` wide with ``force_N``; True when the fingers stopped on
        something within ``grasp_epsilon_m`` of that width.

        The hand reports success whenever it ends near its *target*, with or without an object,
        so the target is ``grasp_squeeze_m`` narrower than the part and "held" means the fingers
        stopped at the part (width ≥ width_m − ε), not at the target."""
        g = self._hand()
        width_m, force_N = float(width_m), float(force_N)
        if not (0.0 <= width_m <= 0.08):
            raise RobotError(f"grasp width {width_m} m is outside the Franka Hand's 0…0.08 m (metres, not mm)")
        if not (0.0 < force_N <= self.config.max_grasp_force_N):
            raise RobotError(f"grasp force {force_N} N is outside (0, {self.config.max_grasp_force_N}] N")
        eps, squeeze = self.config.grasp_epsilon_m, self.config.grasp_squeeze_m
        target = max(0.0, width_m - squeeze)
        with self._sigint_guard():
            try:
                ok = bool(g.grasp(target, self.config.gripper_speed_m_s, force_N,
                                  epsilon_inner=eps, epsilon_outer=width_m - target + eps))
                width = float(g.width)
            except Exception as e:
                raise explain(e, self.host) from e
        return ok and width >= width_m - eps

    @property
    def gripper_width(self) -> float:
        return float(self._hand().width)

    # --- point-to-point ---------------------------------------------------------------------------------
    def move_joints(self, q: np.ndarray, speed_factor: float | None = None, timeout_s: float = 60.0) -> None:
        """A PTP move to q (7,) rad with franky's time-optimal, jerk-limited joint motion
        (``JointMotion``) at ``speed_factor`` of the FR3's velocity/acceleration/jerk limits;
        ends any stream first. Returns when the arm has arrived and is at rest; RobotError otherwise."""
        import franky

        q = np.asarray(q, dtype=np.float64).reshape(-1)
        f = self.config.relative_dynamics_factor if speed_factor is None else float(speed_factor)
        if not (0.0 < f <= 1.0):
            raise RobotError(f"speed_factor {f} must be in (0, 1] (a fraction of the FR3's limits)")
        self._check_joints(q, "move_joints target")
        self._check_workspace(q, "move_joints target")
        self._check_force(self._read())
        self.stop_streaming()
        robot = self._live()
        self._require_ready(robot.state)
        with self._sigint_guard(stop_motion=lambda: robot.move(franky.JointStopMotion(), asynchronous=True)):
            try:
                robot.move(franky.JointMotion(q, relative_dynamics_factor=f), asynchronous=True)
                t_end = time.monotonic() + timeout_s
                while not robot.join_motion(0.05):  # short waits: Ctrl-C is handled between them
                    if time.monotonic() > t_end:
                        robot.stop()
                        raise RobotError(f"move_joints did not finish within {timeout_s} s; stopped")
            except RobotError:
                raise
            except Exception as e:
                raise self._after_reflex(e) from e
        self._q_cmd = None
        self._settle(robot, q, timeout_s)

    def _settle(self, robot: Any, q: np.ndarray, timeout_s: float) -> None:
        """After the motion generator is done the arm's own controller still closes the last
        millimetres: wait (robot time) until the arm is at rest within ``ptp_tolerance_rad`` of
        ``q``. What follows a move (a camera frame posed by the joints, the 1 kHz stream holding
        the measured pose) needs the arm at rest, not merely near its target. At rest means the
        joints' mean speed over the last ``STANDSTILL_WINDOW_S`` is below ``standstill_rad_s`` (a
        mean, not q̇: a chattering joint at rest reads ±0.08 rad/s tick to tick in franky-sim)."""
        cfg = self.config
        s = robot.state
        t_end, wall_end = s.time.to_sec() + cfg.ptp_settle_s, time.monotonic() + timeout_s
        window: list[tuple[float, np.ndarray]] = []
        while True:
            t, qm = s.time.to_sec(), np.asarray(s.q, dtype=np.float64)
            window = [w for w in window if w[0] >= t - 2 * STANDSTILL_WINDOW_S] + [(t, qm)]
            t_old, q_old = window[0]
            err = float(np.max(np.abs(qm - q)))
            speed = float(np.max(np.abs(qm - q_old))) / (t - t_old) if t - t_old >= STANDSTILL_WINDOW_S else math.inf
            if (err <= cfg.ptp_tolerance_rad and speed <= cfg.standstill_rad_s) or t > t_end or time.monotonic() > wall_end:
                break
            time.sleep(0.005)
            s = robot.state
        if err > cfg.ptp_tolerance_rad:
            raise RobotError(f"move_joints ended {err:.4f} rad from the target (> ptp_tolerance_rad "
                             f"{cfg.ptp_tolerance_rad}); is the arm blocked or overloaded?")
        if math.isfinite(speed) and speed > cfg.standstill_rad_s:  # (not judged with ptp_settle_s under 50 ms)
            raise RobotError(f"move_joints: the arm did not come to rest within ptp_settle_s {cfg.ptp_settle_s} s "
                             f"(a joint still moves at {speed:.4f} rad/s > standstill_rad_s {cfg.standstill_rad_s}); "
                             "is the arm oscillating or pushed?")

    # --- streaming internals ----------------------------------------------------------------------------
    def _start_stream(self, ref: Any) -> None:
        import franky

        cfg = self.config
        robot = self._live()
        self._require_ready(robot.state)
        lim = self.limits
        motion = franky.JointImpedanceTrackingMotion(
            stiffness=np.asarray(cfg.joint_stiffness),
            damping=None if cfg.joint_damping is None else np.asarray(cfg.joint_damping),
            lower_joint_limits=lim.q_min + cfg.joint_margin_rad, upper_joint_limits=lim.q_max - cfg.joint_margin_rad)
        motion.set_reference(ref)
        motion.register_callback(self._on_tick)
        with self._lock:
            self._tick, self._seen_seq, self._tick_seq = None, 0, 0
        try:
            robot.move(motion, asynchronous=True)
        except Exception as e:
            raise explain(e, self.host) from e
        self._motion = motion
        self._install_sigint()
        # the first tick: the stream is live and state() has a tick to return
        deadline = time.monotonic() + max(1.0, cfg.state_timeout_s)
        with self._lock:
            while self._tick_seq == 0:
                if not self._lock.wait(0.02):
                    self._check_motion_alive()
                    if time.monotonic() > deadline:
                        self.stop_streaming()
                        raise RobotError(f"robot {self.host}: the joint impedance stream did not start within "
                                         f"{max(1.0, cfg.state_timeout_s)} s")
            self._seen_seq = self._tick_seq - 1  # the skill's first step() returns at once

    def _on_tick(self, state: Any, time_step: Any, rel: Any, abs_: Any, signal_out: Any) -> None:
        """franky's per-cycle callback (relayed outside the RT thread): publish the tick."""
        with self._lock:
            self._tick = state
            self._tick_seq += 1
            self._lock.notify_all()

    def _check_motion_alive(self) -> None:
        robot = self._live()
        try:
            robot.poll_motion()  # raises what ended the motion; its return value is not "alive"
            alive = robot.is_in_control
        except Exception as e:
            self._motion = None
            raise self._after_reflex(e) from e
        if not alive and self._motion is not None:
            self._motion = None
            raise RobotError(f"robot {self.host}: the control loop ended without an error report (stopped elsewhere?)")

    def stop_streaming(self, timeout_s: float | None = None) -> None:
        """End the joint impedance stream with a damped ramp-down (``TorqueStopMotion``) and wait
        until the robot is out of control (also after a Ctrl-C queued the stop); ``timeout_s``
        None: ``config.stop_timeout_s``."""
        import franky

        timeout_s = self.config.stop_timeout_s if timeout_s is None else timeout_s
        robot, streaming, self._motion = self._robot, self._motion is not None, None
        if robot is None:
            return
        try:
            if streaming and robot.is_in_control:
                robot.move(franky.TorqueStopMotion(), asynchronous=True)
            if robot.is_in_control and not _join_stop(robot, timeout_s):
                robot.stop()  # the ramp-down did not end in time: stop hard, and wait until it has
                _join_stop(robot, timeout_s)
        except Exception as e:
            raise self._after_reflex(e) from e
        finally:
            self._restore_sigint()
            self._q_cmd = None

    def _after_reflex(self, e: BaseException) -> RobotError:
        """Explain a motion failure; run the automatic error recovery once when configured."""
        err = explain(e, self.host)
        if self.config.recover_on_reflex and self._robot is not None:
            try:
                if self._robot.recover_from_errors():
                    self.recoveries += 1
                    return RobotError(f"{err} — automatic error recovery done; the arm is ready again")
            except Exception:
                pass
        return err

    def recover(self) -> bool:
        """libfranka's automatic error recovery; True when the robot is ready again."""
        try:
            ok = bool(self._live().recover_from_errors())
        except Exception as e:
            raise explain(e, self.host) from e
        self.recoveries += ok
        return ok

    # --- checks ----------------------------------------------------------------------------------------------
    def _require_ready(self, s: Any) -> None:
        import franky

        mode = s.robot_mode
        if mode == franky.RobotMode.Reflex and self.config.recover_on_reflex:
            self.recover()
            mode = self._live().state.robot_mode
        hints = {
            franky.RobotMode.Other: "the brakes are locked or the robot is not in Execution mode: unlock the joints "
                                    "in Desk and switch to Execution",
            franky.RobotMode.UserStopped: "the user stop / enabling device is pressed: release it (lights white/blue)",
            franky.RobotMode.Guiding: "guiding mode is active (the pilot buttons): release them",
            franky.RobotMode.Reflex: "a reflex is active: call recover() (or recover_on_reflex: true)",
            franky.RobotMode.AutomaticErrorRecovery: "the automatic error recovery is running: wait and retry",
        }
        if mode in hints:
            raise RobotError(f"robot {self.host} cannot move (mode {mode.name}): {hints[mode]}")

    def check_command(self, q_d: np.ndarray, dq_d: np.ndarray, s: Any) -> None:
        """The checks before a streamed reference (RobotError naming the joint and the limit)."""
        cfg = self.config
        if q_d.shape != (NQ,) or dq_d.shape != (NQ,) or not (np.all(np.isfinite(q_d)) and np.all(np.isfinite(dq_d))):
            raise RobotError(f"command needs {NQ} finite joint positions (rad) and velocities (rad/s), got "
                             f"{q_d} and {dq_d}")
        self._check_joints(q_d, "command")
        v_max = cfg.max_speed_fraction * self.limits.dq_max
        over = np.abs(dq_d) > v_max
        if over.any():
            j = int(np.argmax(np.abs(dq_d) / v_max))
            raise RobotError(f"command: joint {j + 1} velocity {dq_d[j]:.3f} rad/s exceeds {v_max[j]:.3f} rad/s "
                             f"({cfg.max_speed_fraction:.0%} of the FR3 limit)")
        if self._q_cmd is not None:
            jump = np.abs(q_d - self._q_cmd)
            if np.any(jump > cfg.max_reference_step_rad):
                j = int(np.argmax(jump))
                raise RobotError(f"command: joint {j + 1} reference jumps {q_d[j] - self._q_cmd[j]:+.4f} rad in one "
                                 f"period (> max_reference_step_rad {cfg.max_reference_step_rad})")
        err = np.abs(q_d - np.asarray(s.q))
        if np.any(err > cfg.max_tracking_error_rad):
            j = int(np.argmax(err))
            raise RobotError(f"command: joint {j + 1} reference is {err[j]:.3f} rad from the measured position "
                             f"(> max_tracking_error_rad {cfg.max_tracking_error_rad}); move there with move_joints")
        self._check_workspace(q_d, "command")
        self._check_force(s)

    def _check_joints(self, q: np.ndarray, what: str) -> None:
        m = self.config.joint_margin_rad
        if q.shape != (NQ,) or not np.all(np.isfinite(q)):
            raise RobotError(f"{what}: needs {NQ} finite joint positions (rad), got {q}")
        lo, hi = self.limits.q_min + m, self.limits.q_max - m
        bad = np.flatnonzero((q < lo) | (q > hi))
        if bad.size:
            j = int(bad[0])
            raise RobotError(f"{what}: joint {j + 1} = {q[j]:.4f} rad is outside [{lo[j]:.4f}, {hi[j]:.4f}] "
                             f"(FR3 limits minus {m} rad)")

    def _check_workspace(self, q: np.ndarray, what: str) -> None:
        p = self._kin.fk(q, "flange")[:3, 3]
        lo, hi = np.asarray(self.config.workspace_min_m), np.asarray(self.config.workspace_max_m)
        if np.any(p < lo) or np.any(p > hi):
            raise RobotError(f"{what}: the flange would be at {np.round(p, 3).tolist()} m, outside the workspace "
                             f"box {list(lo)} … {list(hi)} m (workspace_min_m / workspace_max_m)")

    def _check_force(self, s: Any) -> None:
        f = np.asarray(s.O_F_ext_hat_K, dtype=np.float64)[:3]
        n = float(np.linalg.norm(f))
        if math.isfinite(n) and n > self.config.max_external_force_N:
            raise RobotError(f"the robot estimates {n:.1f} N external force at the end effector "
                             f"(> max_external_force_N {self.config.max_external_force_N}); refusing to command")

    # --- the model libfranka provides ----------------------------------------------------------------------
    def model_terms(self) -> dict[str, np.ndarray]:
        """libfranka's model at the current state: mass matrix (7, 7), Coriolis (7,), gravity (7,)
        N·m, the end effector pose O_T_EE (4, 4) and its zero Jacobian (6, 7)."""
        import franky

        s = self._read()
        m = self._live().model
        try:
            return {"mass": np.asarray(m.mass(s)), "coriolis": np.asarray(m.coriolis(s)).reshape(-1),
                    "gravity": np.asarray(m.gravity(s)).reshape(-1),
                    "O_T_EE": np.asarray(m.pose(franky.Frame.EndEffector, s).matrix),
                    "zero_jacobian": np.asarray(m.zero_jacobian(franky.Frame.EndEffector, s))}
        except Exception as e:
            raise explain(e, self.host) from e

    # --- Ctrl-C ------------------------------------------------------------------------------------------------
    def _emergency_stop(self) -> None:
        import franky

        robot = self._robot
        if robot is None:
            return
        try:
            if self._motion is not None:
                robot.move(franky.TorqueStopMotion(), asynchronous=True)
                self._motion = None
            elif robot.is_in_control:
                robot.stop()
        except Exception:
            try:
                robot.stop()
            except Exception:
                pass
        if self._gripper is not None:
            try:
                self._gripper.stop_async()
            except Exception:
                pass

    def _handler(self, signum: int, frame: Any) -> None:
        self._emergency_stop()
        self._restore_sigint()
        raise KeyboardInterrupt

    def _install_sigint(self) -> None:
        if self._old_sigint is None and threading.current_thread() is threading.main_thread():
            self._old_sigint = signal.signal(signal.SIGINT, self._handler)

    def _restore_sigint(self) -> None:
        if self._old_sigint is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, self._old_sigint)
            self._old_sigint = None

    @contextmanager
    def _sigint_guard(self, stop_motion: Any = None) -> Iterator[None]:
        """SIGINT stops the motion (``stop_motion`` or the emergency stop) then raises
        KeyboardInterrupt; the previous handler comes back afterwards."""
        if threading.current_thread() is not threading.main_thread() or self._old_sigint is not None:
            yield
            return

        interrupted: list[bool] = []

        def handler(signum: int, frame: Any) -> None:
            interrupted.append(True)
            try:
                (stop_motion or self._emergency_stop)()
            except Exception:
                self._emergency_stop()
            raise KeyboardInterrupt

        old = signal.signal(signal.SIGINT, handler)
        try:
            yield
        except Exception as e:
            # franky's blocking calls run the handler themselves and then report the stop they
            # saw ("Move command preempted"): that is the Ctrl-C, not a fault
            if interrupted:
                raise KeyboardInterrupt(f"stopped on Ctrl-C ({e})") from e
            raise
        finally:
            signal.signal(signal.SIGINT, old)
