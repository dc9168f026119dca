"""Seed 000's localization as published (Algorithm 1, section 5), as a ``PerceptionConfig``
(issue #18's ``--registration seed``).

``registration_config("seed")`` changes what the paper describes differently from ours, and only
that: the views' poses are tied to camera 1's frame (F_c^1: "localize them in the coordinate
frame F_c^1", the pose graph anchored on view 0, not on the robot's poses); the registration to
the CAD is FPFH + RANSAC, then ICP (Algorithm 1, lines 2-8: no nominal-pose hypotheses); each
hole's centre and axis are transferred from the CAD through that registration (no rim measured).
``registration_config("ours")`` is the default ``PerceptionConfig``. Preprocessing, the pose
graph and the verification bounds stay ours (the paper gives no numbers for them).
"""

from __future__ import annotations

from typing import Literal

from peghole.config import PerceptionConfig

Registration = Literal["ours", "seed"]
REGISTRATIONS: tuple[str, ...] = ("ours", "seed")


def seed_config(base: PerceptionConfig | None = None) -> PerceptionConfig:
    """``base`` (default: ours) with Algorithm 1's choices."""
    cfg = (base or PerceptionConfig()).model_copy(deep=True)
    cfg.reconstruct.anchor = "view0"  # poses in camera 1's frame F_c^1
    cfg.localize.global_method = "ransac"  # FPFH + RANSAC (Alg. 1 l. 2-6), then ICP (l. 7-8)
    cfg.localize.holes.enabled = False  # holes transferred from the CAD (sec. 5.3)
    return cfg


def registration_config(name: str, base: PerceptionConfig | None = None) -> PerceptionConfig:
    """ours: ``base`` (default ``PerceptionConfig()``) unchanged; seed: ``seed_config(base)``."""
    if name not in REGISTRATIONS:
        raise ValueError(f"registration {name!r}: one of {', '.join(REGISTRATIONS)}")
    return (base or PerceptionConfig()).model_copy(deep=True) if name == "ours" else seed_config(base)


def registration_perception_dict(name: str) -> dict:
    """``registration_config(name)`` as the plain dict a cell's config takes for its ``perception``
    section (the command line's ``--registration``)."""
    return registration_config(str(name)).model_dump(mode="json")
