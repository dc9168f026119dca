"""The gantry cell's configuration: its true cameras and everything one trial depends on."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.perception.template import MatchConfig
from peghole.robots.gantry import GantryKinematicsConfig, SequenceConfig
from peghole.sensors.camera import Intrinsics
from peghole.sensors.shaded import Camera, ShadingConfig
from peghole.sim.gantry import GantrySceneConfig


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CellCameraConfig(_Cfg):
    """A true camera of the cell (what calibration has to find)."""

    width: int = 640
    height: int = 480
    f_px: float = 1160.0
    principal_offset_px: tuple[float, float] = Field((2.8, -1.9), description="principal point minus the image centre")
    dist: tuple[float, float, float, float, float] = (-0.12, 0.08, 0.0, 0.0, -0.02)
    eye_m: tuple[float, float, float] = (0.20, 0.16, 0.60)
    look_at_m: tuple[float, float, float] = (0.2005, 0.1604, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)

    def camera(self) -> Camera:
        K = Intrinsics(self.width, self.height, self.f_px, self.f_px, 0.5 * self.width - 0.5 + self.principal_offset_px[0],
                       0.5 * self.height - 0.5 + self.principal_offset_px[1])
        return Camera(K, np.array(self.dist), spatial.look_at(self.eye_m, self.look_at_m, self.up))


def _side_default() -> CellCameraConfig:
    return CellCameraConfig(f_px=560.0, principal_offset_px=(-1.5, 2.2), dist=(-0.08, 0.03, 0.0, 0.0, 0.0),
                            eye_m=(0.20, -0.22, 0.030), look_at_m=(0.20, 0.16, 0.029), up=(0.0, 0.0, 1.0))


class GantryCellConfig(_Cfg):
    """Everything one gantry trial depends on."""

    seed: int = 0
    scene: GantrySceneConfig = GantrySceneConfig()
    kinematics: GantryKinematicsConfig = GantryKinematicsConfig()
    sequence: SequenceConfig = SequenceConfig()
    shading: ShadingConfig = ShadingConfig()
    match: MatchConfig = MatchConfig()
    top: CellCameraConfig = CellCameraConfig()
    side: CellCameraConfig = Field(default_factory=_side_default)
    calib_views: int = Field(12, ge=5)
    calib_seed: int = 12345
    template_half_px: int = Field(34, ge=8)
    template_views: int = Field(9, ge=1, description="renders fused into each template (sub-pixel jitter)")
    template_turn_views: int = Field(3, ge=0, description="renders turned by half a period that put the template's "
                                     "centre on the object's centre of rotation (0: off)")
    use_side_height: bool = True
    renderer: Literal["raycast", "mujoco"] = Field("raycast", description="the cameras' images: ray cast and shaded "
                                                   "(every machine, CI) or MuJoCo's OpenGL renderer (needs EGL)")
    refine: Literal["render", "none"] = Field("render", description="render: matches corrected against a view of "
                                              "the object rendered at its pose (cell/gantry_refine.py); none: NCC only")
    refine_supersample: int = Field(4, ge=1, le=8, description="samples per pixel side at the rendered view's edges")
    refine_passes: int = Field(2, ge=1, description="renders per object at most (again after a large correction)")
    refine_again_px: float = Field(0.6, ge=0, description="a first correction larger than this renders again")
    refine_again_deg: float = Field(0.6, ge=0, description="(the second pass turned a keyed peg by up to 0.27° "
                                    "after first turns of 0.9-1.6°; 0.11° after 0.45°)")
    refine_objects: tuple[str, ...] = Field(("peg_round", "peg_hex", "hole_hex", "peg_keyed", "hole_keyed"),
                                            description="objects refined (~5 ms each; a round part in translation "
                                            "only): a square part's NCC pose is already within 0.22° and 0.27 px, "
                                            "a round hole's within 0.2 px; a round peg's lit wall pulled it 0.3 px")
    missing: tuple[str, ...] = Field((), description="object names left out of the scene (tests: 'not found')")
