"""Settings of the whole assembly cycle (``peghole run``), SI units unless a name says ``_mm``;
pydantic, unknown keys rejected, loaded from YAML with ``peghole.config.load_config``."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from peghole.config import (CameraConfig, KinematicErrors, NextBestViewConfig, PerceptionConfig, PoseError,
                            ScanPlanConfig, SceneConfig, WorldConfig, _Cfg)
from peghole.control.skill_config import SkillConfig
from peghole.sim.workcell import WorkcellConfig


class HandEyeBelief(_Cfg):
    """The hand-eye transform the cell believes in.

    ``assumed``: the true mount off by ``error`` (believed = true · E; by default exactly 1 mm and
    0.3° in random directions); ``file``: read from ``calibration_file`` (``peghole calibrate hand-eye``);
    ``calibrate``: the true mount differs from the nominal CAD mount by ``mount_error_m`` /
    ``mount_error_deg`` and a simulated eye-in-hand calibration (chessboard on the table, the
    seed's leave-one-out filter) at the start of the run gives the believed one."""

    mode: Literal["assumed", "file", "calibrate"] = "assumed"
    mount_error_m: float = Field(0.003, ge=0.0, le=0.02, description="calibrate: true vs nominal mount, m")
    mount_error_deg: float = Field(0.3, ge=0.0, le=5.0, description="calibrate: true vs nominal mount, deg")
    error: PoseError = Field(PoseError(translation_m=0.001, rotation_deg=0.3, spread="fixed"),
                             description="assumed: believed vs true hand-eye")
    calibration_file: str | None = Field(None, description="file: YAML from `peghole calibrate hand-eye`")
    tare: bool = Field(True, description="calibrate: also measure the stereo depth's disparity offset on the same "
                       "board (the D400's tare: PnP gives the board's plane, the depth frames' trimmed-mean disparity "
                       "against it the offset) and take it out of every scan frame; `calibration.tare`")
    stations: int = Field(20, ge=8, le=60, description="calibrate: the board stations of the simulated session")
    kinematics: bool = Field(True, description="calibrate: also calibrate the arm's own geometry (every joint's zero "
                             "and link offset) with the hand-eye on the same board images, and move, aim and "
                             "pose the camera with it; `calibration.arm_kinematics`")
    kinematics_prior: KinematicErrors = Field(default_factory=KinematicErrors, description="kinematics: the "
                                              "prior, an uncalibrated arm's accuracy class (its joint_offset_deg and "
                                              "link_offset_m; `enabled` plays no part here)")


class RackConfig(_Cfg):
    """The peg rack: one vertical slot per hole, in a row along base x, tips resting on the slot
    floors. A peg stands in its slot with radial play; the Franka hand's parallel pads centre it
    across the fingers (closing direction) and square it about the pad normal, so what the grasp
    keeps is the play along the pads and a tilt about the closing axis."""

    first_slot_xy_m: tuple[float, float] = (0.30, -0.42)
    slot_pitch_m: float = Field(0.05, gt=0.02)
    floor_z_m: float = Field(0.02, description="height of the slot floors (the peg tips) above the base")
    play_m: float = Field(0.001, ge=0.0, le=0.003, description="radial play of a peg in its slot, m")
    centring: float = Field(0.1, ge=0.0, le=1.0, description="share of the play left across the fingers")
    max_tilt_deg: float = Field(1.0, ge=0.0, le=3.0, description="tilt about the closing axis after the grasp")
    above_m: float = Field(0.10, gt=0.02, description="pre-grasp height above the peg tip's grasp pose")
    close_s: float = Field(0.4, gt=0.0, description="gripper closing time (the arm holds still)")


class MotionConfig(_Cfg):
    speed_factor: float = Field(0.5, gt=0.0, le=1.0, description="share of the FR3 joint velocity and "
                                                                 "acceleration limits for free moves")
    settle_s: float = Field(0.15, ge=0.0, description="hold before each capture")
    start_above_m: float = Field(0.08, gt=0.01, description="each insertion starts this far above the "
                                                            "estimated hole, along its axis")
    joint_margin_rad: float = Field(0.2, ge=0.0, le=0.5, description="the pick and the hole's start and bottom "
                                    "poses keep every joint this far inside its limits where another IK start "
                                    "allows it (an approach with joint 1 on its limit stalled above the hole), rad")


#: the farthest a part dropped anywhere may lie from the nominal place (x and y): the scan plan,
#: centred there at the derived distance, still frames the work area, and every scan pose, the
#: next-best view's candidates and the holes stay within the FR3's reach
MAX_ANYWHERE_OFFSET_M = 0.15


class CycleJob(_Cfg):
    """One full cycle: scan, localize, pick each peg, insert it, return home. The peg-hole clearance
    is ``workcell.clearance_m`` and the search pattern ``skill.search.pattern``; the friction is
    ``friction`` (or drawn from ``friction_range``; ``workcell.friction`` is refused), the part
    ``scene.workpiece``."""

    seed: int = Field(0, ge=0)
    friction: float | None = Field(None, gt=0.0, le=1.5, description="peg-part friction; None: drawn in "
                                                                     "friction_range from the seed")
    friction_range: tuple[float, float] = (0.1, 0.4)
    min_depth_m: float | None = Field(None, gt=0.0, description="true depth that counts as inserted, m; None: "
                                      "each hole's own (peghole.control.insert_plan)")
    scene: SceneConfig = SceneConfig()
    camera: CameraConfig = CameraConfig()
    # the arc sweeps sideways (base y): swept along x, as `peghole localize` does, its last two of 8
    # poses lie beyond the FR3's reach (0.72-0.78 m from the shoulder); sideways all 8 are reachable
    # and the holes come out as well (12 placements, benchmarks/perception.py: 0.59 vs 0.69 mm mean)
    scan: ScanPlanConfig = Field(default_factory=lambda: ScanPlanConfig(sweep_axis="y"))
    perception: PerceptionConfig = PerceptionConfig()
    hand_eye: HandEyeBelief = HandEyeBelief()
    workcell: WorkcellConfig = Field(default_factory=WorkcellConfig)
    skill: SkillConfig = Field(default_factory=SkillConfig)
    rack: RackConfig = RackConfig()
    motion: MotionConfig = MotionConfig()
    next_best_view: NextBestViewConfig = NextBestViewConfig()
    world: WorldConfig = Field(default_factory=WorldConfig, description="nominal or hard (issue #18): the camera's "
                               "D435 artifacts, the table and part tilted, the arm uncalibrated, the contact "
                               "harder (peghole.cell.cycle_world); the simulated cell only")
    record: bool = Field(True, description="keep per-period traces for the plots")

    @model_validator(mode="after")
    def _one_knob_each(self) -> "CycleJob":
        if self.workcell.friction != WorkcellConfig.model_fields["friction"].default:
            raise ValueError("workcell.friction: a cycle's friction is `friction` (or drawn from friction_range)")
        sc = self.scene
        if sc.distractors and sc.placement != "anywhere":
            raise ValueError(f"scene.distractors: {sc.distractors} other objects need scene.placement: anywhere (the "
                             "prior-free search tells the part from them; the nominal prior crops and does not)")
        if sc.placement == "anywhere" and sc.max_offset_m > MAX_ANYWHERE_OFFSET_M:
            raise ValueError(f"scene.max_offset_m: {sc.max_offset_m} m with placement anywhere is beyond what the FR3 "
                             f"cell scans and reaches (at most {MAX_ANYWHERE_OFFSET_M} m around the nominal place); "
                             "move scene.nominal_xy_m to where the part lies or lower the offset")
        if sc.faces != "own":
            raise ValueError("scene.faces: any_stable is not run by the arm cell yet (the part rests on its own face "
                             "or scene.resting_face); the localize cell searches every face: peghole localize --faces")
        return self
