"""Compliant insertion control after the seed's section 4: momentum observer and wrench estimate
(eq. 8–12), admittance filter (eq. 13–14), CLIK approach/search (eq. 15–20), search patterns
(eq. 19 and a spiral), and the insertion skill (the state machine over a robot interface)."""

from peghole.control.admittance import AdmittanceFilter, AdmittanceGains
from peghole.control.clik import (AlignmentTask, ClikGains, ConflictReport, PoseTask, PositionTask, PostureTask,
                                  check_conflict, solve_clik)
from peghole.control.observer import (ContactDetector, ContactThresholds, MomentumObserver, normal_force,
                                      wrench_from_torque)
from peghole.control.search import (LissajousParams, SpiralParams, lissajous, press_depth_m, search_target,
                                    spiral)
from peghole.control.skill import InsertionSkill, SkillResult
from peghole.robots.interface import RobotInterface, RobotState
from peghole.control.skill_config import SkillConfig

__all__ = [
    "AdmittanceFilter",
    "AdmittanceGains",
    "AlignmentTask",
    "ClikGains",
    "ConflictReport",
    "ContactDetector",
    "ContactThresholds",
    "InsertionSkill",
    "LissajousParams",
    "MomentumObserver",
    "PoseTask",
    "PositionTask",
    "PostureTask",
    "RobotInterface",
    "RobotState",
    "SkillConfig",
    "SkillResult",
    "SpiralParams",
    "check_conflict",
    "lissajous",
    "normal_force",
    "press_depth_m",
    "search_target",
    "solve_clik",
    "spiral",
    "wrench_from_torque",
]
