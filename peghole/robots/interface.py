"""The robot as a controller sees it: one state sample and the 1 kHz joint interface.

The insertion skill (``control.skill``) is written against ``RobotInterface``; the simulated
workcell (``sim.workcell``) and the Franka driver (``hardware.franka``) implement it.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import numpy as np


class RobotState(NamedTuple):
    """One sample of the robot: q, q̇ (nq,) rad, rad/s; τ_J (nq,) N·m link-side torques; t (s)."""

    q: np.ndarray
    dq: np.ndarray
    tau_J: np.ndarray
    t: float


class RobotInterface(Protocol):
    """What the skill needs from a robot: a 1 kHz joint position interface and torque sensors."""

    @property
    def dt(self) -> float:
        """Control period, s."""
        ...

    def state(self) -> RobotState: ...

    def command(self, q_d: np.ndarray, dq_d: np.ndarray | None = None) -> None:
        """Joint positions (rad) and velocities (rad/s) to track over the next period."""
        ...

    def step(self) -> None:
        """Let one control period pass (a simulator steps; a real driver waits for the tick)."""
        ...

    def release(self) -> None:
        """Open the gripper."""
        ...
