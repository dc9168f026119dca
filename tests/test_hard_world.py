"""One localize run in the simulated hard world (issue #18) at a fixed seed: every D435 artifact
on, the table tilted and the part on an uneven support. With the table plane fitted from the scan
the part is still found; assuming the table level (z = 0) it is not found well.

Tolerance: at seed 1000 (plate, 8 views, no hand-eye error, as benchmarks/perception.py runs it)
the fitted-table run measured hole errors 1.26 / 1.16 / 1.28 mm and the known-table run 5.7 /
6.7 / 5.7 mm (the table there is tilted ~0.8 deg, about the nominal place). 2.5 mm is twice the
fitted run's worst and half the 5 mm gross-failure line; 4 mm for the known-table run is well
below its best, so a change in either direction fails the test."""

from __future__ import annotations

import pytest

from peghole.cell.registry import load

pytestmark = pytest.mark.slow


def _hard_run(table_plane: str) -> dict:
    cell = load("localize")
    job = cell.configure(options={"--world": "hard", "--workpiece": "plate", "--hand-eye-error-mm": 0.0,
                                  "--hand-eye-error-deg": 0.0},
                         sets={"perception.preprocess.table_plane": table_plane})
    return cell.run(job, 1000).report


def test_hard_world_localizes_the_plate_with_the_table_fitted_and_not_with_it_assumed():
    fitted = _hard_run("fitted")
    assert fitted["registration"]["pose_found"] and all(h["localized"] for h in fitted["holes"])
    assert max(h["error_mm"] for h in fitted["holes"]) < 2.5
    known = _hard_run("known")
    assert min(h["error_mm"] for h in known["holes"]) > 4.0
