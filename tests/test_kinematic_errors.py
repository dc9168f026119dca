"""The hard world's uncalibrated arm (issue #18, peghole.robots.kinematic_errors): the nominal chain
is the controller's FR3 model, the drawn errors put the flange 0.5-1 mm off over random
configurations, and the simulated workcell's flange is the perturbed chain while the controller's
model stays nominal.

Measured (seed 0, 20 arms x 100 configurations uniform within the FR3 joint limits, the default
sizes 0.03 deg / 0.12 mm): RMS flange error 0.746 mm, single arms 0.48-1.17 mm, flange rotation
0.078 deg RMS; the test asserts the band of issue #18, 0.5-1.0 mm, for the pooled RMS."""

from __future__ import annotations

import numpy as np
import pytest

from peghole.config import KinematicErrors, WorldConfig
from peghole.robots import FR3_LIMITS, FR3Model
from peghole.robots.kinematic_errors import (ArmKinematics, chain_fk, flange_errors, perturbed_kinematics,
                                             random_configurations)


def test_the_nominal_chain_is_the_controllers_fr3_model():
    rng = np.random.default_rng(1)
    model = FR3Model()
    for q in random_configurations(rng, 20, FR3_LIMITS.q_min, FR3_LIMITS.q_max):
        assert np.abs(chain_fk(ArmKinematics.nominal(), q) - model.fk(q, "flange")).max() < 1e-12


def test_drawn_arm_errors_put_the_flange_half_to_one_millimetre_off():
    rng = np.random.default_rng(0)
    nominal = ArmKinematics.nominal()
    qs = random_configurations(rng, 100, FR3_LIMITS.q_min, FR3_LIMITS.q_max)
    per_arm = []
    for _ in range(20):
        pos, rot = flange_errors(perturbed_kinematics(nominal, rng, KinematicErrors()), nominal, qs)
        per_arm.append(np.sqrt(np.mean(pos**2)))
        assert np.degrees(rot).max() < 0.5  # tenths of a degree at most
    rms = float(np.sqrt(np.mean(np.square(per_arm))))
    assert 0.0005 <= rms <= 0.001
    assert 0.0003 < min(per_arm) and max(per_arm) < 0.0015  # each arm near the band (measured 0.48-1.17 mm)
    # switched off there is no error; no draw comes from a nominal world's arm
    zero = perturbed_kinematics(nominal, rng, KinematicErrors(joint_offset_deg=0.0, link_offset_m=0.0))
    assert flange_errors(zero, nominal, qs[:5])[0].max() < 1e-15
    assert WorldConfig().kinematic_errors() is None and WorldConfig(profile="hard").kinematic_errors() is not None


def test_the_simulated_arm_is_the_perturbed_chain_and_the_controller_keeps_the_nominal():
    """The workcell compiled with an uncalibrated arm: its flange site (MuJoCo) is chain_fk of the
    drawn geometry at the joint readings, which differs from FR3Model's by the drawn error."""
    import mujoco

    from peghole.cad import load_workpiece
    from peghole.sim.workcell import Workcell

    wp = load_workpiece("plate")
    kin = perturbed_kinematics(ArmKinematics.nominal(), np.random.default_rng(3), KinematicErrors())
    cell = Workcell(wp, wp.holes[0].name, kinematics=kin)
    model = FR3Model()
    for q in random_configurations(np.random.default_rng(4), 5, FR3_LIMITS.q_min + 0.2, FR3_LIMITS.q_max - 0.2):
        cell.data.qpos[:7] = q
        mujoco.mj_kinematics(cell.model, cell.data)
        T = cell.true_flange_pose()
        assert np.abs(T - chain_fk(kin, q)).max() < 1e-9
        assert 1e-5 < np.linalg.norm(T[:3, 3] - model.fk(q, "flange")[:3, 3]) < 0.003


@pytest.mark.parametrize("switch", ["sharp_peg", "friction", "tight_clearance"])
def test_each_contact_switch_follows_the_profile_unless_set(switch):
    nominal, hard = WorldConfig(), WorldConfig(profile="hard")
    assert not nominal.effects()[f"contact.{switch}"] and hard.effects()[f"contact.{switch}"]
    only = WorldConfig(contact={switch: True})
    assert [k for k, v in only.effects().items() if v] == [f"contact.{switch}"]
    assert hard.clearance_m(0.0005) == 0.0001 and nominal.clearance_m(0.0005) == 0.0005
    assert hard.friction_range((0.1, 0.4)) == (0.1, 0.6) and hard.peg_chamfer_m(0.0005) == 0.0001
