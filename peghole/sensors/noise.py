"""D435-like depth noise: a pure function of the ideal depth image and a random generator.

Stereo depth error grows with the square of the distance: sigma_z = z^2 * sigma_d / (f * B),
with baseline B and subpixel disparity noise sigma_d (Intel's D400 depth-quality model).
Returns drop out where the surface is seen at a grazing angle and along depth edges, and
disparity is quantised to 1/32 px before conversion back to depth.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage


class DepthNoise(BaseModel):
    model_config = ConfigDict(extra="forbid")

    baseline_m: float = Field(0.050, gt=0, description="stereo baseline B (m)")
    sigma_disparity_px: float = Field(0.08, ge=0, description="subpixel disparity noise sigma_d (px)")
    disparity_step_px: float = Field(1.0 / 32.0, ge=0, description="disparity quantisation step (px); 0 = none")
    dropout_base: float = Field(0.005, ge=0, le=1, description="probability a valid pixel returns nothing")
    dropout_grazing: float = Field(0.6, ge=0, le=1, description="extra dropout probability at 90 deg incidence")
    grazing_start_deg: float = Field(60.0, description="incidence angle where grazing dropouts begin")
    edge_jump_m: float = Field(0.01, gt=0, description="depth jump that counts as a depth edge (m)")
    dropout_edge: float = Field(0.5, ge=0, le=1, description="dropout probability on a depth edge pixel")
    min_range_m: float = Field(0.20, ge=0)
    max_range_m: float = Field(3.0, gt=0)

    @staticmethod
    def for_light(light: str) -> "DepthNoise":
        """``normal``, ``dim`` (less texture: more disparity noise and holes) or ``bright``
        (sunlight washes the projector pattern: more dropouts)."""
        if light == "normal":
            return DepthNoise()
        if light == "dim":
            return DepthNoise(sigma_disparity_px=0.14, dropout_base=0.02, dropout_grazing=0.75)
        if light == "bright":
            return DepthNoise(sigma_disparity_px=0.11, dropout_base=0.05, dropout_edge=0.7)
        from peghole.errors import ConfigError

        raise ConfigError(f"light must be normal, dim or bright, got {light!r}")


def apply_depth_noise(depth: np.ndarray, cos_incidence: np.ndarray, focal_px: float, noise: DepthNoise,
                      rng: np.random.Generator) -> np.ndarray:
    """Noisy z-depth image (H, W) from the ideal one; 0 marks no return.

    depth: (H, W) ideal z-depth (m), 0 or inf where the ray hit nothing.
    cos_incidence: (H, W) |cos| of the angle between the ray and the surface normal.
    """
    z = np.where(np.isfinite(depth), depth, 0.0)
    valid = (z >= noise.min_range_m) & (z <= noise.max_range_m)
    # Depth edges: a jump to a neighbour larger than edge_jump_m (or to no return).
    zmax = ndimage.maximum_filter(np.where(valid, z, 1e3), size=3)
    zmin = ndimage.minimum_filter(np.where(valid, z, 0.0), size=3)
    edge = valid & ((zmax - z > noise.edge_jump_m) | (z - zmin > noise.edge_jump_m))
    # Dropout probability: base + grazing incidence + depth edges.
    grazing = np.cos(np.radians(noise.grazing_start_deg))
    g = np.clip((grazing - cos_incidence) / max(grazing, 1e-6), 0.0, 1.0)
    p_drop = noise.dropout_base + noise.dropout_grazing * g + noise.dropout_edge * edge
    keep = valid & (rng.random(z.shape) >= p_drop)
    # Disparity d = f B / z; Gaussian subpixel noise, quantisation, back to depth.
    fB = focal_px * noise.baseline_m
    d = fB / np.where(keep, z, 1.0)
    d = d + rng.normal(scale=noise.sigma_disparity_px, size=z.shape)
    if noise.disparity_step_px > 0:
        d = np.round(d / noise.disparity_step_px) * noise.disparity_step_px
    out = np.where(keep & (d > 0), fB / np.maximum(d, 1e-9), 0.0)
    return out


class TofNoise(BaseModel):
    """A time-of-flight camera as the real SICK scan of ``../shared/data/real`` shows one (issue #9,
    docs/architecture.md "What the real scan shows"): noise that grows with range, a slowly
    varying depth bias (the table was not one plane to better than ±8 mm), *mixed* ("flying")
    pixels at depth edges instead of dropouts, and 3.7 % of pixels without a return. Defaults
    are the figures measured on that scan (176 × 144 px, 0.7 m above the table)."""

    model_config = ConfigDict(extra="forbid")

    sigma_per_m: float = Field(0.0031, ge=0, description="noise std per metre of range (2.15 mm at 0.7 m)")
    bias_std_m: float = Field(0.004, ge=0, description="std of the low-frequency depth bias (m)")
    bias_corr_px: float = Field(8.0, gt=0, description="correlation length of the bias, pixels (~4 cm at 5 mm/px)")
    edge_jump_m: float = Field(0.01, gt=0, description="depth jump that counts as a depth edge (m)")
    mixed_edge: float = Field(0.5, ge=0, le=1, description="probability an edge pixel returns a mixed depth")
    dropout_base: float = Field(0.037, ge=0, le=1, description="probability a valid pixel returns nothing")
    min_range_m: float = Field(0.10, ge=0)
    max_range_m: float = Field(4.0, gt=0)


def apply_tof_noise(depth: np.ndarray, noise: TofNoise, rng: np.random.Generator) -> np.ndarray:
    """Noisy z-depth image (H, W) of a ToF camera from the ideal one; 0 marks no return."""
    z = np.where(np.isfinite(depth), depth, 0.0)
    valid = (z >= noise.min_range_m) & (z <= noise.max_range_m)
    # mixed pixels: on a depth edge the pixel integrates fore- and background light, so its depth
    # lies anywhere between the nearest and the farthest neighbour (the streaks along the rays)
    zmax = ndimage.maximum_filter(np.where(valid, z, 0.0), size=3)
    zmin = ndimage.minimum_filter(np.where(valid, z, 1e3), size=3)
    edge = valid & (zmax - zmin > noise.edge_jump_m) & (zmax > 0) & (zmin < 1e3)
    mixed = edge & (rng.random(z.shape) < noise.mixed_edge)
    out = np.where(mixed, zmin + rng.random(z.shape) * (zmax - zmin), z)
    # the slowly varying bias: white noise low-passed to the correlation length, scaled to its std
    if noise.bias_std_m > 0:
        field = ndimage.gaussian_filter(rng.normal(size=z.shape), noise.bias_corr_px, mode="reflect")
        out = out + field * (noise.bias_std_m / max(float(field.std()), 1e-12))
    out = out + rng.normal(size=z.shape) * noise.sigma_per_m * out  # range-proportional noise
    keep = valid & (rng.random(z.shape) >= noise.dropout_base)
    return np.where(keep & (out > 0), out, 0.0)
