"""The arm a simulated calibration drives: the MuJoCo FR3 workcell on an empty table (or the
kinematic stand-in), as ``drive(q)`` for ``calibration.sim``'s capture session.

It lives in ``cell/`` because it builds the cycle's arm; ``calibration`` itself knows only the
``drive`` callable.
"""

from __future__ import annotations


def sim_arm_drive(arm: str, seed: int, kinematics=None):
    """``drive(q)`` of the simulated FR3 (the MuJoCo workcell on an empty table), or None for the
    kinematic stand-in; ``kinematics``: the simulated arm's own geometry (an uncalibrated arm,
    ``robots.kinematic_errors.ArmKinematics``; None: nominal)."""
    from peghole.errors import PegholeError

    if arm == "kinematic":
        return None
    if arm != "mujoco":
        raise PegholeError(f"--arm {arm!r}: use mujoco or kinematic")
    import numpy as np

    from peghole import spatial
    from peghole.cad import load_workpiece
    from peghole.cell.cycle_arms import SimArm
    from peghole.cell.cycle_config import CycleJob

    part = load_workpiece("plate")  # the workcell needs a part: it lies 3 m away, off the table
    rng_cell, rng_cam = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0xCA1,))).spawn(2)
    return SimArm(CycleJob(scene={"workpiece": "plate"}), part, spatial.transform_from(p=[3.0, 0.0, -1.0]), rng_cell,
                  rng_cam, kinematics=kinematics).drive_and_report
