"""Free motion: IK from several starts, and a start kept off the joint limits (issue #18)."""

import numpy as np

from peghole.control.motion import ik_any, joint_margin_rad
from peghole.robots import Q_HOME, FR3Model

#: the arm of hard-world trial 33 (seed 33) over its third hole: wound round (joints 1 and 3 turned
#: opposite), joint 1 on its 2.744 rad limit; the approach from there stalled 2.4 mm above the hole
Q_WOUND = np.array([2.737, -0.904, -2.853, -1.311, -0.137, 2.456, 0.187])


def test_joint_margin_is_the_nearest_limit():
    model = FR3Model()
    lim = model.limits
    assert joint_margin_rad(model, Q_WOUND) == np.min(np.r_[Q_WOUND - lim.q_min, lim.q_max - Q_WOUND])
    assert abs(joint_margin_rad(model, Q_WOUND) - (2.744 - 2.737)) < 1e-3
    q = Q_HOME.copy()
    q[3] = lim.q_max[3] + 0.01
    assert joint_margin_rad(model, q) < 0.0  # beyond a limit: negative


def test_a_pose_reached_on_a_limit_is_reached_again_with_room():
    model = FR3Model()
    T = model.fk(Q_WOUND, "tool")
    first = ik_any(model, T, [Q_WOUND, Q_HOME])  # the old rule: the first start that converges
    assert first.converged and joint_margin_rad(model, first.q) < 0.05
    sol = ik_any(model, T, [Q_WOUND, Q_HOME], min_margin_rad=0.2)
    assert sol.converged
    assert joint_margin_rad(model, sol.q) >= 0.2
    p_err = np.linalg.norm(model.fk(sol.q, "tool")[:3, 3] - T[:3, 3])
    assert p_err < 1e-4
    assert abs(sol.q[0]) < 1.5  # unwound: joint 1 no longer turned round to the back


def test_without_a_start_with_room_the_widest_margin_wins():
    model = FR3Model()
    T = model.fk(Q_WOUND, "tool")
    sol = ik_any(model, T, [Q_WOUND, Q_WOUND], min_margin_rad=0.49)  # no start reaches 0.49 rad
    assert sol.converged and joint_margin_rad(model, sol.q) < 0.49
    far = np.eye(4)
    far[:3, 3] = [2.0, 0.0, 0.5]  # out of reach: the closest, not converged
    assert not ik_any(model, far, [Q_HOME], min_margin_rad=0.2).converged
