"""Momentum observer (eq. 8–10) and wrench estimate (eq. 11–12) against a MuJoCo FR3 on which a
known wrench is applied at the peg tip; the arm is held by joint PD + gravity compensation."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from peghole.control.observer import (ContactDetector, ContactThresholds, MomentumObserver, normal_force,
                                      wrench_from_torque)
from peghole.errors import ControlError
from peghole.robots import Q_HOME, FR3Model
from peghole.robots.fr3 import load_fr3_mjcf

DT = 1e-3
KP = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0])
KD = np.array([50.0, 50.0, 50.0, 30.0, 10.0, 10.0, 5.0])
Q_HOLD = np.array([0.2, -0.3, 0.1, -2.2, 0.05, 1.9, 0.6])
H_APPLIED = np.array([8.0, -5.0, -15.0, 0.4, 0.3, -0.2])  # [f; m] at the tool, base axes, N / N·m


class Arm:
    """The franky-sim MJCF at 1 kHz under torque control (its position servos switched off)."""

    def __init__(self):
        spec = load_fr3_mjcf()
        spec.option.timestep = DT
        self.m = spec.compile()
        self.m.actuator_gainprm[:7] = 0.0
        self.m.actuator_biasprm[:7] = 0.0
        self.d = mujoco.MjData(self.m)
        self.d.qpos[:7], self.d.qpos[7:] = Q_HOLD, 0.04
        self.d.ctrl[7] = 255.0  # hand open: fingers at 0.04, as the model locks them
        self.hand = self.m.body("hand").id
        self.friction_rows = None
        mujoco.mj_forward(self.m, self.d)

    @property
    def q(self):
        return self.d.qpos[:7].copy()

    @property
    def dq(self):
        return self.d.qvel[:7].copy()

    def tool_position(self) -> np.ndarray:
        """The default tool (Franka's hand TCP): 0.1034 m along the hand body's z."""
        return self.d.xpos[self.hand] + self.d.xmat[self.hand].reshape(3, 3) @ np.array([0.0, 0.0, 0.1034])

    def step(self, tau: np.ndarray, h_tool: np.ndarray | None = None) -> np.ndarray:
        """Apply τ (and a wrench at the tool), step; return the torque a link-side joint sensor
        reads: the command plus the joint friction and damping MuJoCo added during the step."""
        self.d.qfrc_applied[:7] = tau
        self.d.xfrc_applied[:] = 0.0
        if h_tool is not None:  # xfrc_applied acts at the body's centre of mass
            r = self.tool_position() - self.d.xipos[self.hand]
            self.d.xfrc_applied[self.hand] = np.concatenate([h_tool[:3], h_tool[3:] + np.cross(r, h_tool[:3])])
        mujoco.mj_step(self.m, self.d)
        fric = np.zeros(self.m.nv)
        rows = self.d.efc_type[: self.d.nefc] == mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF
        np.add.at(fric, self.d.efc_id[: self.d.nefc][rows], self.d.efc_force[: self.d.nefc][rows])
        return tau + fric[:7] + self.d.qfrc_passive[:7]


def _hold_and_push(model: FR3Model, q_ref_of_t=lambda t: Q_HOLD, t_push=0.6, t_end=1.2, h=H_APPLIED):
    arm, obs = Arm(), MomentumObserver(model, DT, gain_per_s=50.0)
    obs.reset(arm.q, arm.dq)
    log = []
    for k in range(int(round(t_end / DT))):
        t = k * DT
        q, dq = arm.q, arm.dq
        tau = KP * (q_ref_of_t(t) - q) - KD * dq + model.gravity(q)
        tau_meas = arm.step(tau, h if t >= t_push else None)
        tau_hat = obs.update(arm.q, arm.dq, tau_meas)  # the state the step reached, with its torque
        if abs(t - (t_push - DT)) < DT / 2:
            obs.rezero()  # just before contact
        log.append((t, arm.q, tau_hat))
    return arm, obs, log


@pytest.mark.parametrize("inertia", ["urdf", "mjcf"])
def test_static_wrench_estimated_within_a_few_percent(inertia):
    model = FR3Model(inertia=inertia)
    arm, obs, log = _hold_and_push(model)
    t, q, tau_hat = log[-1]
    h_hat = wrench_from_torque(model.jacobian(q, "tool"), tau_hat)
    tau_true = model.jacobian(q, "tool").T @ H_APPLIED
    err_f = np.linalg.norm(h_hat[:3] - H_APPLIED[:3]) / np.linalg.norm(H_APPLIED[:3])
    err_m = np.linalg.norm(h_hat[3:] - H_APPLIED[3:])
    err_tau = np.abs(tau_hat - tau_true).max()
    print(f"\n[{inertia}] static push: |Δf|/|f| = {err_f:.2%}, |Δm| = {err_m:.3f} N·m, "
          f"max |Δτ| = {err_tau:.3f} N·m")
    assert err_f < 0.03 and err_m < 0.05
    # eq. 10: a first-order response, 1/K_O = 20 ms: ~63 % after one time constant.
    k_push = int(round(0.6 / DT))
    k_tau = k_push + int(round(0.02 / DT))
    frac = (log[k_tau][2] @ tau_true) / (tau_true @ tau_true)
    assert 0.5 < frac < 0.75


def test_free_motion_residual_small_with_exact_model():
    """While the arm moves (no contact), the exact model's residual stays near zero: M, C, g and
    the Cᵀ q̇ term of eq. 9 are right. The URDF model shows its inertia error as 'external'."""
    def q_ref(t):
        return Q_HOLD + 0.3 * np.sin(2 * np.pi * 0.5 * t) * np.array([1.0, 0.6, -0.8, 0.7, 1.0, -0.8, 1.0])

    peaks = {}
    for inertia in ("mjcf", "urdf"):
        _, _, log = _hold_and_push(FR3Model(inertia=inertia), q_ref, t_push=10.0, t_end=1.5)
        peaks[inertia] = max(np.abs(tau_hat).max() for t, _, tau_hat in log if t > 0.1)
    print(f"\nfree-motion residual peak: exact model {peaks['mjcf']:.3f} N·m, URDF model {peaks['urdf']:.3f} N·m")
    assert peaks["mjcf"] < 0.05
    assert peaks["urdf"] > peaks["mjcf"]


def test_wrench_estimated_while_moving():
    """The push arrives while the arm sweeps (0.5 Hz, ±0.1 rad): the exact model still recovers
    it within a few percent — the Cᵀ q̇ and M(q) terms of eq. 9 carry the motion."""
    def q_ref(t):
        return Q_HOLD + 0.1 * np.sin(2 * np.pi * 0.5 * t) * np.array([1.0, 0.6, -0.8, 0.7, 1.0, -0.8, 1.0])

    model = FR3Model(inertia="mjcf")
    _, _, log = _hold_and_push(model, q_ref, t_push=0.5, t_end=1.5)
    errs = [np.linalg.norm(wrench_from_torque(model.jacobian(q, "tool"), tau_hat)[:3] - H_APPLIED[:3])
            for t, q, tau_hat in log if t > 0.7]
    err_f = max(errs) / np.linalg.norm(H_APPLIED[:3])
    print(f"\n[mjcf] push while moving: max |Δf|/|f| = {err_f:.2%}")
    assert err_f < 0.03


def test_wrench_from_torque_inverts_eq11():
    model = FR3Model()
    J = model.jacobian(Q_HOME, "tool")
    np.testing.assert_allclose(wrench_from_torque(J, J.T @ H_APPLIED), H_APPLIED, rtol=1e-4, atol=1e-4)
    with pytest.raises(ControlError, match="J"):
        wrench_from_torque(J[:3], np.zeros(7))


def test_contact_detection_along_axis():
    n_hat = np.array([0.0, 0.0, -1.0])  # hole axis pointing down into the surface
    push_back = np.array([0.0, 0.0, 2.0, 0, 0, 0])  # the surface pushes the peg up
    assert normal_force(push_back, n_hat) == pytest.approx(2.0)
    det = ContactDetector(threshold_N=1.0, n_confirm=3)
    assert [det.update(push_back, n_hat) for _ in range(3)] == [False, False, True]
    assert not det.update(-push_back, n_hat)
    flags = ContactThresholds().cartesian_contact_flags(np.array([25.0, 0, 0, 0, 0, 0]))
    assert flags.tolist() == [True] + [False] * 5


def test_observer_refuses_bad_setup():
    model = FR3Model()
    with pytest.raises(ControlError, match="K_O"):
        MomentumObserver(model, DT, gain_per_s=5000.0)
    obs = MomentumObserver(model, DT)
    with pytest.raises(ControlError, match="reset"):
        obs.update(Q_HOME, np.zeros(7), np.zeros(7))


def test_missed_samples_are_integrated_over_and_a_long_gap_is_bridged():
    """The arm moves freely; the observer sees only every 4th sample (a loop missing ticks, the
    torque of the tick it saw held): told the periods that passed, its residual stays small;
    counted as one period, the momentum gained in the missed ticks reads as a force. A 0.3 s gap
    (the stream ended for a gripper move) is bridged: the estimate is held, not spiked."""
    model = FR3Model(inertia="mjcf")

    def q_ref(t):
        return Q_HOLD + 0.3 * np.sin(2 * np.pi * 0.5 * t) * np.array([1.0, 0.6, -0.8, 0.7, 1.0, -0.8, 1.0])

    peaks = {}
    for told in (True, False):
        arm, obs = Arm(), MomentumObserver(model, DT, gain_per_s=50.0)
        obs.reset(arm.q, arm.dq)
        peak, k = 0.0, 0
        while k < 1500:
            gap = 300 if k == 800 else 4
            for _ in range(gap):
                q, dq = arm.q, arm.dq
                tau_meas = arm.step(KP * (q_ref(k * DT) - q) - KD * dq + model.gravity(q))
                k += 1
            tau_hat = obs._update(arm.q, arm.dq, tau_meas, gap if told else 1)
            if k > 100:
                peak = max(peak, float(np.abs(tau_hat).max()))
        peaks[told] = peak
    print(f"\nfree motion seen every 4th tick: residual peak {peaks[True]:.3f} N·m told, {peaks[False]:.3f} N·m not")
    assert peaks[True] < 1.0 and peaks[False] > 5 * peaks[True]
