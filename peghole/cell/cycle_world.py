"""The hard world in the arm cycle (issue #18): what ``CycleJob.world`` changes in a simulated cycle.

* contact (``ContactWorld``): the peg's chamfer, the friction range and the clearance in effect,
  written into the job itself (``contact_job``), so the effective config says what ran;
* the scene (``WorldConfig.table_tilt`` / ``part_tilt``): the table tilted about the nominal place
  and the part on an uneven support (``tilted_placement``, as ``sim.scan.simulate_scan`` does);
* the arm (``KinematicErrors``): the simulated FR3's geometry drawn once per cycle
  (``arm_kinematics``), the same arm for every workcell the cycle builds;
* the camera (``D435Artifacts``): applied in ``cycle_arms.SimArm.capture``.

Each effect draws from its own stream (``cycle._STREAMS``: ``tilt``, ``kinematics``), only when it
is on, so one effect on alone leaves every other draw of the cycle as in the nominal world.
"""

from __future__ import annotations

import numpy as np

from peghole import spatial
from peghole.config import WorldConfig


def contact_job(job):
    """``job`` with the world's contact in effect: ``workcell.chamfer_m`` and ``clearance_m`` and
    ``friction_range`` replaced where their switch is on (idempotent: the effective config
    reloads into the same cycle)."""
    w: WorldConfig = job.world
    wc = job.workcell
    chamfer, clearance = w.peg_chamfer_m(wc.chamfer_m), w.clearance_m(wc.clearance_m)
    fr = w.friction_range(job.friction_range)
    if (chamfer, clearance, tuple(fr)) == (wc.chamfer_m, wc.clearance_m, tuple(job.friction_range)):
        return job
    return job.model_copy(update={"workcell": wc.model_copy(update={"chamfer_m": chamfer, "clearance_m": clearance}),
                                  "friction_range": fr}, deep=True)


def tilted_placement(world: WorldConfig, T_base_part: np.ndarray, T_nom: np.ndarray, table_z_m: float,
                     rng: np.random.Generator, others: list = ()) -> tuple[np.ndarray, np.ndarray, list, dict]:
    """(T_base_part, T_base_table, others, draws): the table tilted about the nominal place (the
    part and ``others``, (mesh, T_base_object) on it, tilt with it), then the part tilted about its
    own footprint centre; each drawn from ``rng`` only when its switch is on. T_base_table has its
    top at z = 0 of its frame."""
    others = list(others)
    from peghole.sim.scan import tilt_about

    T_table = spatial.transform_from(p=[0.0, 0.0, table_z_m])
    draws = {}
    if world.table_tilt_deg() > 0:  # 1. the table, about the nominal place
        T_tilt = tilt_about(np.array([*T_nom[:2, 3], table_z_m]), rng, world.table_tilt_deg())
        T_table, T_base_part = T_tilt @ T_table, T_tilt @ T_base_part
        others = [(m, T_tilt @ T) for m, T in others]
        draws["table_tilt_deg"] = round(float(np.degrees(spatial.rotation_angle(T_tilt[:3, :3]))), 3)
    if world.part_tilt_deg() > 0:  # 2. the part on its uneven support, about its footprint centre
        T_tilt = tilt_about(np.array([*T_base_part[:2, 3], table_z_m]), rng, world.part_tilt_deg())
        T_base_part = T_tilt @ T_base_part
        draws["part_tilt_deg"] = round(float(np.degrees(spatial.rotation_angle(T_tilt[:3, :3]))), 3)
    return T_base_part, T_table, others, draws


def arm_kinematics(world: WorldConfig, rng: np.random.Generator):
    """(ArmKinematics of the simulated arm or None, draws): an uncalibrated FR3 when the switch is
    on, with its flange error over 50 random configurations (RMS, mm) in the draws."""
    cfg = world.kinematic_errors()
    if cfg is None:
        return None, {}
    from peghole.robots.kinematic_errors import ArmKinematics, flange_error_rms, perturbed_kinematics

    nominal = ArmKinematics.nominal()
    kin = perturbed_kinematics(nominal, rng, cfg)
    pos_mm, rot_deg = flange_error_rms(kin, nominal)
    return kin, {"flange_error_rms_mm": round(pos_mm, 3), "flange_rotation_rms_deg": round(rot_deg, 4)}
