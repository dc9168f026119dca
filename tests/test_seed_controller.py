"""Seed 000's controller as published (issue #18): the profile's numbers, the contact loop's poles,
the bounce metric, and one simulated insertion per controller."""

from __future__ import annotations

import numpy as np
import pytest

from peghole.control.contact_loop import bounce_metrics, contact_loop_poles, damping_for, dominant_pole, tip_stiffness
from peghole.control.seed_profile import controller_config, seed_config
from peghole.control.skill_config import SkillConfig

# seed 000, Table 1, typed from the paper (not from seed_profile)
PAPER_M_P = [15, 15, 15, 0.5, 0.5, 0.5]
PAPER_D_P = [30, 30, 30, 1, 1, 1]
PAPER_K_P = [45, 45, 150, 1.5, 1.5, 1.5]
PAPER_K = [150, 150, 150]
PAPER_LAMBDA = [150, 150, 150, 30, 30, 30]
PAPER_k = 5


def test_seed_profile_carries_table1_exactly():
    s = seed_config()
    assert list(s.admittance.M_p) == PAPER_M_P
    assert list(s.admittance.D_p) == PAPER_D_P
    assert list(s.admittance.K_p) == PAPER_K_P
    assert s.admittance_search is None  # one set of gains in every phase, as in the paper
    assert list(s.clik.K) == PAPER_K and list(s.clik.Lambda) == PAPER_LAMBDA and s.clik.k == PAPER_k
    assert s.approach.through_admittance  # eq. 17 on eq. 13's output (section 4.1)
    assert s.search.pattern == "lissajous"
    assert s.search.press_force_N == pytest.approx(150 * 0.005)  # 5 mm under at K_z = 150 N/m
    assert controller_config("ours") == SkillConfig()
    assert not SkillConfig().approach.through_admittance


def test_controller_option_writes_the_profile_into_the_cells_config():
    from peghole.cell.registry import load
    from peghole.errors import ConfigError

    for cell in ("insert", "arm"):
        cfg = load(cell).configure(options={"--controller": "seed"})
        assert cfg.skill == seed_config()  # every field the profile sets is in the effective config
    cfg = load("insert").configure(options={"--controller": "seed", "--pattern": "spiral"})
    assert cfg.skill.search.pattern == "spiral" and list(cfg.skill.admittance.K_p) == PAPER_K_P
    with pytest.raises(ConfigError, match="ours, seed"):
        load("insert").configure(options={"--controller": "theirs"})


def test_contact_loop_without_contact_is_the_filter_alone():
    # k_tip = 0: eq. 13 decouples; its pole is the analytic ω_n √(1 − ζ²), ζ = D / 2√(KM)
    p = dominant_pole(15.0, 30.0, 150.0, 0.0)
    wn, zeta = np.sqrt(150 / 15), 30 / (2 * np.sqrt(150 * 15))
    assert p.frequency_hz == pytest.approx(wn * np.sqrt(1 - zeta**2) / (2 * np.pi), rel=1e-6)
    assert p.damping_ratio == pytest.approx(zeta, rel=1e-6)
    assert len(contact_loop_poles(15.0, 30.0, 150.0, 0.0)) == 4


def test_table1_contact_loop_is_barely_damped_at_the_fr3_tip():
    """benchmarks/table1_bounce.py measured k_tip = 7.9 kN/m at the first touch (panel h1, FR3
    joint stiffness 3000..2000 N·m/rad): Table 1 along z_e gives ζ = 0.031 at 3.7 Hz, ours
    (1 / 100 / 1000) ζ = 0.48 at 13.2 Hz; ζ = 0.3 with M 15, K 150 needs D ≈ 217 N·s/m."""
    k_tip = 7.9e3
    t1, ours = dominant_pole(15.0, 30.0, 150.0, k_tip), dominant_pole(1.0, 100.0, 1000.0, k_tip)
    assert t1.damping_ratio < 0.05 and 3.0 < t1.frequency_hz < 4.5
    assert ours.damping_ratio > 0.4
    assert damping_for(15.0, 150.0, k_tip, 0.3) == pytest.approx(217.0, abs=5.0)
    # a stiffer tip (the skill_config comment's 35 kN/m) makes Table 1's loop unstable
    assert dominant_pole(15.0, 30.0, 150.0, 3.5e4).magnitude > 1.0


def test_tip_stiffness_of_a_decoupled_arm():
    J = np.zeros((6, 3))
    J[:3, :3] = np.diag([0.5, 1.0, 2.0])  # tip displacement per joint radian
    K_q = np.array([3000.0, 3000.0, 2000.0])
    # along x: K_q / J² = 3000 / 0.25; along z: 2000 / 4
    assert tip_stiffness(J, K_q, [1, 0, 0]) == pytest.approx(12000.0)
    assert tip_stiffness(J, K_q, [0, 0, 1]) == pytest.approx(500.0)


def test_bounce_metrics_counts_lift_offs():
    t = np.arange(0.0, 1.0, 1e-3)
    f = np.where((t % 0.25) < 0.1, 5.0, 0.0)  # in contact 0.1 s of every 0.25 s: 4 touches, 4 lift-offs
    f[t < 0.05] = 0.0  # the first touch at 0.05 s
    h = np.where(f > 0, 0.0, 3e-4)
    m = bounce_metrics(t, f, f, h, t_end=1.0, window_s=2.0)
    assert m["t_contact_s"] == pytest.approx(0.05)
    assert m["contact_losses"] == 4
    assert m["lift_mm"] == pytest.approx(0.3)
    assert m["f_est_peak_hz"] == pytest.approx(4.0, abs=0.3)


def _run(controller: str):
    from peghole.cell.insert_job import InsertJob, run_insert
    from peghole.control.skill import PHASES

    job = InsertJob(workpiece="panel", hole="h1", position_error_m=0.003, axis_error_deg=1.0, seed=3, start="above",
                    record=True, skill=controller_config(controller))
    r = run_insert(job)
    tr = r.traces
    t, phase = np.asarray(tr["t"]), np.asarray(tr["phase"])
    after = np.isin(phase, [PHASES.index(p) for p in ("engage", "insert", "release", "retract")])
    t_end = float(t[np.flatnonzero(after)[0]]) if after.any() else float(t[-1])
    return r, bounce_metrics(t, tr["f_true"], tr["f_est_n"], np.asarray(tr["tip_hole"])[:, 2], t_end, window_s=1.0)


@pytest.mark.slow
def test_seed_profile_runs_end_to_end_and_bounces_where_ours_does_not():
    """benchmarks/table1_bounce.py on this draw (panel h1, 3 mm / 1°, seed 3, 0.5 mm) measured:
    ours 0 contact losses, 0 % of the time out of contact, lift 0.01 mm, inserted; the seed 2
    losses in 1.07 s, 83 % out of contact, lift 0.32 mm, aborted ("lost_contact"). Margins: at
    least 1 loss against 0, ≥ 50 % out of contact against ≤ 5 %, lift ≥ 0.15 mm against ≤ 0.05 mm."""
    r_seed, seed = _run("seed")
    r_ours, ours = _run("ours")
    assert r_seed.timeline[0].get("phase") == "approach" and any(p["phase"] == "search" for p in r_seed.timeline)
    assert r_seed.out_of_contact  # it ended out of contact (the skill retracted)
    assert seed["contact_losses"] >= 1 and ours["contact_losses"] == 0
    assert seed["out_of_contact_share"] >= 0.5 and ours["out_of_contact_share"] <= 0.05
    assert seed["lift_mm"] >= 0.15 and ours["lift_mm"] <= 0.05
    assert r_ours.success
