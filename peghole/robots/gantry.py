"""Gantry (Cartesian) robot kinematics in pulses and servo units (seed 001, sec. 4.2 and 5).

* Linear axes: a ball screw of pitch T per axis turned by an AC servo that moves one encoder
  step per pulse, R pulses per revolution: N = X · R / T (eq. 2), X = N · T / R. The seed's
  pitches are 20, 20, 10 mm (X, Y, Z; THK SKR55 / KR33). Positions are kept as *absolute* pulse
  counts from home, so rounding never accumulates: a move to X sends round(X·R/T) − N_now pulses.
* Gripper roll: a Dynamixel AX-18 style servo, position 0–1023 in units of 0.29° (0–296.67°).
* Gripper fingers: a second AX-18 through a 1:1 gear per finger; hold at 30° (or 270°), release
  at 150°. A finger's opening is linear in the servo angle between the hold and release angles.

``PulseDriver`` is what a real pulse-train card (the seed's NI SCB-68A) would implement; the
``LoggingDriver`` records exactly what would be sent, and the simulated gantry
(``peghole.sim.gantry``) executes the same commands. SI units inside (metres, radians); the
pulse log is in pulses and servo units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.errors import RobotError

Axis = Literal["x", "y", "z"]
AXES: tuple[Axis, Axis, Axis] = ("x", "y", "z")


class GantryKinematicsConfig(BaseModel):
    """Drive constants of the gantry (seed 001 Table 1) and the gripper servos."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    pulses_per_rev: int = Field(8192, ge=1, description="R: encoder pulses per motor revolution")
    pitch_m: tuple[float, float, float] = Field((0.020, 0.020, 0.010), description="T: ball-screw pitch X, Y, Z")
    travel_m: tuple[float, float, float] = Field((0.40, 0.32, 0.12), description="axis travel from home (0)")
    pulse_rate_hz: float = Field(100000.0, gt=0, description="pulse-train frequency (sets the axis speed)")
    servo_deg_per_unit: float = Field(0.29, gt=0)
    servo_max_unit: int = Field(1023, ge=1)
    grip_hold_deg: float = Field(30.0, description="finger servo angle that holds (closes) the gripper")
    grip_release_deg: float = Field(150.0, description="finger servo angle that releases (opens) it")
    finger_open_m: float = Field(0.012, gt=0, description="each finger's opening at the release angle")

    def axis_index(self, axis: Axis) -> int:
        return AXES.index(axis)

    def speed_m_s(self, axis: Axis) -> float:
        """Axis speed at the pulse rate: f · T / R."""
        return self.pulse_rate_hz * self.pitch_m[self.axis_index(axis)] / self.pulses_per_rev


def mm_to_pulses(x_m: float | np.ndarray, pitch_m: float, pulses_per_rev: int) -> np.ndarray | int:
    """N = X · R / T (seed 001 eq. 2), rounded to whole pulses. ``x_m`` in metres."""
    n = np.rint(np.asarray(x_m, np.float64) * pulses_per_rev / pitch_m).astype(np.int64)
    return int(n) if n.ndim == 0 else n


def pulses_to_m(n: int | np.ndarray, pitch_m: float, pulses_per_rev: int) -> float | np.ndarray:
    """X = N · T / R, metres."""
    x = np.asarray(n, np.float64) * pitch_m / pulses_per_rev
    return float(x) if x.ndim == 0 else x


def angle_to_servo(angle_rad: float, cfg: GantryKinematicsConfig) -> int:
    """Servo position (0..1023) for an angle in [0, 1023·0.29°]; out of range is a RobotError."""
    unit = int(round(np.degrees(angle_rad) / cfg.servo_deg_per_unit))
    if not 0 <= unit <= cfg.servo_max_unit:
        raise RobotError(f"servo angle {np.degrees(angle_rad):.2f}° is outside 0..{cfg.servo_max_unit * cfg.servo_deg_per_unit:.2f}°; "
                         "choose the equivalent angle of the part's symmetry inside that range")
    return unit


def servo_to_angle(unit: int, cfg: GantryKinematicsConfig) -> float:
    """Angle in radians of a servo position."""
    return float(np.radians(unit * cfg.servo_deg_per_unit))


