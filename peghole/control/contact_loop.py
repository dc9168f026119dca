"""Why an admittance bounces on a stiff arm: the contact loop along the hole axis as a linear
discrete system, and the arm's stiffness at the tip (issue #18, benchmarks/table1_bounce.py).

In contact with a rigid surface the tip does not move; the force the observer sees is the joint
impedance pushing the commanded tip x_q into the surface, F = k_tip · x_q, with k_tip the arm's
stiffness at the tip along the axis (``tip_stiffness``). One control period of the skill:

    F̂'  = F̂ + a (k_tip x_q − F̂)            a = 1 − exp(−K_O dt)   (eq. 10, first-order)
    s'   = A_d s + B_d (−F̂)                  s = [Δ, Δ̇], eq. 13 along z_e, exact ZOH
    x_q' = x_q + dt (Δ̇' + Λ (Δ' − x_q))       eq. 20, one axis

(the observer and the CLIK enter in the skill's order: sense, filter, solve, command).
``contact_loop_poles`` returns the poles of that 4-state map as s-plane frequency and damping
ratio; a damping ratio ≤ 0 is a loop that rings up until the peg lifts off (a unilateral contact:
then the filter's own slow free dynamics bring it back, and it hits again: the bounce).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class LoopPole:
    frequency_hz: float  # |Im s| / 2π
    damping_ratio: float  # −Re s / |s|
    magnitude: float  # |z| (> 1: unstable)


def contact_loop_poles(M: float, D: float, K: float, k_tip: float, Lambda: float = 150.0,
                       observer_gain_per_s: float = 500.0, dt: float = 1e-3) -> list[LoopPole]:
    """Poles of the contact loop above (one axis: M kg, D N·s/m, K N/m of eq. 13, k_tip N/m the
    arm at the tip, Λ 1/s of eq. 20, K_O 1/s of eq. 10), sorted by |z| descending."""
    A = np.array([[0.0, 1.0], [-K / M, -D / M]])
    B = np.array([[0.0], [1.0 / M]])
    E = expm(np.block([[A, B], [np.zeros((1, 3))]]) * dt)
    Ad, Bd = E[:2, :2], E[:2, 2]
    a = 1.0 - np.exp(-observer_gain_per_s * dt)
    T = np.zeros((4, 4))  # state [Δ, Δ̇, x_q, F̂]
    T[0:2, 0:2], T[0:2, 3] = Ad, -Bd  # eq. 13 with the wrench on the peg −F̂
    T[2, :] = dt * (T[1, :] + Lambda * T[0, :])  # eq. 20 on the new reference
    T[2, 2] += 1.0 - dt * Lambda
    T[3, :] = a * k_tip * T[2, :]  # the observer sees the impedance's push
    T[3, 3] += 1.0 - a
    z = np.linalg.eigvals(T).astype(complex)
    s = np.log(z) / dt
    poles = [LoopPole(float(abs(si.imag) / (2 * np.pi)), float(-si.real / abs(si)), float(abs(zi)))
             for zi, si in zip(z, s)]
    return sorted(poles, key=lambda p: -p.magnitude)


def dominant_pole(M: float, D: float, K: float, k_tip: float, **kw) -> LoopPole:
    """The least damped oscillatory pole (the largest |z| among those with a frequency)."""
    poles = contact_loop_poles(M, D, K, k_tip, **kw)
    osc = [p for p in poles if p.frequency_hz > 1e-6]
    return (osc or poles)[0]


def damping_for(M: float, K: float, k_tip: float, zeta: float = 0.3, D_max: float = 1e4, **kw) -> float:
    """The least D (N·s/m) at which the contact loop's least damped pole reaches ``zeta`` (bisection;
    nan if not even ``D_max`` does; an over-damped loop's oscillatory pole may vanish, which counts
    as reached)."""
    def ok(D: float) -> bool:
        return dominant_pole(M, D, K, k_tip, **kw).damping_ratio >= zeta

    if not ok(D_max):
        return float("nan")
    lo, hi = 0.0, D_max
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if ok(mid) else (mid, hi)
    return hi


def tip_stiffness(J: np.ndarray, joint_stiffness: np.ndarray, n: np.ndarray) -> float:
    """The arm's translational stiffness at the tip along unit ``n`` (N/m) from its joint
    stiffness K_q (N·m/rad) and the tip Jacobian J (6, nq): the compliance J K_q⁻¹ Jᵀ, its
    translational block, along n (the tip free to turn: a point contact)."""
    J = np.asarray(J, float)
    C = J[:3] @ np.diag(1.0 / np.asarray(joint_stiffness, float)) @ J[:3].T
    n = np.asarray(n, float) / np.linalg.norm(n)
    return float(1.0 / (n @ C @ n))


# --- the bounce, measured on a run's traces -----------------------------------------------------------
def bounce_metrics(t: np.ndarray, f_true: np.ndarray, f_est_n: np.ndarray, height: np.ndarray, t_end: float,
                   window_s: float = 2.0, on_N: float = 0.5, off_N: float = 0.05, off_samples: int = 5) -> dict:
    """The contact's behaviour from the first contact (true force above ``on_N``) for ``window_s``
    or until ``t_end`` (the search's end): arrays per period — t (s), the true contact force
    magnitude (N), the estimated force along n̂ (N), the tip's height along the hole axis (m).

    Returns: t_contact_s, window_s, contact_losses (the true force below ``off_N`` for at least
    ``off_samples`` periods after having been above ``on_N``), losses_per_s, out_of_contact_share,
    f_est_std_N, f_est_p2p_N, f_est_peak_hz (the largest FFT peak above 0.5 Hz of f̂_n),
    peak_true_N, lift_mm (the highest the tip rose above its median height while in contact)."""
    t, f_true, f_est_n, height = (np.asarray(a, float) for a in (t, f_true, f_est_n, height))
    on = np.flatnonzero(f_true > on_N)
    if not len(on):
        return {"t_contact_s": float("nan"), "window_s": 0.0, "contact_losses": 0, "losses_per_s": float("nan"),
                "out_of_contact_share": float("nan"), "f_est_std_N": float("nan"), "f_est_p2p_N": float("nan"),
                "f_est_peak_hz": float("nan"), "peak_true_N": 0.0, "lift_mm": float("nan")}
    t_c = t[on[0]]
    sel = (t >= t_c) & (t <= min(t_c + window_s, t_end))
    tw, ft, fe, h = t[sel], f_true[sel], f_est_n[sel], height[sel]
    span = float(tw[-1] - tw[0]) if len(tw) > 1 else 0.0
    # contact losses, with hysteresis: in → out after off_samples below off_N, out → in above on_N
    losses, state, run = 0, True, 0
    for f in ft:
        if state:
            run = run + 1 if f < off_N else 0
            if run >= off_samples:
                losses, state, run = losses + 1, False, 0
        elif f > on_N:
            state = True
    fe0 = fe - fe.mean()
    peak_hz = float("nan")
    if len(fe0) > 16:
        dt = float(np.median(np.diff(tw)))
        spec = np.abs(np.fft.rfft(fe0 * np.hanning(len(fe0))))
        freq = np.fft.rfftfreq(len(fe0), dt)
        band = freq > 0.5
        if band.any():
            peak_hz = float(freq[band][np.argmax(spec[band])])
    touching = ft > on_N
    lift = float((h.max() - np.median(h[touching])) * 1e3) if touching.any() else float("nan")
    return {"t_contact_s": float(t_c), "window_s": span, "contact_losses": int(losses),
            "losses_per_s": losses / span if span > 0 else float("nan"),
            "out_of_contact_share": float(np.mean(ft < off_N)), "f_est_std_N": float(fe.std()),
            "f_est_p2p_N": float(np.ptp(fe)), "f_est_peak_hz": peak_hz, "peak_true_N": float(ft.max()),
            "lift_mm": lift}
