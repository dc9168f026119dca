"""A reduced arm cycle in the hard world (issue #18, peghole.cell.cycle_world): every effect on
(D435 artifacts, table and part tilted, an uncalibrated arm, a sharp peg, friction drawn in
0.1-0.6, 0.1 mm clearance), the table plane fitted from the scan. It runs end to end, says what
world it ran in (the effective config and the draws), and finds every hole.

Measured at seed 1 (plate, 4 views of 320 x 240, 20k RANSAC iterations, as tests/test_cycle.py's
reduced cycle), commit f6a6a19: hole errors 2.37 / 2.05 / 2.77 mm (the nominal world at the same
seed: 2.39 / 0.93 / 0.92 mm), 2 of 3 inserted (one jammed at 9.9 of 12 mm), the arm's flange error
0.538 mm RMS, table tilt 0.63 deg, part tilt 0.20 deg, friction 0.394; 25 s on this machine. The
bounds: every hole found within 4 mm (the reduced nominal cycle's own test bound, 1.4x the hard
run's worst), at least one peg in."""

from __future__ import annotations

import pytest

from peghole.cell.cycle import run_cycle
from peghole.cell.cycle_config import CycleJob
from peghole.config import load_config, write_config


def test_the_arm_cell_takes_the_world_option_and_writes_the_contact_into_the_job():
    from peghole.cell.cycle_world import contact_job
    from peghole.cell.registry import load

    job = load("arm").configure(options={"--world": "hard"})
    assert job.world.profile == "hard"
    eff = contact_job(job)
    assert (eff.workcell.clearance_m, eff.workcell.chamfer_m, eff.friction_range) == (0.0001, 0.0001, (0.1, 0.6))
    assert contact_job(eff) == eff  # idempotent: the effective config runs the same cycle
    nominal = load("arm").configure()
    assert contact_job(nominal) is nominal  # the nominal world changes nothing


@pytest.mark.slow
def test_a_reduced_hard_world_cycle_runs_and_reports_its_world(tmp_path):
    job = CycleJob(scene={"workpiece": "plate"}, seed=1, record=False, world={"profile": "hard"},
                   perception={"preprocess": {"table_plane": "fitted"}})
    job.scan.n_views = 4
    job.camera.width, job.camera.height = 320, 240
    job.perception.localize.ransac_iterations = 20000
    r = run_cycle(job)
    m = r.metrics()
    # the effective config says what world ran: the contact written into the job itself
    assert r.job.world.profile == "hard" and all(r.job.world.effects().values())
    assert r.job.workcell.clearance_m == pytest.approx(0.0001) and r.job.workcell.chamfer_m == pytest.approx(0.0001)
    assert r.job.friction_range == (0.1, 0.6) and 0.1 <= r.job.friction <= 0.6
    w = m["draws"]["world"]
    assert w["profile"] == "hard" and 0.3 < w["flange_error_rms_mm"] < 1.5  # measured 0.538
    assert 0 < w["table_tilt_deg"] <= 1.0 and 0 < w["part_tilt_deg"] <= 0.5
    # every hole found within 4 mm, at least one peg in (measured: 2.77 mm worst, 2 of 3)
    assert all(h["localized"] and h["error_mm"] < 4.0 for h in m["holes"]), m["holes"]
    assert m["inserted"] >= 1
    # the effective config reloads into the same cycle
    write_config(r.job, tmp_path / "config.yaml")
    assert load_config(tmp_path / "config.yaml", CycleJob) == r.job