def finger_opening_m(unit: int, cfg: GantryKinematicsConfig) -> float:
    """Each finger's opening (m) at a finger-servo position; 0 (or less: squeezing) at the hold angle."""
    deg = unit * cfg.servo_deg_per_unit
    return cfg.finger_open_m * (deg - cfg.grip_hold_deg) / (cfg.grip_release_deg - cfg.grip_hold_deg)


@dataclass(frozen=True)
class Command:
    """One command as a driver would send it: a pulse train on an axis (``count`` signed pulses,
    direction = sign) or a servo position (``count`` = servo unit)."""

    kind: Literal["pulses", "servo"]
    channel: str  # "x", "y", "z" for pulses; "roll", "grip" for servos
    count: int
    step: str = ""  # the sequence step that issued it


class PulseDriver(Protocol):
    def send_pulses(self, axis: Axis, pulses: int, step: str = "") -> None: ...

    def set_servo(self, servo: Literal["roll", "grip"], unit: int, step: str = "") -> None: ...


@dataclass
class LoggingDriver:
    """Logs every command exactly as it would be sent, then hands it to ``sink`` (e.g. the
    simulated gantry) if one is given."""

    sink: object | None = None
    log: list[Command] = field(default_factory=list)

    def send_pulses(self, axis: Axis, pulses: int, step: str = "") -> None:
        cmd = Command("pulses", axis, int(pulses), step)
        self.log.append(cmd)
        if self.sink is not None and pulses:
            self.sink.execute(cmd)

    def set_servo(self, servo: Literal["roll", "grip"], unit: int, step: str = "") -> None:
        cmd = Command("servo", servo, int(unit), step)
        self.log.append(cmd)
        if self.sink is not None:
            self.sink.execute(cmd)

    def pulse_totals(self) -> dict[str, int]:
        """Total pulses sent per axis (absolute values summed) — what the counter card counts."""
        out = {a: 0 for a in AXES}
        for c in self.log:
            if c.kind == "pulses":
                out[c.channel] += abs(c.count)
        return out


class Gantry:
    """The controller side: absolute pulse counters and moves issued through a driver."""

    def __init__(self, driver: PulseDriver, cfg: GantryKinematicsConfig = GantryKinematicsConfig()) -> None:
        self.driver = driver
        self.cfg = cfg
        self.counts = {a: 0 for a in AXES}
        self.roll_unit = 0
        self.grip_unit = angle_to_servo(np.radians(cfg.grip_release_deg), cfg)

    def position_m(self) -> np.ndarray:
        """Commanded (x, y, z) from the pulse counters, metres from home."""
        c = self.cfg
        return np.array([pulses_to_m(self.counts[a], c.pitch_m[i], c.pulses_per_rev) for i, a in enumerate(AXES)])

    def move_to(self, xyz_m, step: str = "", order: tuple[Axis, ...] = AXES) -> dict[str, int]:
        """Move to absolute (x, y, z) metres from home, one axis at a time in ``order``; returns
        the pulses sent per axis."""
        c = self.cfg
        xyz = np.asarray(xyz_m, np.float64)
        sent = {}
        for a in order:
            i = c.axis_index(a)
            if not -1e-9 <= xyz[i] <= c.travel_m[i] + 1e-9:
                raise RobotError(f"gantry {a} = {xyz[i] * 1000:.1f} mm is outside its travel 0..{c.travel_m[i] * 1000:.0f} mm; "
                                 "check the camera-to-gantry calibration or the part placement")
            target = mm_to_pulses(xyz[i], c.pitch_m[i], c.pulses_per_rev)
            n = target - self.counts[a]
            self.driver.send_pulses(a, n, step)
            self.counts[a] = target
            sent[a] = n
        return sent

    def roll_to(self, angle_rad: float, step: str = "") -> int:
        self.roll_unit = angle_to_servo(angle_rad, self.cfg)
        self.driver.set_servo("roll", self.roll_unit, step)
        return self.roll_unit

    def grip(self, close: bool, step: str = "") -> int:
        deg = self.cfg.grip_hold_deg if close else self.cfg.grip_release_deg
        self.grip_unit = angle_to_servo(np.radians(deg), self.cfg)
        self.driver.set_servo("grip", self.grip_unit, step)
        return self.grip_unit


