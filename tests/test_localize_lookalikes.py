"""Ambiguous poses in ``peghole localize`` (issue #16): the insert block (zoo:insert:0, 49 x 39 x
12 mm) dropped anywhere on any stable face beside 0-4 boxes and cylinders, as in
``benchmarks/perception.py --placement anywhere --faces any_stable --distractors 4`` (the
benchmark's seeds, so the scans are the benchmark's).

- Seed 1004: every pose the search found sits on a larger object (the insert's model fitted to a
  corner of a box 10 cm away); the surround rule (``next_best_view.judge_views``) says so, the
  search runs again without that object (``pipeline.look_elsewhere``) and finds the insert.
  Before: reported ambiguous, its hole 348 mm off.
- Seed 1010: the insert on its side, alone; the near-symmetric turn scores within the margin on
  the scan, and the localize cell's free camera takes one more view, which decides it
  (``next_best_view.look_again``). Before: reported ambiguous, its hole 13 mm off."""

from __future__ import annotations

import pytest

from peghole.cell.localize_job import localize_trial
from peghole.config import LocalizeJob, PoseError


def _job(seed: int) -> LocalizeJob:
    job = LocalizeJob(seed=seed)
    job.camera_pose.hand_eye = PoseError()  # the benchmark's perception-alone camera errors
    job.scene.workpiece, job.scene.placement, job.scene.faces = "zoo:insert:0", "anywhere", "any_stable"
    job.scene.max_offset_m = 0.25
    job.scene.distractors = seed % 5
    return job


@pytest.mark.slow
def test_a_look_alike_on_a_box_sends_the_search_elsewhere_where_the_insert_is():
    rep = localize_trial(_job(1004)).report
    reg = rep["registration"]
    assert reg["pose_found"] and not reg["ambiguous"] and "+elsewhere" in reg["winner"], reg["winner"]
    assert "surround filled 0.0" in reg["winner"], reg["winner"]  # the pose found elsewhere lies clear
    hole = rep["holes"][0]
    assert hole["localized"] and hole["error_mm"] < 2.0, hole  # measured 0.06 mm (close look)


@pytest.mark.slow
def test_the_localize_cell_decides_a_near_symmetric_turn_with_one_more_view():
    rep = localize_trial(_job(1010)).report
    nbv = rep["next_best_view"]
    assert nbv is not None and nbv["outcome"].startswith("decided"), nbv
    assert "telling_px" in nbv and nbv["hypotheses"] >= 2, nbv  # a view was taken and judged
    reg = rep["registration"]
    assert reg["pose_found"] and not reg["ambiguous"] and "+next_best_view" in reg["winner"], reg["winner"]
    assert rep["holes"][0]["error_mm"] < 2.0, rep["holes"][0]  # measured 0.27 mm (close look)
