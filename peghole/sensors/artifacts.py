"""The artifacts a real D435 depth frame has beyond ``sensors.noise.DepthNoise`` (issue #18's
"hard world"): pure functions over z-depth images (H, W), 0 = no return, each driven by an
explicit random generator, and ``apply_artifacts`` composing the ones a ``D435Artifacts``
switches on.

Magnitudes and where they come from (the rendered camera is the left IR imager, the reference
of the D435's depth; the right imager sits ``baseline_m`` along +x of the camera frame):
- Intel RealSense D400 Series Product Family Datasheet (rev. 2019+), "Depth quality
  specification": Z-accuracy (absolute error) <= 2 % at 2 m, RMS error (spatial noise) <= 2 %,
  temporal noise <= 1 % at 2 m, fill rate >= 99 % — all on a flat wall at 2 m, 80 % ROI.
  Stereo errors scale with z^2 (sigma_z = z^2 sigma_d / (f B)), so these bounds are <= 10 mm
  bias and <= 5 mm temporal noise at 1 m. The values below sit inside those bounds; where a
  value is our estimate, its description says so.
- Giancola, Valenti, Sala, "A Survey on 3D Cameras: Metrological Comparison of Time-of-Flight,
  Structured-Light and Active Stereoscopy Technologies" (SpringerBriefs 2018): active stereo
  (D415/D435) shows flying pixels along depth discontinuities and an invalid band beside
  foreground objects from the imagers' occlusion; errors grow quadratically with range.
- Ahn et al., "Analysis and Noise Modeling of the Intel RealSense D435 for Mobile Robots"
  (UR 2019): D435 noise grows quadratically with distance and depends on the incidence angle;
  dropouts increase on steep (grazing) surfaces.
- Fankhauser et al., "Kinect v2 for Mobile Robot Navigation: Evaluation and Modeling" (ICAR
  2015) style: axial noise as a function of range and incidence angle, lateral noise at edges.
Multipath in concave corners is not modelled: it is a time-of-flight effect (light bouncing
between two faces adds path length); an active-stereo camera triangulates texture and is
barely affected (Giancola et al. ch. 5), so the hard D435 world leaves it out.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage


class D435Artifacts(BaseModel):
    """Which D435 artifacts a simulated frame gets (each its own switch) and how large each is."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)

    flying_pixels: bool | None = Field(None, description="None: the world's default; mixed depths along depth edges (Giancola et al. 2018 sec. 5.3)")
    flying_band_px: int = Field(2, ge=1, le=8, description="pixels on each side of a depth edge that may mix: half "
                                "the stereo matching window (estimate: D435 census window ~5-7 px)")
    flying_prob: float = Field(0.5, ge=0, le=1, description="share of the band's pixels that return a mixed depth "
                               "(estimate)")
    edge_jump_m: float = Field(0.01, gt=0, description="depth jump that counts as an edge (m)")

    ir_shadow: bool | None = Field(None, description="None: the world's default; pixels the right imager cannot see (occluded by a nearer surface) "
                            "are invalid: the band beside foreground objects on the side away from the right imager "
                            "(Intel D400 datasheet, 'invalid depth band'; Giancola et al. 2018)")
    baseline_m: float = Field(0.050, gt=0, description="D435 imager baseline, 50 mm (D400 datasheet)")

    depth_bias: bool | None = Field(None, description="None: the world's default; a unit's calibration offset in disparity: depth bias growing with z^2")
    bias_at_1m_m: float = Field(0.003, ge=-0.05, le=0.05, description="bias at 1 m (m, + = reads farther): 3 mm, "
                                "inside the datasheet's <= 2 % at 2 m (<= 10 mm at 1 m by z^2); the value is an "
                                "estimate of a field-calibrated unit")

    temporal_noise: bool | None = Field(None, description="None: the world's default; per-frame noise that does not average out over pixels: a "
                                 "spatially correlated disparity field and a whole-frame offset, drawn anew each frame")
    temporal_sigma_px: float = Field(0.05, ge=0, description="std of the correlated disparity field (px): 0.9 mm at "
                                     "0.5 m for f B = 16.9 px m; inside the datasheet's <= 1 % at 2 m (estimate)")
    temporal_corr_px: float = Field(4.0, gt=0, description="correlation length of that field (px), about the "
                                    "matching window (estimate)")
    frame_offset_px: float = Field(0.02, ge=0, description="std of a whole-frame disparity offset per frame (px), "
                                   "0.4 mm at 0.5 m (estimate: thermal drift of the imagers)")

    dropouts: bool | None = Field(None, description="None: the world's default; clustered holes on steep (dark: little IR back) and mirror-like "
                                         "(specular: the projector saturates the imager) surfaces (Ahn et al. 2019)")
    dark_start_deg: float = Field(45.0, ge=0, lt=90, description="incidence beyond which dark dropouts begin "
                                  "(the nominal model starts at 60 deg; estimate)")
    dark_prob: float = Field(0.8, ge=0, le=1, description="dropout probability at 90 deg incidence (estimate)")
    specular_cos: float = Field(0.995, ge=0, le=1, description="|cos incidence| above which the surface mirrors "
                                "the projector back (within ~5.7 deg of head-on; estimate)")
    specular_prob: float = Field(0.5, ge=0, le=1, description="dropout probability there (estimate)")
    blob_px: float = Field(3.0, gt=0, description="dropouts come in blobs of about this radius (px; estimate)")

    def resolved(self, default: bool) -> "D435Artifacts":
        """A copy with every switch left at None set to ``default`` (the world's choice)."""
        return self.model_copy(update={k: default for k in SWITCHES if getattr(self, k) is None})

    def any(self) -> bool:
        return any(bool(getattr(self, k)) for k in SWITCHES)