def grasp_and_insert_rolls(peg_yaw: float, hole_yaw: float, symmetry: int, cfg: GantryKinematicsConfig,
                           finger_symmetry: int = 2) -> tuple[float, float]:
    """Gripper roll angles (radians, inside the servo range) to grasp a peg at ``peg_yaw`` and to
    insert it into a hole at ``hole_yaw``. The part looks the same every 2π/``symmetry`` (0 for
    a round part), the two-finger grip every 2π/``finger_symmetry``. Chooses, among the
    equivalent grasps, the one that keeps both rolls in range with the smallest turn."""
    roll_max = np.radians(cfg.servo_max_unit * cfg.servo_deg_per_unit)
    if symmetry == 0:  # round: any grasp, any insertion angle
        return 0.5 * roll_max, 0.5 * roll_max
    # fingers close across a pair of opposite flats: grasp rolls = peg_yaw + k·2π/lcm(n, 2)
    grasp_period = 2 * np.pi / np.lcm(symmetry, finger_symmetry)
    turn_period = 2 * np.pi / symmetry
    d = (hole_yaw - peg_yaw) % turn_period
    best = None
    for k in range(-8, 9):
        g = (peg_yaw + k * grasp_period)
        for m in range(-4, 5):
            t = d + m * turn_period
            ins = g + t
            if 0 <= g <= roll_max and 0 <= ins <= roll_max:
                if best is None or abs(t) < abs(best[1] - best[0]) - 1e-12:
                    best = (g, ins)
    if best is None:
        raise RobotError(f"no grasp roll in 0..{np.degrees(roll_max):.1f}° reaches peg {np.degrees(peg_yaw):.1f}° "
                         f"and hole {np.degrees(hole_yaw):.1f}°")
    return best


def regrasp_turn(peg_yaw: float, hole_yaw: float, symmetry: int, cfg: GantryKinematicsConfig) -> float | None:
    """0 when the peg can be grasped and inserted directly; otherwise the turn (radians) to give
    the peg in place first (grasp, lift, roll, set down, release) so that it can — the roll
    servo covers less than a full turn, so a one-fold part that needs about half a turn cannot
    be carried over in one grasp. None when no turn helps."""
    try:
        grasp_and_insert_rolls(peg_yaw, hole_yaw, symmetry, cfg)
        return 0.0
    except RobotError:
        pass
    roll_max = np.radians(cfg.servo_max_unit * cfg.servo_deg_per_unit)
    for turn in np.radians([90.0, -90.0, 60.0, -60.0, 120.0, -120.0]):
        for k in range(-2, 3):
            g = peg_yaw + k * np.pi
            if 0 <= g <= roll_max and 0 <= g + turn <= roll_max:
                try:
                    grasp_and_insert_rolls(peg_yaw + turn, hole_yaw, symmetry, cfg)
                    return float(turn)
                except RobotError:
                    break
    return None


