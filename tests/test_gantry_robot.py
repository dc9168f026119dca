"""Gantry pulse kinematics, servo units, the driver log, and the sequence in a deterministic scene."""

import numpy as np
import pytest

from peghole.errors import RobotError
from peghole.robots.gantry import (Gantry, GantryKinematicsConfig, LoggingDriver, PegTask, angle_to_servo,
                                   grasp_and_insert_rolls, mm_to_pulses, pick_and_insert, pulses_to_m, servo_to_angle)
from peghole.sim.gantry import SYMMETRY, GantryScene, GantrySceneConfig, GantrySim

KIN = GantryKinematicsConfig()


def test_pulse_conversion_round_trips():
    rng = np.random.default_rng(0)
    for i, T in enumerate(KIN.pitch_m):
        x = rng.uniform(0, 0.3, 200)
        n = mm_to_pulses(x, T, KIN.pulses_per_rev)
        assert np.abs(pulses_to_m(n, T, KIN.pulses_per_rev) - x).max() <= 0.5 * T / KIN.pulses_per_rev + 1e-15
        assert np.array_equal(mm_to_pulses(pulses_to_m(n, T, KIN.pulses_per_rev), T, KIN.pulses_per_rev), n)
    # N = X R / T: one revolution of the 10 mm Z screw is R pulses
    assert mm_to_pulses(0.010, 0.010, 8192) == 8192 and mm_to_pulses(0.020, 0.020, 8192) == 8192


def test_servo_units_and_range():
    assert angle_to_servo(np.radians(30.0), KIN) == 103 and angle_to_servo(np.radians(150.0), KIN) == 517
    assert abs(np.degrees(servo_to_angle(1023, KIN)) - 296.67) < 1e-9
    with pytest.raises(RobotError):
        angle_to_servo(np.radians(300.0), KIN)
    g, i = grasp_and_insert_rolls(np.radians(350.0), np.radians(10.0), 1, KIN)  # keyed: a 20° turn
    assert 0 <= g <= np.radians(296.67) and 0 <= i <= np.radians(296.67)
    assert abs(((i - g) - np.radians(20.0) + np.pi) % (2 * np.pi) - np.pi) < 1e-9


def test_absolute_counts_do_not_accumulate_rounding():
    drv = LoggingDriver()
    g = Gantry(drv, KIN)
    for k in range(100):
        g.move_to([0.0001234 * k, 0.0, 0.0], order=("x",))
    assert g.counts["x"] == mm_to_pulses(0.0001234 * 99, 0.02, KIN.pulses_per_rev)
    assert sum(c.count for c in drv.log) == g.counts["x"]


def _sequence(seed: int, offset_m: float):
    cfg = GantrySceneConfig(shapes=("square", "keyed"))
    scene = GantryScene.random(cfg, np.random.default_rng(seed))
    sim = GantrySim(scene)
    drv = LoggingDriver(sink=sim)
    g = Gantry(drv, KIN)
    out = []
    for p, h in zip(scene.pegs, scene.holes):
        task = PegTask(p.name, SYMMETRY[p.shape], p.xy, p.yaw, cfg.peg_length_m, h.xy + [offset_m, 0.0], h.yaw)
        pick_and_insert(g, task)
        out.append(sim.insertion_depth(p.name, h))
    return out, drv, g, sim


def test_sequence_inserts_in_a_deterministic_scene():
    res, drv, g, sim = _sequence(3, 0.0002)
    for depth, lateral in res:
        assert depth > 0.014 and lateral < 0.0006
    # the gantry came home and the simulated axes sit where the pulses say
    assert g.counts == {"x": 0, "y": 0, "z": 0}
    assert abs(sim.data.qpos[sim._qadr["x"]]) < 5e-5
    steps = {c.step for c in drv.log}
    assert steps == {"i", "ii", "iii", "iv", "v"}


def test_sequence_fails_when_the_hole_is_missed():
    res, *_ = _sequence(3, 0.003)  # hole estimate 3 mm off: the peg lands on the plate
    assert all(depth < 0.005 for depth, _ in res)


def test_keyed_peg_needing_half_a_turn_is_turned_in_place_first():
    """The roll servo covers 296.67°: a keyed peg at 165.7° for a hole at -16.2° cannot be carried
    over in one grasp; a turn in place makes it reachable."""
    from peghole.robots.gantry import regrasp_turn

    peg, hole = np.radians(165.7), np.radians(-16.2)
    with pytest.raises(RobotError):
        grasp_and_insert_rolls(peg, hole, 1, KIN)
    turn = regrasp_turn(peg, hole, 1, KIN)
    assert turn not in (None, 0.0)
    g, i = grasp_and_insert_rolls(peg + turn, hole, 1, KIN)
    assert abs((i - g) - ((hole - peg - turn) % (2 * np.pi))) < 1e-9 or abs((i - g) - ((hole - peg - turn) % (2 * np.pi) - 2 * np.pi)) < 1e-9
    assert regrasp_turn(np.radians(10.0), np.radians(40.0), 1, KIN) == 0.0