SWITCHES = ("flying_pixels", "ir_shadow", "depth_bias", "temporal_noise", "dropouts")


def depth_edges(z: np.ndarray, jump_m: float, band_px: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(band, z_near, z_far): valid pixels within ``band_px`` of a depth jump larger than
    ``jump_m``, and the nearest and farthest valid depth in that (2 band + 1)^2 window."""
    valid = z > 0
    size = 2 * band_px + 1
    # nearest and farthest valid depth around each pixel (invalid pixels ignored)
    z_near = ndimage.minimum_filter(np.where(valid, z, np.inf), size=size)
    z_far = ndimage.maximum_filter(np.where(valid, z, 0.0), size=size)
    band = valid & np.isfinite(z_near) & (z_far - z_near > jump_m)
    return band, np.where(np.isfinite(z_near), z_near, 0.0), z_far


def flying_pixels(z: np.ndarray, jump_m: float, band_px: int, prob: float, rng: np.random.Generator) -> np.ndarray:
    """Mixed depths near depth edges: a pixel within ``band_px`` of an edge returns, with
    probability ``prob``, a depth drawn uniformly between the nearest and farthest depth around
    it (the matching window straddles fore- and background)."""
    band, z_near, z_far = depth_edges(z, jump_m, band_px)
    # one uniform draw per pixel for the choice, one for the mixing ratio (fixed order)
    pick = band & (rng.random(z.shape) < prob)
    t = rng.random(z.shape)
    return np.where(pick, z_near + t * (z_far - z_near), z)


def ir_shadow(z: np.ndarray, focal_px: float, baseline_m: float) -> np.ndarray:
    """Occlusion mask (H, W) of the right imager, ``baseline_m`` along +x of the left (reference)
    camera: pixel u with disparity d(u) = f B / z lands at x_r = u - d(u) in the right image; it is
    hidden when some pixel u' > u of the same row lands at or left of it (x_r(u') <= x_r(u): then
    d(u') > d(u) + (u' - u), a nearer surface). The hidden band lies to the left (-u) of nearer
    objects, about f B (1/z_near - 1/z_far) pixels wide."""
    valid = z > 0
    d = np.where(valid, focal_px * baseline_m / np.where(valid, z, 1.0), -np.inf)
    u = np.arange(z.shape[1], dtype=float)[None, :]
    x_r = np.where(valid, u - d, np.inf)
    # the smallest x_r of the pixels strictly to the right, per row: reversed running minimum
    right_min = np.minimum.accumulate(x_r[:, ::-1], axis=1)[:, ::-1]
    right_min = np.concatenate([right_min[:, 1:], np.full((z.shape[0], 1), np.inf)], axis=1)
    return valid & (right_min <= x_r)


def disparity_offset(z: np.ndarray, focal_px: float, baseline_m: float, offset_px: np.ndarray | float) -> np.ndarray:
    """Depth after adding ``offset_px`` to the disparity: z' = f B / (f B / z + offset). A
    negative offset reads farther; to first order z' - z = -z^2 offset / (f B)."""
    fB = focal_px * baseline_m
    valid = z > 0
    d = fB / np.where(valid, z, 1.0) + offset_px
    return np.where(valid & (d > 0), fB / np.maximum(d, 1e-9), 0.0)


def bias_offset_px(bias_at_1m_m: float, focal_px: float, baseline_m: float) -> float:
    """The disparity offset that makes a depth of 1 m read ``bias_at_1m_m`` farther: from
    f B / (f B + offset) = 1 + b, offset = f B (1 / (1 + b) - 1)."""
    fB = focal_px * baseline_m
    return fB * (1.0 / (1.0 + bias_at_1m_m) - 1.0)


