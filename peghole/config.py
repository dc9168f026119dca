"""Typed configuration: one pydantic model per concern, nested under a root per job.

YAML in (``load_config``), effective config out (``write_config``) next to every result. Field
names carry their unit (``_m``, ``_deg``, ``_s``); values are SI except where the name says deg.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, TypeVar, get_args

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from peghole.errors import ConfigError
from peghole.sensors.artifacts import D435Artifacts
from peghole.sensors.noise import DepthNoise, TofNoise


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    @field_validator("*", mode="before")
    @classmethod
    def _yaml_off(cls, v, info):
        """YAML reads a bare off / on as a boolean: a choice field whose options include "off"
        or "on" takes the word back (``--set scan.close_look=off``)."""
        if isinstance(v, bool):
            options = get_args(cls.model_fields[info.field_name].annotation)
            word = "on" if v else "off"
            if word in options:
                return word
        return v


class CameraConfig(_Cfg):
    """An eye-in-hand D435-like depth camera."""

    width: int = Field(640, ge=16)
    height: int = Field(480, ge=16)
    hfov_deg: float = Field(87.0, gt=10, lt=170)
    light: Literal["normal", "dim", "bright"] = "normal"
    noise: DepthNoise | None = Field(None, description="overrides the light preset when given")
    tof: TofNoise | None = Field(None, description="a time-of-flight camera instead (the real SICK scan's noise, "
                                                  "mixed edge pixels, depth bias); the stereo noise is then unused")

    def depth_noise(self) -> DepthNoise:
        return self.noise if self.noise is not None else DepthNoise.for_light(self.light)

    def noisy(self, depth: np.ndarray, cos_incidence: np.ndarray, focal_px: float,
              rng: np.random.Generator) -> np.ndarray:
        """The depth image this camera returns for the ideal one (0 = no return)."""
        from peghole.sensors.noise import apply_depth_noise, apply_tof_noise

        if self.tof is not None:
            return apply_tof_noise(depth, self.tof, rng)
        return apply_depth_noise(depth, cos_incidence, focal_px, self.depth_noise(), rng)


class PoseError(_Cfg):
    """How wrong a pose that a cell believes is: believed = true · E, one meaning everywhere
    (hand-eye, camera poses, a fixed camera's calibration).

    E moves by ``translation_m`` and turns by ``rotation_deg`` in random directions; ``spread``
    says how large each draw is: ``fixed`` — exactly these sizes; ``gaussian`` — every axis
    N(0, size/√3), so that these are the RMS sizes."""

    translation_m: float = Field(0.0, ge=0, le=0.05)
    rotation_deg: float = Field(0.0, ge=0, le=10.0)
    spread: Literal["fixed", "gaussian"] = "gaussian"

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        """E (4, 4): believed = true @ E."""
        from peghole import spatial

        if self.spread == "fixed":
            d = rng.normal(size=3)
            R = spatial.random_rotation(rng, np.radians(self.rotation_deg))
            return spatial.transform_from(R, d / np.linalg.norm(d) * self.translation_m)
        # the inverse of a Gaussian perturbation: the same distribution, drawn so that the
        # simulated scans keep their stream of draws (true = believed · perturbation)
        return spatial.invert(spatial.perturb(np.eye(4), rng, self.translation_m / np.sqrt(3),
                                              np.radians(self.rotation_deg) / np.sqrt(3)))


class CameraPoseErrors(_Cfg):
    """How wrong the robot's camera poses are in a simulated eye-in-hand scan: one error shared
    by all views (the hand-eye calibration) and one per view (the robot's positioning)."""

    hand_eye: PoseError = PoseError(translation_m=0.001, rotation_deg=0.3)
    per_view: PoseError = PoseError(translation_m=0.0005, rotation_deg=0.15)


class SceneConfig(_Cfg):
    """Where the part lies: a nominal place, and how far a person may drop it from there.
    ``placement``: ``nominal`` — within +-max_offset_m and +-max_yaw_deg of the nominal pose;
    ``anywhere`` — at any yaw, within +-max_offset_m (the localizer then gets no pose prior)."""

    workpiece: str = "panel"
    nominal_xy_m: tuple[float, float] = (0.55, 0.0)
    nominal_yaw_deg: float = 0.0
    table_z_m: float = 0.0
    max_offset_m: float = Field(0.15, ge=0, description="offset from the nominal place, uniform in +-this (x, y)")
    max_yaw_deg: float = Field(20.0, ge=0, le=180, description="yaw about the table normal, uniform in +-this")
    fabrication_m: float = Field(0.0015, ge=0, le=0.01, description="max hole displacement of the real part vs CAD")
    placement: Literal["nominal", "anywhere"] = "nominal"
    distractors: int = Field(0, ge=0, le=8, description="other objects on the table: boxes and cylinders")
    resting_face: str | int | None = Field(None, description="the face the part rests on: top, bottom, +x, -x, ..., or "
                                     "a stable pose index (peghole.cad.resting); None: the part's own "
                                     "(its YAML's resting_face / rest_normal, else the face opposite approach)")
    faces: Literal["own", "any_stable"] = Field(
        "own", description="anywhere: the part rests on its own face, or on any stable face drawn by its "
                           "quasi-static probability (the localizer then tries every stable face)")

    @model_validator(mode="after")
    def _faces_need_anywhere(self):
        if self.faces == "any_stable" and self.placement != "anywhere":
            raise ValueError("faces: any_stable leaves no nominal pose: set placement: anywhere as well")
        return self


class KinematicErrors(_Cfg):
    """The geometry errors of an uncalibrated arm (a switch of ``WorldConfig``; drawn and applied by
    ``robots.kinematic_errors``).

    Sizes: geometric parameter errors (joint zero offsets, link lengths) make up most of an
    uncalibrated arm's absolute positioning error (Judd & Knasinski, IEEE Trans. Robot. Autom.
    6(1), 1990; Mooring, Roth & Driels, "Fundamentals of Manipulator Calibration", 1991); issue #18
    puts an uncalibrated FR3 at about 0.5-1 mm at the flange. The per-parameter sizes below are
    our estimate, chosen so that the flange error over random configurations is in that band:
    ``flange_errors`` over 20 drawn arms x 100 random configurations within the joint limits gives
    an RMS of 0.75 mm (single arms 0.48-1.17 mm; joint offsets alone 0.49 mm, link errors alone
    0.53 mm) and 0.08 deg RMS of flange rotation (tests/test_kinematic_errors.py asserts 0.5-1.0 mm)."""

    enabled: bool | None = Field(None, description="None: the world's default; the simulated arm's joints and "
                                 "links off the nominal model the controller uses")
    joint_offset_deg: float = Field(0.03, ge=0, le=1.0, description="std of each joint's zero offset (deg): "
                                    "0.52 mrad, a 0.26 mm error at 0.5 m (estimate, sized to the flange band)")
    link_offset_m: float = Field(0.00012, ge=0, le=0.002, description="std of each axis of each link offset "
                                 "error (m): lengths and lateral offsets of the 7 links (estimate, sized to the "
                                 "flange band)")

    def on(self, default: bool) -> bool:
        return default if self.enabled is None else bool(self.enabled)


class ContactWorld(_Cfg):
    """The hard world's contact in the arm cycle (issue #18), each a switch (None: the world's
    default). The hole modules have no chamfer in either world (``sim.modules``: the bore is a
    sharp-edged ring of boxes), so a hole chamfer has no switch; burrs, rough walls and a peg
    slipping in the grasp are not modelled (they need new contact geometry and a grasp joint)."""

    sharp_peg: bool | None = Field(None, description="None: the world's default; the peg's tip edge only "
                                   "broken (peg_chamfer_m) instead of the nominal 0.5 mm x 45 deg chamfer "
                                   "(workcell.chamfer_m) that lets it self-centre on the rim")
    peg_chamfer_m: float = Field(0.0001, gt=0, le=0.0005, description="the broken edge of a turned pin that was "
                                 "not chamfered, 0.1 mm (estimate; the frustum mesh needs a positive size)")
    friction: bool | None = Field(None, description="None: the world's default; the peg-part friction drawn in "
                                  "friction_range instead of the cycle's own (0.1-0.4)")
    friction_range: tuple[float, float] = Field((0.1, 0.6), description="steel on steel or aluminium, lubricated "
                                                "(~0.1) to dry and clean (~0.6): the range of handbook friction "
                                                "tables, issue #18's 0.1-0.6")
    tight_clearance: bool | None = Field(None, description="None: the world's default; the diametral peg-hole "
                                         "clearance clearance_m instead of workcell.clearance_m (0.5 mm)")
    clearance_m: float = Field(0.0001, gt=0, lt=0.001, description="0.1 mm diametral (issue #18; a close sliding "
                                "fit, still ~3x an ISO 286 H7/g6 fit's largest clearance on 10 mm, 29 um)")

    @model_validator(mode="after")
    def _range(self):
        lo, hi = self.friction_range
        if not 0.0 < lo <= hi <= 1.5:
            raise ValueError(f"friction_range {self.friction_range}: give 0 < low <= high <= 1.5")
        return self


class WorldConfig(_Cfg):
    """How hard the simulated world is (issue #18). ``profile``: ``nominal`` — today's world (the
    D435-like noise of ``CameraConfig`` alone, a level table); ``hard`` — every effect below on.
    Each switch left at None follows the profile; set it (true/false) to override, e.g.
    ``--set world.camera.ir_shadow=false`` or ``world.table_tilt=true`` on a nominal world.
    Magnitudes and their sources: ``sensors.artifacts.D435Artifacts`` (camera), below (scene),
    ``KinematicErrors`` (the arm's geometry) and ``ContactWorld`` (the
    contact). The arm and contact effects act in the arm cycle (``peghole run``); the localize
    cell has no arm and no contact and uses the camera and scene ones."""

    profile: Literal["nominal", "hard"] = "nominal"
    camera: D435Artifacts = D435Artifacts()
    robot: KinematicErrors = Field(default_factory=KinematicErrors, description="the simulated arm's uncalibrated "
                                   "geometry (the controller's model stays nominal)")
    contact: ContactWorld = Field(default_factory=ContactWorld)
    table_tilt: bool | None = Field(None, description="None: the profile's default; the table plane tilted about a "
                                    "random horizontal axis through the nominal place")
    table_tilt_max_deg: float = Field(1.0, ge=0, le=10, description="tilt uniform in [0, this]: a workshop table "
                                      "levelled by eye (estimate)")
    part_tilt: bool | None = Field(None, description="None: the profile's default; the part on an uneven support "
                                   "(a chip or burr under one edge), tilted about its footprint centre")
    part_tilt_max_deg: float = Field(0.5, ge=0, le=10, description="tilt uniform in [0, this] (estimate)")

    def hard(self) -> bool:
        return self.profile == "hard"

    def camera_artifacts(self) -> D435Artifacts:
        """The camera artifacts in effect: switches left at None follow the profile."""
        return self.camera.resolved(self.hard())

    def table_tilt_deg(self) -> float:
        """Largest table tilt in effect (0 when off)."""
        on = self.hard() if self.table_tilt is None else self.table_tilt
        return self.table_tilt_max_deg if on else 0.0

    def part_tilt_deg(self) -> float:
        """Largest part tilt in effect (0 when off)."""
        on = self.hard() if self.part_tilt is None else self.part_tilt
        return self.part_tilt_max_deg if on else 0.0

    def _on(self, switch: bool | None) -> bool:
        return self.hard() if switch is None else bool(switch)

    def kinematic_errors(self) -> KinematicErrors | None:
        """The arm's geometry errors in effect (None when off)."""
        return self.robot if self.robot.on(self.hard()) else None

    def peg_chamfer_m(self, nominal: float) -> float:
        """The peg's tip chamfer in effect (``nominal`` when sharp_peg is off)."""
        return self.contact.peg_chamfer_m if self._on(self.contact.sharp_peg) else nominal

    def friction_range(self, nominal: tuple[float, float]) -> tuple[float, float]:
        """The range the peg-part friction is drawn in (``nominal`` when the switch is off)."""
        return tuple(self.contact.friction_range) if self._on(self.contact.friction) else tuple(nominal)

    def clearance_m(self, nominal: float) -> float:
        """The diametral peg-hole clearance in effect (``nominal`` when tight_clearance is off)."""
        return self.contact.clearance_m if self._on(self.contact.tight_clearance) else nominal

    def effects(self) -> dict[str, bool]:
        """Every switch of the world as it resolves (the report's list of what was on)."""
        from peghole.sensors.artifacts import SWITCHES

        art = self.camera_artifacts()
        return ({f"camera.{k}": bool(getattr(art, k)) for k in SWITCHES}
                | {"table_tilt": self.table_tilt_deg() > 0, "part_tilt": self.part_tilt_deg() > 0,
                   "robot.enabled": self.kinematic_errors() is not None,
                   "contact.sharp_peg": self._on(self.contact.sharp_peg),
                   "contact.friction": self._on(self.contact.friction),
                   "contact.tight_clearance": self._on(self.contact.tight_clearance)})


#: every switch of WorldConfig by its --set path (the ablation's rows: each one alone on)
WORLD_SWITCHES = ("camera.flying_pixels", "camera.ir_shadow", "camera.depth_bias", "camera.temporal_noise",
                  "camera.dropouts", "table_tilt", "part_tilt", "robot.enabled", "contact.sharp_peg",
                  "contact.friction", "contact.tight_clearance")


class ScanPlanConfig(_Cfg):
    """n camera poses on an arc above the nominal part (seed 000 sec. 5.2: linear interpolation
    between a first and a last pose), all looking at the part's nominal centre."""

    n_views: int = Field(8, ge=2, le=64)
    distance_m: float = Field(0.50, gt=0.1, description="camera to nominal part centre")
    arc_deg: float = Field(60.0, ge=0, lt=170, description="total sweep of the arc")
    elevation_deg: float = Field(75.0, gt=10, le=90, description="elevation of the arc's middle")
    sweep_axis: Literal["x", "y"] = "x"
    frames_per_view: int = Field(1, ge=1, le=16, description="depth frames averaged per view (the RealSense's "
                                 "temporal filter, hardware.realsense frames_per_capture): uncorrelated depth noise "
                                 "drops by the square root; derived from a thin part (perception.part_settings)")
    # the close look (peghole.perception.close_look, issue #16; the localize cell): a part dropped
    # anywhere is found on a scan that covers the whole placement range; its holes are measured on a
    # second, closer one centred on the found pose
    close_look: Literal["auto", "off"] = Field(
        "auto", description="auto: a part found (not ambiguous) is scanned again, centred on the found pose, from "
                            "the distance at which its smallest hole's radius spans close_look_radius_px pixels (the "
                            "part in view, not nearer than close_look_min_distance_m), when that is at least "
                            "close_look_ratio nearer than the first scan; off: one scan")
    close_look_radius_px: float = Field(5.0, gt=0, description="pixels across the smallest hole's radius up close")
    close_look_min_distance_m: float = Field(0.25, gt=0, description="the camera's nearest useful range (D435 at "
                                             "640 x 480: about 0.17 m min-Z; margin for the arm)")
    close_look_ratio: float = Field(1.2, gt=1.0, description="the first scan's distance over the close look's "
                                    "from which a close look is taken")
    close_look_max_move_m: float = Field(0.003, gt=0, description="a close look's pose this far from the first "
                                         "scan's is not taken (the first is kept, with a note): the close views "
                                         "may pin a part less along some direction than the wide scan (the panel "
                                         "standing on its edge, its ends seen badly up close, slid 4-5 mm; over 30 "
                                         "panel placements the kept close looks moved 0.07-1.58 mm)")
    close_look_max_turn_deg: float = Field(5.0, gt=0, description="...nor one turned this far from it, deg")


class PreprocessConfig(_Cfg):
    crop_margin_m: float = Field(0.03, ge=0, description="added to the part radius + max offset")
    table_threshold_m: float = Field(0.004, gt=0, description="points this close above the table are removed")
    table_noise_per_m2: float = Field(0.015, ge=0, description="plus this times range^2: stereo noise grows with z^2")
    level_on_table: bool = Field(True, description="correct each view's tilt and height so the table it sees lies on z = table_z")
    level_band_m: float = Field(0.02, gt=0, description="points this close to the believed table plane are table candidates")
    table_plane: Literal["known", "fitted", "view0"] = Field(
        "known", description="known: the table is the plane z = table_z (the views are levelled onto it); fitted: "
                             "one plane (tilt and height) fitted to every view's table points, the views levelled "
                             "onto it and the table removed by it (a table not level, issue #18); view0: only the "
                             "table height, the dominant plane of view 0 by RANSAC, no leveling (what a cell with "
                             "no table height given gets)")
    table_search_m: float = Field(0.025, gt=0, description="fitted: table points are sought this close to z = table_z")
    max_table_tilt_deg: float = Field(5.0, gt=0, le=30, description="fitted: a steeper fitted table is an error")
    level_min_points: int = Field(3000, ge=100)
    level_tukey_m: float = Field(0.006, gt=0, description="robust scale of the table-plane fit")
    shadow_angle_deg: float = Field(
        0.0, ge=0, lt=90, description="mixed (flying) pixels out of every view's depth image first: a pixel whose "
                                      "segment to an image neighbour lies within this angle of its viewing ray and "
                                      "reaches more than shadow_jump_m along it (perception.depth_filter; 0 = off)")
    shadow_jump_m: float = Field(0.003, gt=0, description="the shortest streak along a ray the filter takes for "
                                                          "mixed pixels (a noisy surface's neighbours differ less)")
    shadow_keep_neighbours: int = Field(0, ge=0, le=4, description="a pixel with at least this many image neighbours "
                                        "on its own surface is kept (real edges keep their rims; 0 = none kept)")
    voxel_m: float = Field(0.004, gt=0)
    sor_neighbors: int = Field(10, ge=2)
    sor_std_ratio: float = Field(2.0, gt=0)
    min_points: int = Field(200, ge=10, description="fewer points in a view after preprocessing is an error")


class ReconstructConfig(_Cfg):
    voxel_m: float = Field(0.006, gt=0, description="the views are registered at this resolution")
    normal_radius_m: float = Field(0.015, gt=0)
    normal_max_nn: int = Field(16, ge=3)
    icp_max_corr_m: tuple[float, ...] = Field((0.010, 0.004), description="coarse-to-fine ICP passes")
    icp_iterations: int = Field(20, ge=1)
    icp_method: Literal["point_to_plane", "generalized"] = Field(
        "point_to_plane", description="pairwise ICP: point-to-plane (seed eq. 3-5) or generalized ICP (plane-to-plane, "
                                      "for noisy depth)")
    loop_closure_gap: int = Field(2, ge=1, description="also register views i and i+k for k up to this")
    min_overlap: float = Field(0.3, ge=0, le=1, description="fitness below this drops a loop-closure edge")
    loop_closure_init: Literal["robot", "odometry"] = Field(
        "robot", description="loop closures start from the robot's poses (every ICP pass), or from the chained "
                             "odometry ICP (without the coarsest pass: faster on long sequences)")
    edge_prune_threshold: float = 0.25
    anchor: Literal["robot_prior", "fit", "view0"] = Field(
        "robot_prior", description="how the pose graph is tied to the robot's camera poses")
    robot_sigma_m: float = Field(0.0005, gt=0, description="camera-pose accuracy of the robot, per view")
    robot_sigma_deg: float = Field(0.15, gt=0)
    edge_weight: Literal["measured", "constant"] = Field(
        "constant", description="pose-graph edge information: each pair's ICP information over its measured "
                                "residual (measured), or over one icp_noise_m for every pair (constant)")
    icp_noise_m: float = Field(0.1, gt=0, description="constant: effective noise per ICP correspondence: 0.1 m over ~10k correspondences gives an edge ~1 mm, the relative error ICP shows on the smooth panel")
    icp_rmse_floor_m: float = Field(0.0005, gt=0, description="measured: a pair's residual is taken as at least this")
    icp_correlation: float = Field(1.0, gt=0, description="measured: correspondences per independent error "
                                                          "(neighbouring correspondences share their error)")
    workers: int = Field(0, ge=0, description="threads for the pairwise ICP (0 = one per core)")
    icp_max_points: int = Field(50_000, ge=100, description="voxel budget: a view is registered on a voxel grid "
                                                            "coarse enough to hold at most this many points")
    corr_per_voxel: float = Field(3.0, gt=0, description="a pass with correspondence distance d runs on a voxel "
                                                         "of at least d / this (a coarse pass on a coarse cloud)")
    max_depth_m: float | None = Field(None, gt=0, description="register only points nearer than this (camera z): "
                                                              "far stereo points are noisy")
    max_depth_quantile: float | None = Field(
        None, gt=0, le=1, description="register only each view's nearest fraction of points (camera z; depth noise "
                                      "grows as z^2, so the far ones make ICP slide): 0.5 = the nearer half")
    merge_voxel_m: float = Field(0.004, gt=0)
    max_merged_points: int = Field(2_000_000, ge=1000, description="the merge voxel is coarsened until the merged "
                                                                   "cloud holds at most this many (a warning)")
    consistency_sigmas: float = Field(
        0.0, ge=0, description="an alignment that moves a pair of views, or a view, by more than this many times "
                               "the stated pose accuracy (robot_sigma_m / _deg) is redone on each view's nearer "
                               "near_fraction and the more consistent kept, with a warning (0 = never)")
    near_fraction: float = Field(0.5, gt=0, lt=1, description="the share of each view's depth the redo keeps")


class HoleMeasureConfig(_Cfg):
    enabled: bool = True
    annulus_m: float = Field(0.008, gt=0, description="width of the surface ring around the rim that is used")
    plane_band_m: float = Field(0.0015, gt=0, description="points farther from the local plane are not surface")
    min_cos_view: float = Field(0.55, ge=0, le=1, description="views that see the hole face more obliquely are skipped")
    min_views: int = Field(2, ge=1)
    min_coverage: float = Field(0.6, ge=0, le=1, description="share of the rim's angle bins that must be seen")
    min_radius_px: float = Field(2.0, gt=0, description="a view resolving the hole's radius in fewer pixels is not used")
    max_residual_px: float = Field(100.0, gt=0, description="nor one whose rim misfit exceeds this many pixel "
                                   "footprints (perception.part_settings sets 0.3 for close scans of small parts)")
    rim_floor_px: float = Field(0.0, ge=0, description="the rim's shared error floor is at least this many pixel "
                                "footprints (a coarse view's rim weighs less against the CAD transfer)")
    max_shift_m: float = Field(0.004, gt=0, description="a rim further from the transferred hole is rejected")
    max_yaw_deg: float = Field(6.0, gt=0, le=45, description="a square/rect rim is searched within this turn of the "
                               "transferred hole's yaw (the registration's yaw error), deg")
    max_residual_m: float = Field(0.0008, gt=0, description="RMS of evidence on the wrong side of the fitted rim")
    bins: int = Field(36, ge=8)
    rim_floor_sigma_m: float = Field(0.0003, gt=0, description="error the views' rim fits share (camera poses)")
    view_bias: Literal["fitted", "off"] = Field("fitted", description="each view's rim leans towards its camera by "
                                                "β footprints x sin(incidence): β fitted over the scan's holes and "
                                                "views and taken out (perception.holes.view_bias), or not")
    view_bias_max: float = Field(4.0, ge=0, description="β at most this (pixel footprints)")
    view_bias_prior: float = Field(1.0, ge=0, description="β's prior mean (footprints): the rim fit's own lean on "
                                   "simulated D435 scans without sensor artefacts (1.02 +- 0.30)")
    view_bias_prior_sd: float = Field(0.5, gt=0, description="β's prior standard deviation (footprints)")
    cad_prior_sigma_m: float = Field(0.0012, gt=0, description="hole position scatter of the CAD transfer: fabrication + registration")
    # the stated uncertainty of each hole (peghole.perception.uncertainty, issue #18): what the search scales with
    cad_prior_yaw_sigma_deg: float = Field(2.0, gt=0, le=45, description="a square/rect hole's yaw scatter of the "
                                           "CAD transfer, deg (estimate: zoo:block:105's transfer came out 3° and "
                                           "-4° off, the rim left 0.5°)")
    rim_yaw_floor_deg: float = Field(0.5, gt=0, description="the yaw error a rim's views share, deg (estimate: per-"
                                     "view yaws scatter ±1.2°)")
    pose_sigma_m: float = Field(0.001, ge=0, description="the camera poses' stated error shared by every view (the "
                                "hand-eye calibration's): translation, m (the cells set it from their hand-eye; "
                                "default: the simulated scans' 1 mm)")
    pose_sigma_deg: float = Field(0.3, ge=0, description="…and rotation, deg: at the camera's distance d from the "
                                  "hole it moves the hole by d · angle (default: the simulated scans' 0.3°)")


class LocalizeConfig(_Cfg):
    global_method: Literal["auto", "ransac", "prior"] = Field(
        "auto", description="RANSAC on FPFH, nominal-pose hypotheses, or both (best verified wins)")
    global_voxel_m: float = Field(0.010, gt=0)
    yaw_step_deg: float = Field(10.0, gt=0, description="grid of the nominal-pose hypotheses")
    fpfh_radius_factor: float = Field(5.0, gt=0)
    ransac_iterations: int = Field(200000, ge=100)
    ransac_confidence: float = Field(0.9999, gt=0, lt=1)
    retries: int = Field(2, ge=1, description="RANSAC runs with different seeds")
    finalists: int = Field(3, ge=1, description="distinct coarse results refined at full resolution")
    slide_m: float = Field(0.02, ge=0, description="basin-hopping step around the best registration")
    finalist_voxel_m: float = Field(0.006, ge=0, description="scene resolution of finalists and hops (0 = full)")
    finalist_model_voxel_m: float = Field(0.003, ge=0, description="the model's resolution for finalists and hops "
                                          "(0 = the model cloud itself; its KD-tree is built at every ICP pass); the "
                                          "winner's last ICP uses the full model")
    skip_ransac_fitness: float = Field(0.9, ge=0, le=1, description="auto: a hypothesis this good makes RANSAC unnecessary")
    min_fitness: float = Field(0.7, ge=0, le=1, description="share of the scene within verify_distance of the model to accept")
    verify_distance_m: float = Field(0.004, gt=0)
    max_rmse_m: float = Field(0.0025, gt=0)
    verify_noise_factor: float = Field(3.5, gt=0, description="verify distance >= this x the scan's surface noise")
    rmse_noise_factor: float = Field(2.0, gt=0, description="max rmse >= this x the scan's surface noise")
    icp_max_corr_m: tuple[float, ...] = (0.010, 0.004, 0.002)
    icp_iterations: int = Field(25, ge=1)
    model_spacing_m: float = Field(0.002, gt=0, description="spacing of the CAD's visible-side cloud")
    max_offset_m: float = Field(0.15, ge=0, description="plausible distance from the nominal pose")
    max_tilt_deg: float = Field(20.0, ge=0)
    pose_margin_m: float = 0.05
    pose_margin_deg: float = 10.0
    holes: HoleMeasureConfig = HoleMeasureConfig()
    # Without a pose prior (issue #16): the part anywhere in the work area, at any yaw, on its
    # nominal face or any stable one (rest_faces); the table height fitted from the scan.
    placement_prior: Literal["nominal", "none"] = Field(
        "nominal", description="nominal: the part lies near the nominal pose (the hypotheses and bounds above); "
                               "none: anywhere within anywhere_half_size_m of it, at any yaw")
    anywhere_half_size_m: float = Field(0.25, gt=0, description="none: half-size of the work area searched (m)")
    anywhere_yaw_step_deg: float = Field(15.0, gt=0, description="none: yaw grid of the resting hypotheses over 360 deg")
    anywhere_finalists: int = Field(6, ge=2, description="none: distinct coarse results refined and verified")
    max_rest_tilt_deg: float = Field(10.0, ge=0, description="none: most tilt off a resting face")
    rest_faces: Literal["auto", "nominal", "any_stable"] = Field(
        "auto", description="none: the part rests on its nominal face (the nominal pose's), or on any of its "
                            "stable faces (peghole.cad.resting), each tried; auto: any_stable where the scene "
                            "says scene.faces: any_stable (the localize cell), else nominal")
    max_free_space: float = Field(0.05, ge=0, le=1, description="none: most scan points the model may hide "
                                  "(seen through where it has material)")
    min_coverage: float = Field(0.5, ge=0, le=1, description="none: least share of the model's visible side "
                                "with scan points on it (a smaller part's scan lies on a larger model's surface)")
    coverage_max_incidence_deg: float = Field(
        75.0, gt=0, le=90, description="none: a model point counts towards the coverage when some camera sees it "
        "within this angle of its normal and unoccluded by the part (estimate: a D435 returns little past ~75 deg)")
    hop_yaws_deg: tuple[float, ...] = Field(
        (-6.0, 6.0), description="none: turns about the table normal tried around the best pose (the fine ICP "
        "converged from within +-6 deg of the truth and not from 10 deg on zoo:bracket:0 seed 1004: measured)")
    decide_on_scan: bool = Field(True, description="none: an ambiguous pose is judged on the scan's own depth "
                                 "images (the table seen through a hole one hypothesis closes) before the cycle asks "
                                 "for a next-best view (perception.pipeline.decide_on_scan)")
    verdict_min_pixels: int = Field(30, ge=1, description="none: decide_on_scan needs this many telling pixels "
                                    "(the next-best view's own rule, cycle next_best_view.min_pixels)")
    verdict_min_lead: float = Field(0.25, gt=0, le=1, description="none: ... and the winner's agreement this far "
                                    "above every other's (next_best_view.min_lead)")
    verdict_k_sigma: float = Field(3.0, gt=0, description="none: a pixel tells two poses apart when their depths "
                                   "differ by this many depth sigmas (D435 model)...")
    verdict_floor_m: float = Field(0.003, gt=0, description="none: ... and by at least this (pose and camera error)")
    symmetry_spacing_m: float = Field(0.002, gt=0, description="none: the surface sampling at which the part's "
                                      "near-symmetries are found (their counterparts of the best pose are verified "
                                      "too: zoo:bracket:0 seed 1003 was accepted with base and wall swapped)")
    max_overflow: float = Field(0.25, ge=0, le=1, description="none: most share of the scan objects (clusters) "
                                "the pose touches that may lie off the model (estimate; zoo:insert:0 laid on box "
                                "distractors 233-246 mm off was accepted without it)")
    overflow_cluster_m: float = Field(0.008, gt=0, description="none: the scan's objects are its connected "
                                      "components at this distance (2 x the 4 mm preprocessing voxel; distractors "
                                      "stand >= 3 cm clear in the simulation)")
    min_margin: float = Field(0.05, ge=0, description="none: score margin to the best distinct pose below which "
                              "the result is ambiguous (score = share of the scan explained + coverage - free space)")
    distinct_hole_m: float = Field(0.005, gt=0, description="none: poses that move a hole (or, without holes, a "
                                   "bounding-box corner) farther than this are distinct")


class PerceptionConfig(_Cfg):
    preprocess: PreprocessConfig = PreprocessConfig()
    reconstruct: ReconstructConfig = ReconstructConfig()
    localize: LocalizeConfig = LocalizeConfig()


class NextBestViewConfig(_Cfg):
    """One more view where the prior-free localization leaves the pose ambiguous (issue #16;
    peghole.perception.next_best_view): candidates on rings around the hypotheses' centre, the
    one where they disagree most taken (in the cycle the arm's reachable ones, in `peghole
    localize` a free camera), the hypotheses judged on it."""

    enabled: bool = True
    min_margin: float = Field(0.05, ge=0, description="taken when the localization's score margin to the best "
                                                     "distinct pose is below this (or its own min_margin)")
    distance_m: float | None = Field(None, gt=0.15, le=0.8, description="camera to the part centre; None: the "
                                     "part's size across the field of view, 0.25 m to the scan's distance")
    elevations_deg: tuple[float, ...] = Field((35.0, 55.0, 75.0), min_length=1)
    n_azimuth: int = Field(12, ge=3, le=72, description="candidate directions per elevation")
    max_hypotheses: int = Field(4, ge=2, description="the winner and its best competitors compared")
    k_sigma: float = Field(3.0, gt=0, description="depths differ beyond this many depth-noise sigmas")
    floor_m: float = Field(0.004, ge=0, description="and beyond this (camera pose and pose errors)")
    min_pixels: int = Field(30, ge=1, description="least telling pixels to decide on")
    min_lead: float = Field(0.25, gt=0, le=1, description="the winner's agreement over the runner-up's")


class LocalizeJob(_Cfg):
    """``peghole localize``: a simulated scan of a randomly placed part, localized."""

    seed: int = Field(0, ge=0)
    scene: SceneConfig = SceneConfig()
    camera: CameraConfig = CameraConfig()
    camera_pose: CameraPoseErrors = CameraPoseErrors()
    world: WorldConfig = WorldConfig()
    scan: ScanPlanConfig = ScanPlanConfig()
    perception: PerceptionConfig = PerceptionConfig()
    next_best_view: NextBestViewConfig = NextBestViewConfig()


M = TypeVar("M", bound=BaseModel)


def read_yaml(path: str | Path, error: type[Exception], what: str, hint: str = ""):
    """The parsed YAML (or JSON) document at ``path``; ``error`` (naming ``what`` and the path,
    plus ``hint``) when the file is missing or not YAML."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {path} not found{hint}")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise error(f"{what} {path} is not valid YAML: {e}") from None


def parse_set(item: str) -> tuple[str, object]:
    """``FIELD=VALUE`` of a ``--set`` option -> (dotted field path, value parsed as YAML: numbers,
    booleans, lists and null as such, anything else a string)."""
    import yaml

    if "=" not in item:
        raise ConfigError(f"--set {item!r}: give FIELD=VALUE, e.g. --set skill.search.pattern=lissajous")
    path, value = item.split("=", 1)
    try:
        return path.strip(), yaml.safe_load(value)
    except yaml.YAMLError:
        raise ConfigError(f"--set {item!r}: {value!r} is not a value (a number, true/false, [a, b] or text)") from None


def validation_message(e: ValidationError) -> str:
    """A pydantic error as one line per wrong field: ``field.path: what (got value)``."""
    out = []
    for err in e.errors():
        where = ".".join(str(x) for x in err["loc"]) or "(top level)"
        got = err.get("input")
        got = "" if isinstance(got, dict) else f" (got {got!r})"
        out.append(f"{where}: {err['msg']}{got}")
    return "; ".join(out)


def load_config(path: str | Path, model: type[M]) -> M:
    """Read a YAML file into ``model``; unknown keys and bad values are errors naming the field."""
    path = Path(path)
    data = read_yaml(path, ConfigError, "config file") or {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a mapping of fields, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(f"config file {path}: {validation_message(e)}") from None


def write_config(cfg: BaseModel, path: str | Path) -> Path:
    """Write the effective config as YAML."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
    return path
