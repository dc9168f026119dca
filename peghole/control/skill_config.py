"""Settings of the insertion skill (``peghole.control.skill``), SI units, pydantic (extra forbidden).

Gains differ from the seed's Table 1 where the simulated FR3 demanded it; the reasons are on the
fields.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.control.admittance import AdmittanceGains
from peghole.control.clik import ClikGains
from peghole.control.search import LissajousParams, SpiralParams


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _default_admittance() -> AdmittanceGains:
    # Table 1 (M 15, D 30, K 45/45/150 N/m; 0.5, 1, 1.5 rotational) bounces on the simulated FR3
    # (measured, benchmarks/table1_bounce.py, docs/architecture.md "The seed's controller as
    # published"): the joint impedance is 7.9 kN/m at the tip along the axis (panel h1), and the
    # contact loop through it, eq. 20 and the observer (control.contact_loop) has ζ = 0.031 at
    # 3.7 Hz with Table 1 (ours: 0.48 at 13 Hz); ζ = 0.3 would need D_z ≈ 217 N·s/m at M_z 15 kg.
    # The first touch launches the peg: 2 lift-offs in 1.1 s, 83 % of it out of contact. Laterally, 45 N/m is stalled by friction (μF ≈ 0.6-1.2 N against
    # 45 N/m × 6 mm); along z, 150 N/m turns "a few mm under" into < 1 N, too close to the
    # observer's residual. So: 1000 N/m (3 mm under the surface = 3 N), D = 100 N·s/m, a light
    # virtual mass for a quick drop into the hole; rotation soft (3 N·m/rad) so the peg aligns.
    return AdmittanceGains(M_p=(1.0, 1.0, 1.0, 0.05, 0.05, 0.05),
                           D_p=(100.0, 100.0, 100.0, 3.0, 3.0, 3.0),
                           K_p=(1000.0, 1000.0, 1000.0, 3.0, 3.0, 3.0))


def _default_search_admittance() -> AdmittanceGains:
    # while sliding: 4000 N/m sideways (D 200) keeps the pattern's shape against friction (at 1000 N/m
    # μF of 1-3 N bends it by millimetres and the tip sticks and slips); along z and in rotation as
    # ``_default_admittance`` (a lower D_z, for a quicker drop, makes the contact bounce).
    # 30 benchmark trials (benchmarks/insertion.py --seed 1, 0.5 mm): 26/30 -> 27/30, mean search
    # 2.14 -> 1.84 s, with the press at 6 N.
    return AdmittanceGains(M_p=(1.0, 1.0, 1.0, 0.05, 0.05, 0.05),
                           D_p=(200.0, 200.0, 100.0, 3.0, 3.0, 3.0),
                           K_p=(4000.0, 4000.0, 1000.0, 3.0, 3.0, 3.0))


class ApproachConfig(_Cfg):
    above_m: float = Field(0.05, gt=0.0, description="first waypoint: this far above the hole along its axis, m")
    standoff_m: float = Field(0.005, gt=0.0, description="where the guarded descent starts, above the estimated "
                              "surface, m: more than the estimate's error along the axis (hard world: 0.80 mm mean, "
                              "3.09 mm max over 600 holes) plus the last segment's overshoot; at 3 mm a hole 1.98 mm "
                              "off along its axis met the tip in free motion (19.3 N, hard trial 119)")
    speed_m_s: float = Field(0.4, gt=0.0, le=1.0, description="peak tip speed, m/s")
    final_speed_m_s: float = Field(0.1, gt=0.0, le=1.0, description="peak tip speed of the last segment, down to "
                                   "the standoff: on a stretched arm 0.4 m/s overshoots it by ~3 mm")
    settle_s: float = Field(0.15, ge=0.05, description="hold before re-zeroing the observer, s")
    tolerance_m: float = Field(2e-4, gt=0.0)
    tolerance_deg: float = Field(0.2, gt=0.0)
    collision_N: float = Field(15.0, gt=0.0, description="estimated force that means an unexpected collision")
    timeout_s: float = Field(8.0, gt=0.0)
    through_admittance: bool = Field(False, description="eq. 17 as the seed publishes it (section 4.1: the "
                                     "admittance's reference 'is fed to (17) during the approach'): the position "
                                     "task tracks eq. 13's output around the planned path; off (ours): the path "
                                     "itself, so an observer residual in free motion cannot bend it. Measured with "
                                     "Table 1 (benchmarks/insertion.py --controller seed, 20 draws): the 0.02-0.1 N "
                                     "lateral residual against 45 N/m keeps the tip 0.3-0.7 mm off the standoff, "
                                     "above tolerance_m; 12 of 20 approaches timed out")


class ContactConfig(_Cfg):
    speed_m_s: float = Field(0.005, gt=0.0, le=0.1, description="guarded descent speed, m/s: the arm's ~12 kg "
                                                                "effective mass hits the surface with a short spike")
    threshold_N: float = Field(1.0, gt=0.0, description="contact: estimated force along n̂ above this (seed 4.3)")
    n_confirm: int = Field(5, ge=1)
    overtravel_m: float = Field(0.006, gt=0.0, description="descend at most this far past the expected surface")
    probe_m: float = Field(0.0015, gt=0.0, description="then probe this far sideways for a bore wall")
    timeout_s: float = Field(4.0, gt=0.0)


class SearchConfig(_Cfg):
    # The spiral is the default: over benchmarks/insertion.py --trials 100 --seed 1 it inserted 100 % at
    # 0.5 mm and 96 % at 0.2 mm, eq. 19's Lissajous 80 % and 73 % (it crosses the likeliest region, the
    # centre, at its top speed of ~55 mm/s and the peg has no time to drop).
    pattern: Literal["lissajous", "spiral"] = "spiral"
    # eq. 19 over ±6 mm (5 mm estimate error + 1 mm grasp offset) at 1.0 / 1.1 Hz: 99 % of such
    # errors pass within 0.6 mm of the path in 10 s (2.7 s mean); peak speed ~55 mm/s.
    lissajous: LissajousParams = Field(default_factory=lambda: LissajousParams(
        a_x_m=0.006, a_y_m=0.006, omega_x_rad_s=2 * np.pi * 1.0, omega_y_rad_s=2 * np.pi * 1.1))
    # the same disc by an Archimedean spiral of 1 mm pitch (the capture window is ±0.75 mm) at 30 mm/s
    spiral: SpiralParams = Field(default_factory=lambda: SpiralParams(pitch_m=0.001, speed_m_s=0.03,
                                                                      max_radius_m=0.0075))
    capture_pitch_ratio: float | None = Field(1.5, gt=0.0, description="a hole's plan sets the spiral's pitch to "
                                              "at most this times its capture radius (clearance / 2 + the peg's "
                                              "chamfer) and stretches the timeout by as much "
                                              "(peghole.control.insert_plan); None: the pitch as set. The default "
                                              "peg (0.5 mm chamfer) keeps 1 mm down to 0.34 mm clearance, 0.83 mm "
                                              "at 0.1 mm. 2 (turns one capture diameter apart) left the tip's true "
                                              "path 0.57 mm from a Ø6.3 mm hole's centre at 0.14 mm clearance: "
                                              "benchmarks/parts.py 110/114 -> 113/114")
    press_force_N: float = Field(6.0, gt=0.0, description="pressing force: the desired tip runs F/K_z under the "
                                                          "surface ('some millimetres', seed 4.4)")
    ramp_s: float = Field(0.3, gt=0.0, description="the pattern's amplitude ramps in over this time")
    press_ramp_s: float = Field(0.6, gt=0.0, description="the press builds up over this time after contact (a "
                                                        "full press from the first moment of a fast pattern stalls it)")
    drop_m: float = Field(0.001, gt=0.0, description="hole detected: tip this far below the contact plane")
    pause_drop_m: float = Field(0.0001, gt=0.0, description="a smaller drop pauses the pattern (possible hole)")
    pause_s: float = Field(0.25, ge=0.0, description="pause per suspected hole (longer while the peg still sinks)")
    cooldown_s: float = Field(0.1, ge=0.0, description="the pattern runs at least this long between pauses, s")
    pause_gap_s: float = Field(0.04, ge=0.0, description="a pause episode goes on through gaps in the suspicion "
                               "up to this long (a bouncing peg's impacts, ~20 ms each; 0: every gap ends it), s")
    pause_hold_sinking: bool = Field(True, description="a pause episode goes on through any gap while the tip still "
                                     "sinks (a sharp peg's edge going in: the force is back before the dip is deep)")
    ceiling_m: float = Field(0.0003, ge=0.0, description="the compliant reference stays at most this far above "
                             "the surface (a knock on the rim does not launch the peg)")
    pause_force_ratio: float = Field(0.3, ge=0.0, lt=1.0, description="…or when the force along n̂ falls "
                                     "below this share of the press force")
    local_spiral: SpiralParams = Field(default_factory=lambda: SpiralParams(pitch_m=0.0004, speed_m_s=0.01,
                                                                            max_radius_m=0.0012),
                                       description="after a dip that did not go in: a small spiral around it")
    tabu_m: float = Field(0.001, ge=0.0, description="no new pause within this of one that found nothing, m")
    local_max: int = Field(3, ge=0, description="at most this many local looks per search")
    align_to_surface: bool = Field(False, description="once the surface fit is good, turn the peg flush with it "
                                   "(and insert along it); off: it did not raise the success rate")
    n_confirm: int = Field(5, ge=1)
    lost_contact_N: float = Field(0.4, gt=0.0, description="below this force for lost_contact_s = contact lost")
    lost_contact_s: float = Field(0.4, gt=0.0)
    timeout_s: float = Field(10.0, gt=0.0)
    # the search scaled by the estimate's stated uncertainty (peghole.control.search_plan, issue #18)
    sigma_k: float | None = Field(3.0, gt=0.0, description="a hole whose estimate states a position sigma: the "
                                  "spiral reaches k sigma (3: a 2D Gaussian error lies within it with probability "
                                  "98.9 %), never less than spiral.max_radius_m, clamped to the hole's own face; "
                                  "and a square/rect hole's yaw sweep k yaw-sigma; None: the configured search, "
                                  "whatever the estimate states")
    budget_factor: float = Field(1.2, ge=1.0, description="a scaled search's timeout: this times the spiral's path "
                                 "to its radius at its speed, plus budget_extra_s (estimate: the default 7.5 mm "
                                 "spiral takes 5.9 s against its 10 s timeout)")
    budget_extra_s: float = Field(4.0, ge=0.0, description="…plus this: pauses over dips, up to local_max local "
                                  "looks (1.1 s each), a shaped hole's first yaw sweep (estimate)")
    max_search_s: float = Field(90.0, gt=0.0, description="a hole whose stated uncertainty needs a longer search "
                                "is refused before any motion, with the numbers (90 s: a 6.6 mm sigma, the seed "
                                "paper's worst hole 16.5 mm off as a 2.5 sigma event, needs 78 s)")
    far_speed_m_s: float | None = Field(0.02, gt=0.0, description="a search scaled beyond spiral.max_radius_m runs "
                                        "its spiral at most this fast: from outside, the peg's edge meets the "
                                        "hole's unchamfered rim edge-on, and at 30 mm/s the impact exceeded the "
                                        "30 N limit (benchmarks/insertion.py --error-mm 8 16.5, the same draws: "
                                        "8 mm 7/10 -> 9/10, 16.5 mm 4/10 -> 7/10); None: spiral.speed_m_s")


class InsertConfig(_Cfg):
    engage_m: float = Field(0.001, ge=0.0, description="on detection the peg goes this much deeper at once (seed 4.4)")
    depth_m: float | None = Field(None, gt=0.0, description="then this much along the estimated axis; None: from "
                                  "the hole (peghole.control.insert_plan: a through hole its depth, a blind one a "
                                  "share of it), or the seed's 7 mm (section 4.4) for a skill given no plan")
    speed_m_s: float = Field(0.025, gt=0.0, description="peak insertion speed, m/s")
    push_force_N: float = Field(3.0, ge=0.0, description="the desired leads the peg by F/K_z along the axis")
    tolerance_m: float = Field(5e-4, gt=0.0, description="reached when within this of the target depth")
    jam_s: float = Field(0.6, gt=0.0, description="no progress for this long after the ramp = jammed")
    seated_m: float | None = Field(None, gt=0.0, description="…unless the peg is at least this deep below the "
                                   "surface: then it is seated; None: from the hole's plan, or 7.5 mm (the seed's "
                                   "target is drop + engage + depth_m = 9 mm, the task 7 mm)")
    timeout_s: float = Field(4.0, gt=0.0)

    def seed_resolved(self) -> "InsertConfig":
        """The settings with the seed's values where the hole's plan would go (a skill run with
        no plan: depth 7 mm, seated 7.5 mm)."""
        return self.model_copy(update={"depth_m": SEED_DEPTH_M if self.depth_m is None else self.depth_m,
                                       "seated_m": SEED_SEATED_M if self.seated_m is None else self.seated_m})


SEED_DEPTH_M, SEED_SEATED_M = 0.007, 0.0075


class ReleaseConfig(_Cfg):
    relax_s: float = Field(0.15, ge=0.0, description="desired = actual before opening, to relax the force")
    open_s: float = Field(0.1, ge=0.0)


class RetractConfig(_Cfg):
    distance_m: float = Field(0.04, gt=0.0, description="back out this far along the estimated axis")
    speed_m_s: float = Field(0.1, gt=0.0, description="peak retract speed, m/s")
    clear_N: float = Field(1.5, gt=0.0, description="out of contact: estimated force below this")
    timeout_s: float = Field(5.0, gt=0.0)


class LimitsConfig(_Cfg):
    """Checked on the estimates low-passed over ``filter_s`` (an impact's millisecond spike is
    not a sustained excessive force)."""

    filter_s: float = Field(0.02, gt=0.0)
    force_N: float = Field(30.0, gt=0.0, description="estimated contact force magnitude")
    moment_Nm: float = Field(3.0, gt=0.0, description="estimated contact moment magnitude at the tip")
    workspace_m: float = Field(0.015, gt=0.0, description="tip distance from the estimated axis")
    speed_m_s: float = Field(0.3, gt=0.0, description="tip speed in contact phases")


class SkillConfig(_Cfg):
    """All of the insertion skill's settings (SI units)."""

    observer_gain_per_s: float = Field(500.0, gt=0.0, description="K_O of eq. 9-10 (1/s)")
    rezero_window: int = Field(50, ge=1)
    admittance: AdmittanceGains = Field(default_factory=_default_admittance,
                                        description="eq. 13 gains from hole detection on (engage, insert, ...)")
    admittance_search: AdmittanceGains | None = Field(
        default_factory=_default_search_admittance,
        description="other gains until the hole is found (None: the same as ``admittance``); 30 N·m/rad in "
                    "rotation did not raise the success rate")
    clik: ClikGains = Field(default_factory=ClikGains)
    posture_gain: float = Field(2.0, ge=0.0)
    planned_feedforward: bool = Field(False, description="in contact, feed the planned motion's velocity to the "
                                      "joint impedance")
    # benchmarks/shapes.py --trials 8 --clearances 0.1 (square + rect, yaw error 0-2°, position 0-2 mm):
    # no rotation search 6/16; ±3° at 1 Hz 14/16, at 2 Hz 14/16; ±4° at 2 Hz 11/16 (the sweep against a
    # blocked wall exceeded the 3 N·m moment limit at 30 N·m/rad); ±3° at 2 Hz with 10 N·m/rad 15/16
    yaw_search_deg: float = Field(3.0, ge=0.0, le=45.0, description="square/rect holes: the rotation search's "
                                  "amplitude about the axis (the yaw estimate's uncertainty), deg; 0: none, the "
                                  "peg only turned to the believed yaw. Round holes ignore it")
    yaw_search_hz: float = Field(2.0, gt=0.0, le=10.0, description="the rotation search's frequency, Hz")
    yaw_sweep_press_ratio: float = Field(1.0, gt=0.0, le=1.0, description="the press during the first yaw sweep "
                                         "at the contact point, a share of search.press_force_N: for a large yaw "
                                         "uncertainty at a good position (0.3 with yaw_search_deg 12 at 0.5 Hz "
                                         "inserted a 10° yaw error at 0 mm; at 6 N the peg, turned on its "
                                         "corners, walked 1 mm off the spot)")
    yaw_station_m: float | None = Field(None, gt=0.0, description="square/rect holes: the spiral stops every this "
                                        "much of its path for one yaw sweep (a yaw error of ~10° dips nowhere, so "
                                        "no pause would start one); None: sweeps only at the contact point and over "
                                        "dips. A hole's plan sets it when a stated yaw sigma widens the sweep")
    yaw_station_radius_m: float | None = Field(None, gt=0.0, description="…out to this radius of the spiral, m")
    yaw_stiffness_Nm_rad: float = Field(10.0, gt=0.0, description="square/rect holes: the search admittance's "
                                        "stiffness about the peg axis until the hole is found (3 N·m/rad, the "
                                        "round peg's, lets the observer's 0.01-0.03 N·m moment residual turn the "
                                        "peg 0.5-1.5°: a 10 mm square peg at 0.2 mm clearance jams beyond ~1.1°; "
                                        "30 made a sweep blocked by a wall exceed the moment limit). The insertion "
                                        "keeps ``admittance``'s (soft: the bore's walls turn the peg true; stiff, "
                                        "2 of 40 insertions at 0.2 mm crept past their timeout)")
    approach: ApproachConfig = Field(default_factory=ApproachConfig)
    contact: ContactConfig = Field(default_factory=ContactConfig)
    search: SearchConfig = Field(default_factory=SearchConfig)
    insert: InsertConfig = Field(default_factory=InsertConfig)
    release: ReleaseConfig = Field(default_factory=ReleaseConfig)
    retract: RetractConfig = Field(default_factory=RetractConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)