def temporal_noise(z: np.ndarray, focal_px: float, baseline_m: float, sigma_px: float, corr_px: float,
                   frame_sigma_px: float, rng: np.random.Generator) -> np.ndarray:
    """One frame's correlated disparity noise: white noise low-passed to ``corr_px`` and scaled
    to ``sigma_px``, plus one offset N(0, frame_sigma_px) for the whole frame."""
    field = ndimage.gaussian_filter(rng.normal(size=z.shape), corr_px, mode="reflect")
    field *= sigma_px / max(float(field.std()), 1e-12)
    offset = rng.normal(scale=frame_sigma_px) if frame_sigma_px > 0 else 0.0
    return disparity_offset(z, focal_px, baseline_m, field + offset)


def blob_dropouts(p: np.ndarray, blob_px: float, rng: np.random.Generator) -> np.ndarray:
    """Dropout mask with per-pixel probability ``p`` that comes in blobs: a Gaussian field
    smoothed to ``blob_px`` is mapped through its own CDF to uniform(0, 1) and compared with p,
    so each pixel still drops with probability p while neighbours drop together."""
    from scipy.special import ndtr

    field = ndimage.gaussian_filter(rng.normal(size=p.shape), blob_px, mode="reflect")
    u = ndtr(field / max(float(field.std()), 1e-12))  # standard normal CDF -> uniform marginals
    return u < p


def dropout_probability(cos_incidence: np.ndarray, art: D435Artifacts) -> np.ndarray:
    """Per-pixel dropout probability: dark (steep) surfaces ramp from ``dark_start_deg`` to
    ``dark_prob`` at 90 deg; mirror-like ones (|cos| > specular_cos) drop with ``specular_prob``."""
    c0 = np.cos(np.radians(art.dark_start_deg))
    dark = art.dark_prob * np.clip((c0 - cos_incidence) / max(c0, 1e-6), 0.0, 1.0)
    spec = np.where(cos_incidence > art.specular_cos, art.specular_prob, 0.0)
    return np.maximum(dark, spec)


def apply_artifacts(depth: np.ndarray, cos_incidence: np.ndarray, focal_px: float, art: D435Artifacts,
                    rng: np.random.Generator, noisy=None) -> np.ndarray:
    """A hard-world frame: ``art``'s switched-on artifacts around ``noisy`` (the nominal noise,
    a function z -> z of the ideal depth; identity when None). Order: geometry of the ideal image
    (IR shadow, flying pixels), the nominal noise, then the unit's bias, this frame's temporal
    noise and the clustered dropouts. Draws come from ``rng`` in that order, only for the
    artifacts switched on."""
    z = np.where(np.isfinite(depth), depth, 0.0)
    shadow = ir_shadow(z, focal_px, art.baseline_m) if art.ir_shadow else None
    if art.flying_pixels:
        z = flying_pixels(z, art.edge_jump_m, art.flying_band_px, art.flying_prob, rng)
    out = noisy(z) if noisy is not None else z
    if art.depth_bias:
        out = disparity_offset(out, focal_px, art.baseline_m, bias_offset_px(art.bias_at_1m_m, focal_px, art.baseline_m))
    if art.temporal_noise:
        out = temporal_noise(out, focal_px, art.baseline_m, art.temporal_sigma_px, art.temporal_corr_px,
                             art.frame_offset_px, rng)
    if art.dropouts:
        out = np.where(blob_dropouts(dropout_probability(cos_incidence, art), art.blob_px, rng), 0.0, out)
    if shadow is not None:
        out = np.where(shadow, 0.0, out)
    return out


def captured(depth: np.ndarray, cos_incidence: np.ndarray, focal_px: float, art: D435Artifacts,
             rng: np.random.Generator, noisy, frames: int = 1) -> np.ndarray:
    """The depth image one capture returns for the ideal ``depth``: ``frames`` frames, each the
    camera's ``noisy`` (z -> z) with ``art``'s switched-on artifacts around it, averaged per
    pixel over the frames that returned (0 where none did) — the RealSense's temporal filter
    (``hardware.realsense``: ``frames_per_capture``) as a plain mean. Uncorrelated noise drops by
    √frames; the unit's bias and the hard world's correlated temporal field do not average away.
    One frame is drawn exactly as before (the same draws from ``rng``)."""
    def one() -> np.ndarray:
        return apply_artifacts(depth, cos_incidence, focal_px, art, rng, noisy) if art.any() else noisy(depth)

    if frames == 1:
        return one()
    stack = np.stack([one() for _ in range(frames)])
    ok = np.isfinite(stack) & (stack > 0)
    n = ok.sum(axis=0)
    mean = np.where(ok, stack, 0.0).sum(axis=0) / np.maximum(n, 1)
    return np.where(n > 0, mean, 0.0).astype(stack.dtype)
