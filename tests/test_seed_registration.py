"""Seed 000's localization as published (issue #18's ``--registration seed``): Algorithm 1's
choices in the perception section of the cells that localize, and nothing else changed."""

from __future__ import annotations

import pytest

from peghole.cell.registry import load
from peghole.config import PerceptionConfig
from peghole.errors import ConfigError
from peghole.perception.seed_profile import registration_config


def test_seed_registration_is_algorithm_1_and_ours_is_the_default():
    assert registration_config("ours") == PerceptionConfig()
    seed = registration_config("seed")
    assert seed.reconstruct.anchor == "view0"  # camera 1's frame
    assert seed.localize.global_method == "ransac" and not seed.localize.holes.enabled
    # nothing else moves: the same config once those three are put back
    back = seed.model_copy(deep=True)
    back.reconstruct.anchor, back.localize.global_method = "robot_prior", "auto"
    back.localize.holes.enabled = True
    assert back == PerceptionConfig()
    with pytest.raises(ValueError, match="one of ours, seed"):
        registration_config("theirs")


def test_registration_option_sets_the_perception_section_of_arm_and_localize():
    for cell in ("arm", "localize"):
        cfg = load(cell).configure(options={"--registration": "seed", "--views": 4},
                                   sets={"perception.localize.ransac_iterations": 5000})
        assert cfg.perception.reconstruct.anchor == "view0" and cfg.perception.localize.global_method == "ransac"
        assert cfg.perception.localize.ransac_iterations == 5000 and cfg.scan.n_views == 4  # the rest on top
    with pytest.raises(ConfigError, match="--registration is not an option of the gantry cell"):
        load("gantry").configure(options={"--registration": "seed"})


@pytest.mark.slow
def test_seed_registration_localizes_the_plate_from_the_cad_alone():
    """The plate at seed 1000 (8 views, no hand-eye error): Algorithm 1 finds the pose and every
    hole comes from the CAD (no rim measured). Measured at the commit that added this: hole errors
    0.43 / 1.40 / 0.58 mm (ours, rims measured: 0.68 / 0.42 / 0.56 mm on the same scan); 3 mm is
    about twice the seed's worst."""
    cell = load("localize")
    job = cell.configure(options={"--registration": "seed", "--workpiece": "plate", "--hand-eye-error-mm": 0.0,
                                  "--hand-eye-error-deg": 0.0})
    rep = cell.run(job, 1000).report
    assert rep["registration"]["pose_found"] and all(h["localized"] for h in rep["holes"])
    assert all(h["source"] == "cad" for h in rep["holes"]), [h["source"] for h in rep["holes"]]
    assert max(h["error_mm"] for h in rep["holes"]) < 3.0, [h["error_mm"] for h in rep["holes"]]