class SequenceConfig(BaseModel):
    """Heights of the pick-and-insert sequence (metres, table frame; TCP = finger-pad centre)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    z_home_m: float = Field(0.13, description="TCP height above the table with the Z axis at 0")
    carry_tcp_z_m: float = Field(0.085, description="TCP height for every horizontal move")
    grasp_below_top_m: float = Field(0.008, description="TCP (pad centre) below the peg's top face when grasping")
    insert_tip_z_m: float = Field(0.001, description="peg tip height above the hole's floor at the end of the insertion")
    regrasp_lift_m: float = Field(0.002, description="lift while turning a peg in place (regrasp)")


@dataclass
class PegTask:
    """What vision says about one peg and its hole (table frame, metres, radians)."""

    name: str
    symmetry: int
    peg_xy: np.ndarray
    peg_yaw: float
    peg_top_z: float
    hole_xy: np.ndarray
    hole_yaw: float
    hole_floor_z: float = 0.0


def pick_and_insert(gantry: Gantry, task: PegTask, seq: SequenceConfig = SequenceConfig()) -> dict[str, dict[str, int]]:
    """Seed 001's steps (i)-(v) for one peg, all through the gantry's pulse driver:
    (i) to the peg, (ii) align (roll) and grasp, (iii) carry to the hole, (iv) align and insert,
    (v) release and return home. Returns the pulses sent per step and axis."""
    z_axis = lambda tcp_z: seq.z_home_m - tcp_z  # noqa: E731  (Z moves down from home)
    grasp_tcp = task.peg_top_z - seq.grasp_below_top_m
    turn = regrasp_turn(task.peg_yaw, task.hole_yaw, task.symmetry, gantry.cfg)
    if turn is None:
        raise RobotError(f"peg {task.name}: no grasp roll reaches peg {np.degrees(task.peg_yaw):.1f}° and hole "
                         f"{np.degrees(task.hole_yaw):.1f}°, not even after turning the peg in place")
    peg_yaw = task.peg_yaw
    pre: dict[str, int] = {a: 0 for a in AXES}
    if turn != 0.0:  # (ii') turn the peg in place: grasp, lift, roll, set down, release
        roll_max = np.radians(gantry.cfg.servo_max_unit * gantry.cfg.servo_deg_per_unit)
        g = next(peg_yaw + k * np.pi for k in range(-2, 3) if 0 <= peg_yaw + k * np.pi <= roll_max
                 and 0 <= peg_yaw + k * np.pi + turn <= roll_max)
        now = gantry.position_m()
        for d in (gantry.move_to([now[0], now[1], z_axis(seq.carry_tcp_z_m)], "ii'", order=("z",)),
                  gantry.move_to([task.peg_xy[0], task.peg_xy[1], z_axis(seq.carry_tcp_z_m)], "ii'", order=("x", "y"))):
            for k, v in d.items():
                pre[k] += abs(int(v))
        gantry.grip(False, "ii'")
        gantry.roll_to(g, "ii'")
        for d in (gantry.move_to([task.peg_xy[0], task.peg_xy[1], z_axis(grasp_tcp)], "ii'", order=("z",)),):
            for k, v in d.items():
                pre[k] += abs(int(v))
        gantry.grip(True, "ii'")
        lift = gantry.move_to([task.peg_xy[0], task.peg_xy[1], z_axis(grasp_tcp + seq.regrasp_lift_m)], "ii'", order=("z",))
        gantry.roll_to(g + turn, "ii'")
        down = gantry.move_to([task.peg_xy[0], task.peg_xy[1], z_axis(grasp_tcp)], "ii'", order=("z",))
        gantry.grip(False, "ii'")
        up = gantry.move_to([task.peg_xy[0], task.peg_xy[1], z_axis(seq.carry_tcp_z_m)], "ii'", order=("z",))
        for d in (lift, down, up):
            for k, v in d.items():
                pre[k] += abs(int(v))
        peg_yaw = peg_yaw + turn
    roll_grasp, roll_insert = grasp_and_insert_rolls(peg_yaw, task.hole_yaw, task.symmetry, gantry.cfg)
    peg_len = task.peg_top_z  # the peg stands on the table
    insert_tcp = task.hole_floor_z + seq.insert_tip_z_m + peg_len - seq.grasp_below_top_m
    sent: dict[str, dict[str, int]] = {"ii'": pre} if turn != 0.0 else {}

    def add(step: str, d: dict[str, int]) -> None:
        acc = sent.setdefault(step, {a: 0 for a in AXES})
        for k, v in d.items():
            acc[k] += abs(int(v))

    now = gantry.position_m()
    add("i", gantry.move_to([now[0], now[1], z_axis(seq.carry_tcp_z_m)], "i", order=("z",)))
    add("i", gantry.move_to([task.peg_xy[0], task.peg_xy[1], z_axis(seq.carry_tcp_z_m)], "i", order=("x", "y")))
    gantry.grip(False, "ii")
    gantry.roll_to(roll_grasp, "ii")
    add("ii", gantry.move_to([task.peg_xy[0], task.peg_xy[1], z_axis(grasp_tcp)], "ii", order=("z",)))
    gantry.grip(True, "ii")
    add("iii", gantry.move_to([task.peg_xy[0], task.peg_xy[1], z_axis(seq.carry_tcp_z_m)], "iii", order=("z",)))
    add("iii", gantry.move_to([task.hole_xy[0], task.hole_xy[1], z_axis(seq.carry_tcp_z_m)], "iii", order=("x", "y")))
    gantry.roll_to(roll_insert, "iv")
    add("iv", gantry.move_to([task.hole_xy[0], task.hole_xy[1], z_axis(insert_tcp)], "iv", order=("z",)))
    gantry.grip(False, "v")
    add("v", gantry.move_to([task.hole_xy[0], task.hole_xy[1], z_axis(seq.carry_tcp_z_m)], "v", order=("z",)))
    add("v", gantry.move_to([0.0, 0.0, z_axis(seq.carry_tcp_z_m)], "v", order=("x", "y")))
    add("v", gantry.move_to([0.0, 0.0, 0.0], "v", order=("z",)))
    return sent
