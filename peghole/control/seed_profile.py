"""Seed 000's insertion controller as published, as a ``SkillConfig`` (issue #18).

``controller_config("seed")`` sets every field the paper gives a value for, and only those, to the
paper's value; ``controller_config("ours")`` is the default ``SkillConfig``. What the paper states
(section 4, Table 1):

* eq. 13's M_p, D_p, K_p of Table 1 in every phase (search and insertion alike: no second set);
* the CLIK gains of Table 1: K = 150 (eq. 17), Λ = 150 / 30 (eq. 20), k = 5 (eq. 17);
* the approach through the admittance: "the reference trajectory output by the admittance filter
  (13) is fed to the inverse kinematics algorithms (17), during the approach phase"
  (``approach.through_admittance``);
* eq. 19's Lissajous search, the desired "some millimetres under the hole surface" (section 4.4);
* on detection 1 mm deeper at once, then 7 mm along the estimated axis (already our defaults).

What it does not give, and what this profile therefore takes from elsewhere (each said below):
the Lissajous amplitudes and frequencies, the contact threshold and how many millimetres "some"
is. Everything the paper does not describe (pauses over a possible hole, local spirals, limits,
timeouts) stays as ours: the profile changes the controller, not the skill's safety net.

Measured on the nominal simulated FR3 (docs/architecture.md, "The seed's controller as
published"): 1 of 20 draws inserted at 0.5 mm (ours: 20 of 20 with the spiral); 12 approaches
did not settle, 7 searches lost contact — Table 1's contact loop has ζ = 0.031 at the FR3's
7.9 kN/m tip stiffness (``control.contact_loop``), and the first touch launches the peg.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from peghole.control.admittance import AdmittanceGains
from peghole.control.clik import ClikGains
from peghole.control.search import LissajousParams
from peghole.control.skill_config import SkillConfig

Controller = Literal["ours", "seed"]
CONTROLLERS: tuple[str, ...] = ("ours", "seed")

# seed 000, Table 1 ("Gain matrices adopted in the task execution"), verbatim
TABLE1_M_P = (15.0, 15.0, 15.0, 0.5, 0.5, 0.5)  # kg, kg·m²
TABLE1_D_P = (30.0, 30.0, 30.0, 1.0, 1.0, 1.0)  # N·s/m, N·m·s/rad
TABLE1_K_P = (45.0, 45.0, 150.0, 1.5, 1.5, 1.5)  # N/m, N·m/rad
TABLE1_K = (150.0, 150.0, 150.0)  # eq. 17 position gain, 1/s
TABLE1_LAMBDA = (150.0, 150.0, 150.0, 30.0, 30.0, 30.0)  # eq. 20, 1/s
TABLE1_k = 5.0  # eq. 17 alignment gain, 1/s

# eq. 19: the paper gives no a_x, a_y, ω_x, ω_y. LissajousParams' own defaults are the repo's
# reading of the paper (peghole.control.search: 6 mm covers its ~4 mm mean hole error, 0.9 / 1.0 Hz
# covers the disc within 0.7 mm in one 10 s pattern, 1.5 mm in its 5 s mean search time)
SEED_LISSAJOUS = LissajousParams()
# "some millimetres under the hole surface" (section 4.4): 5 mm is our reading; at Table 1's
# K_z = 150 N/m that presses with 0.75 N
SEED_PRESS_DEPTH_M = 0.005
# "a contact is detected when the projection of the estimated contact force (12) on n̂ exceeds a
# certain threshold" (section 4.3): no number given; ours (1 N) is kept
SEED_CONTACT_THRESHOLD_N = 1.0


def table1_gains() -> AdmittanceGains:
    """eq. 13's gains of Table 1."""
    return AdmittanceGains(M_p=TABLE1_M_P, D_p=TABLE1_D_P, K_p=TABLE1_K_P)


def seed_config(base: SkillConfig | None = None) -> SkillConfig:
    """``base`` (default: ours) with every setting seed 000 publishes set to the published value
    (see the module doc for which ones, and what stands in for the ones it leaves open)."""
    b = base or SkillConfig()
    k_z = TABLE1_K_P[2]
    search = b.search.model_copy(update={
        "pattern": "lissajous", "lissajous": SEED_LISSAJOUS,
        "press_force_N": SEED_PRESS_DEPTH_M * k_z})  # F = K_z · depth (search.press_depth_m)
    return b.model_copy(update={
        "admittance": table1_gains(), "admittance_search": None,  # one set of gains throughout
        "clik": ClikGains(K=TABLE1_K, Lambda=TABLE1_LAMBDA, k=TABLE1_k),
        "approach": b.approach.model_copy(update={"through_admittance": True}),
        "contact": b.contact.model_copy(update={"threshold_N": SEED_CONTACT_THRESHOLD_N}),
        "search": search})


def controller_config(name: str, base: SkillConfig | None = None) -> SkillConfig:
    """The skill's settings of controller ``name``: "ours" (``base`` or the default) or "seed"
    (``seed_config``)."""
    if name == "ours":
        return base or SkillConfig()
    if name == "seed":
        return seed_config(base)
    from peghole.errors import ConfigError

    raise ConfigError(f"controller {name!r}: choose one of {', '.join(CONTROLLERS)}")


def controller_skill_dict(name: str) -> dict:
    """``controller_config(name)`` as the plain dict a cell's config takes for its ``skill``
    section (the command line's ``--controller``)."""
    return controller_config(str(name)).model_dump(mode="json")


def lissajous_hz(f_x: float, f_y: float, a_m: float = 0.006) -> LissajousParams:
    """eq. 19 with both amplitudes ``a_m`` and the frequencies in Hz."""
    return LissajousParams(a_x_m=a_m, a_y_m=a_m, omega_x_rad_s=2 * np.pi * f_x, omega_y_rad_s=2 * np.pi * f_y)
