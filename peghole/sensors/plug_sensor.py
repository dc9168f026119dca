"""Which real sensor's noise the plug cell's fixed camera has (issue #22): a pure function of the
ideal image and a generator.

The cell's camera keeps its pixel grid (``StructuredLightConfig``: 1280 x 1024, 32 deg, f = 2232
px: the segmenter's input and the mask need it), and the depth each pixel returns carries one
of these noise profiles:

* ``structured_light``: the cell's own structured-light model (``render_depth``, sigma_z 0.04 mm
  at 0.45 m), bit for bit as before;
* ``d435``: Intel's D435 (``sensors.noise.DepthNoise``: sigma_d 0.08 px, B = 50 mm, 1/32 px
  disparity steps, grazing and edge dropouts) at its own focal length, 1280 x 720 at 87 deg
  HFOV: f = 640 / tan(43.5 deg) = 675 px (D400 datasheet), i.e. sigma_z = z^2 sigma_d / (f B)
  = 0.48 mm at 0.45 m. On the finer grid every disparity figure in pixels is scaled by the
  pitch ratio f_cell / f_D435 = 3.3, so the depth error in metres is the D435's;
  ``world='hard'`` adds ``sensors.artifacts.D435Artifacts`` (flying pixels, IR shadow, bias,
  temporal noise, clustered dropouts; their pixel sizes scaled the same way);
* ``tof``: the SICK time-of-flight figures of ``sensors.noise.TofNoise`` (range noise 3.1 mm/m,
  4 mm bias correlated over 4 cm, mixed edge pixels, 3.7 % dropouts), the bias's correlation
  length taken from the SICK's ~5 mm pixels at 0.7 m (f ~ 140 px) to this grid.

The pose sees the returns on a grid of ``pose_stride`` pixels (None: 1 for structured light, 3
for the others: a D435 at 675 px has a 3.3x coarser pitch, so about as many returns on B as a
D435 would give; the ToF's own 176 x 144 grid would leave ~80 points on B, too few to register,
so it is measured at the D435's density too). The segmenter always sees its 8 x 8 block centres.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole.sensors.artifacts import D435Artifacts, apply_artifacts
from peghole.sensors.noise import DepthNoise, TofNoise, apply_depth_noise, apply_tof_noise

NOISES = ("structured_light", "d435", "tof")


class PlugSensorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    noise: Literal["structured_light", "d435", "tof"] = Field("structured_light", description="the depth noise "
                                                              "profile (module docstring)")
    world: Literal["nominal", "hard"] = Field("nominal", description="hard: the D435 artifacts on top of the d435 "
                                              "noise (issue #18); refused with another noise")
    d435: DepthNoise = Field(default_factory=DepthNoise, description="the D435's noise in its own pixels")
    d435_focal_px: float = Field(675.0, gt=0, description="D435 depth imager at 1280 x 720, 87 deg HFOV "
                                 "(D400 datasheet): 640 / tan(43.5 deg)")
    artifacts: D435Artifacts = Field(default_factory=D435Artifacts, description="world='hard': switches left at "
                                     "None follow the world")
    tof: TofNoise = Field(default_factory=TofNoise)
    tof_focal_px: float = Field(140.0, gt=0, description="the SICK scan's pixels: ~5 mm at 0.7 m (TofNoise)")
    pose_stride: int | None = Field(None, ge=1, le=8, description="pose from every n-th pixel in u and v; None: "
                                    "1 structured light, 3 d435 / tof (the D435's pitch)")

    def model_post_init(self, _ctx) -> None:
        if self.world == "hard" and self.noise != "d435":
            from peghole.errors import ConfigError

            raise ConfigError(f"world 'hard' adds the D435's artifacts: it needs noise 'd435', not {self.noise!r}")

    def stride(self) -> int:
        return self.pose_stride if self.pose_stride is not None else (1 if self.noise == "structured_light" else 3)


def scaled_d435(cfg: PlugSensorConfig, focal_px: float) -> tuple[DepthNoise, D435Artifacts]:
    """The D435 noise and (world-resolved) artifacts in the pixels of a camera of ``focal_px``:
    every disparity (px) and pixel-size figure times focal_px / d435_focal_px."""
    r = focal_px / cfg.d435_focal_px
    n = cfg.d435.model_copy(update={"sigma_disparity_px": cfg.d435.sigma_disparity_px * r,
                                    "disparity_step_px": cfg.d435.disparity_step_px * r})
    a = cfg.artifacts.resolved(cfg.world == "hard")
    a = a.model_copy(update={"flying_band_px": int(min(8, max(1, round(a.flying_band_px * r)))),
                             "temporal_sigma_px": a.temporal_sigma_px * r, "temporal_corr_px": a.temporal_corr_px * r,
                             "frame_offset_px": a.frame_offset_px * r, "blob_px": a.blob_px * r})
    return n, a


def noisy_depth(depth: np.ndarray, cos_incidence: np.ndarray, focal_px: float, cfg: PlugSensorConfig,
                rng: np.random.Generator) -> np.ndarray:
    """The d435 / tof return (H, W, m, 0 = none) of the ideal z-depth ``depth`` seen on a grid of
    ``focal_px`` (the structured-light profile is ``structured_light.render_depth``'s own)."""
    if cfg.noise == "tof":
        t = cfg.tof.model_copy(update={"bias_corr_px": cfg.tof.bias_corr_px * focal_px / cfg.tof_focal_px})
        return apply_tof_noise(depth, t, rng)
    if cfg.noise != "d435":
        raise ValueError(f"noisy_depth: noise {cfg.noise!r} is rendered by structured_light.render_depth")
    n, a = scaled_d435(cfg, focal_px)
    if a.any():
        return apply_artifacts(depth, cos_incidence, focal_px, a, rng,
                               lambda z: apply_depth_noise(z, cos_incidence, focal_px, n, rng))
    return apply_depth_noise(depth, cos_incidence, focal_px, n, rng)


def on_stride(shape: tuple[int, int], stride: int) -> np.ndarray:
    """(H, W) bool: the pixels the pose uses, every ``stride``-th in u and v (block centres)."""
    keep = np.zeros(shape, bool)
    keep[stride // 2::stride, stride // 2::stride] = True
    return keep
