"""Scan, preprocessing, registration and rim settings derived from the part, so the defaults
work from 30 mm inserts to 600 mm panels.

The defaults were tuned on the 400 x 300 mm panel: a scan at 0.50 m over a 60 deg arc, a 4 mm
voxel, 200 points per view at least, ICP at 10/4 mm, FPFH at a 10 mm voxel, an 8 mm rim
annulus. A 40 mm insert seen that way is ~27 pixels across and leaves ~100 voxels per view:
"only 0 of 8 views show the part (need 200)". ``derive`` scales them with the part:

* scan distance: 0.30 m for parts up to 60 mm, rising linearly to 0.50 m at 150 mm and above,
  but never so close that the placement range (``scene.max_offset_m``) plus a quarter of the
  part leaves the camera's vertical field of view; the arc shrinks with it (40 deg at 0.30 m,
  60 at 0.50);
* voxel: the size that leaves ~600 voxels on the part's top face (its xy extent), between 1.5
  and 4 mm, and at least 1.2 camera pixels at the scan distance; every other length of
  preprocessing, reconstruction and registration is scaled by ``s = voxel / 4 mm`` (ICP
  correspondence distances not below 4 / 2 mm, the fine registration's 2 mm kept);
* minimum points per view: a tenth of the top face's voxels, between 30 and 200;
* a thin part (table removal and frames per view): the table goes with everything up to
  ``table_threshold_m`` + ``table_noise_per_m2`` · range² above it (4 + 3.75 mm at 0.50 m by
  default; the range term is ~3 sigma of one frame's depth noise on the table after leveling,
  1.25 mm at the 0.50 m scan). For a part lower than that total / ``TABLE_SHARE`` the total
  becomes ``TABLE_SHARE`` of its height, but never less than ``TABLE_SIGMAS`` (4) sigma of the
  table's noise: where one frame's 4 sigma is more, the scan averages n = ⌈(4 sigma / share of
  the height)²⌉ frames per view (at most ``MAX_FRAMES``; ``scan.frames_per_view``, the
  RealSense's temporal filter) and sigma drops by √n. A 3.6 mm plate at 0.50 m (zoo:plate:5, :8)
  was removed with the table ("only 0 of 8 views show the part"); with one frame no threshold
  worked (2.1 mm let ~7 % of the table through, 3.75 mm kept too little of the plate, and a
  6.3 mm plate failed at 3.78 mm: the table's 3 sigma);
* FPFH voxel: a twelfth of the part's largest side, 3-10 mm; basin-hopping step a quarter of it
  (at most 20 mm);
* rim annulus: a tenth of the part's largest side, 4-8 mm (a small part's face has no 8 mm
  ring of surface around its holes); for a scan closer than 0.45 m the rim's views must also
  resolve it (``CLOSE_SCAN_RIM``: 90 % of the rim seen, misfit under 0.3 pixel footprints, error
  floor 0.4 footprints; perception/holes.py).

Only the fields still at their default are derived: a value the user changed wins. (The cell
registry writes every field out when it applies options, so "set" is read as "changed from the
default".)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel

from peghole.cad.workpiece import Workpiece
from peghole.config import CameraConfig, PerceptionConfig, ScanPlanConfig, SceneConfig

#: A scan closer than this (a small part) gets the stricter rim criteria, which were measured to
#: help there and not at 0.43-0.50 m: over 15 zoo parts (inserts, blocks, plates; seeds 0-4),
#: fused vs CAD-only hole error, mm, 0.6 coverage / no residual limit -> these:
#: inserts 1.04 -> 0.88 (CAD 1.04), blocks 1.35 -> 1.11 (CAD 1.07), plates 1.16 -> 1.35 (CAD 1.72);
#: holes worse than their CAD transfer by > 0.05 mm 7 -> 2 of 30, the worst by 1.58 -> 0.29 mm.
CLOSE_SCAN_M = 0.45
CLOSE_SCAN_RIM = {"min_coverage": 0.9, "max_residual_px": 0.3, "rim_floor_px": 0.4}
REF_VOXEL_M = 0.004  # the default voxel: the scale the other lengths were tuned at
TARGET_VOXELS = 600  # voxels on the top face the voxel is chosen for
TABLE_SHARE = 0.6  # the table removal takes at most this share of a thin part's height...
TABLE_SIGMAS = 4.0  # ...but never less than this many sigma of the table's depth noise (over the frames averaged)
MAX_FRAMES = 8  # frames averaged per view for a thin part at most


@dataclass(frozen=True)
class PartScale:
    """What the settings are derived from (metres)."""

    extent_m: float  # largest bounding-box side
    height_m: float  # the part's height above the table as it lies
    top_area_m2: float  # xy extent product (the face the scan sees)
    smallest_hole_m: float
    distance_m: float  # the scan distance chosen
    voxel_m: float

    @property
    def s(self) -> float:
        """Scale of the derived lengths against the defaults' (voxel / 4 mm)."""
        return self.voxel_m / REF_VOXEL_M


def scan_distance(extent_m: float, max_offset_m: float, camera: CameraConfig) -> float:
    """The scan distance (m) for a part of ``extent_m`` (see the module docstring)."""
    d_size = float(np.interp(extent_m, [0.06, 0.15], [0.30, 0.50]))
    vfov_half = np.arctan(np.tan(np.radians(0.5 * camera.hfov_deg)) * camera.height / camera.width)
    d_cover = (0.25 * extent_m + max_offset_m + 0.02) / np.tan(vfov_half)
    return float(np.clip(max(d_size, d_cover), 0.25, 0.60))


def part_scale(workpiece: Workpiece, camera: CameraConfig, scene: SceneConfig) -> PartScale:
    """The part's size, its smallest hole, the scan distance and the voxel for it."""
    from peghole.cad.resting import own_rest

    R = own_rest(workpiece)[:3, :3]  # the part as it lies: its top face is the rest frame's x-y
    V = np.asarray(workpiece.mesh.vertices)
    ext = np.asarray(workpiece.mesh.extents, float) if np.array_equal(R, np.eye(3)) else np.ptp(V @ R.T, axis=0)
    extent = float(ext.max())
    area = float(ext[0] * ext[1])
    distance = scan_distance(extent, scene.max_offset_m, camera)
    focal_px = 0.5 * camera.width / np.tan(np.radians(0.5 * camera.hfov_deg))
    voxel = float(np.clip(np.sqrt(area / TARGET_VOXELS), 0.0015, REF_VOXEL_M))
    voxel = max(voxel, 1.2 * distance / focal_px)
    return PartScale(extent, float(ext[2]), area, min(h.diameter for h in workpiece.holes), distance, voxel)


def arc_for(distance_m: float) -> float:
    """The scan arc (deg) at ``distance_m``: 40 deg at 0.30 m and nearer, 60 at 0.50 m and beyond."""
    return round(float(np.interp(distance_m, [0.30, 0.50], [40.0, 60.0])), 2)


def thin_part(ps: PartScale, threshold_m: float, noise_per_m2: float, frames: int | None = None) -> tuple[int, dict]:
    """(frames per view, the preprocess's table settings to derive) for a part of ``ps.height_m``
    scanned at ``ps.distance_m`` (module docstring: a thin part); (1, {}) when it stands clear.
    ``frames``: the count the scan takes (a user's), else the one derived."""
    allowed = TABLE_SHARE * ps.height_m
    noise = noise_per_m2 * ps.distance_m**2  # ~3 sigma of one frame's table noise
    if threshold_m + noise <= allowed:
        return frames or 1, {}
    band = TABLE_SIGMAS / 3.0 * noise  # the table's noise band: TABLE_SIGMAS sigma of one frame
    if frames is None:
        frames = 1 if band <= allowed else int(min(MAX_FRAMES, np.ceil((band / allowed) ** 2 - 1e-9)))
    k = noise_per_m2 / np.sqrt(frames)
    total = max(allowed, band / np.sqrt(frames))
    return frames, {"table_threshold_m": float(total - k * ps.distance_m**2), "table_noise_per_m2": float(k)}


def _derive(model: BaseModel, values: dict) -> BaseModel:
    """``model`` with ``values`` for the fields still at their class default (the user's win)."""
    fields = type(model).model_fields
    keep = {k: v for k, v in values.items() if getattr(model, k) == fields[k].get_default(call_default_factory=True)}
    return model.model_copy(update=keep)


def derive(workpiece: Workpiece, camera: CameraConfig, scene: SceneConfig, scan: ScanPlanConfig,
           perception: PerceptionConfig) -> tuple[ScanPlanConfig, PerceptionConfig, PartScale]:
    """(scan plan, perception config, the scale used) for ``workpiece``: the given configs with
    their default-valued fields derived from the part (module docstring); pure."""
    ps = part_scale(workpiece, camera, scene)
    s = ps.s
    arc = arc_for(ps.distance_m)
    pp0 = perception.preprocess
    frames, _ = thin_part(ps, pp0.table_threshold_m, pp0.table_noise_per_m2)
    scan = _derive(scan, {"distance_m": round(ps.distance_m, 4), "arc_deg": arc, "frames_per_view": frames})
    _, table = thin_part(ps, pp0.table_threshold_m, pp0.table_noise_per_m2, scan.frames_per_view)  # a user's count wins
    n_top = ps.top_area_m2 / ps.voxel_m**2
    pp = _derive(pp0, {
        "voxel_m": ps.voxel_m, "min_points": int(np.clip(0.1 * n_top, 30, 200)),
        "crop_margin_m": 0.03 * max(s, 0.5), **table})
    rc = perception.reconstruct
    rc = _derive(rc, {"voxel_m": 0.006 * s, "normal_radius_m": 0.015 * s, "merge_voxel_m": ps.voxel_m,
                      "icp_max_corr_m": (max(0.010 * s, 0.004), max(0.004 * s, 0.002))})
    lc = perception.localize
    g = float(np.clip(ps.extent_m / 12.0, 0.003, 0.010))
    rim = {"annulus_m": float(np.clip(0.1 * ps.extent_m, 0.004, 0.008))}
    if ps.distance_m < CLOSE_SCAN_M:
        rim |= CLOSE_SCAN_RIM
    holes = _derive(lc.holes, rim)
    lc = _derive(lc, {"global_voxel_m": g, "slide_m": min(0.02, 0.25 * ps.extent_m),
                      "finalist_voxel_m": 0.006 * s, "finalist_model_voxel_m": 0.003 * s,
                      "model_spacing_m": float(np.clip(0.5 * ps.voxel_m, 0.001, 0.002)),
                      "icp_max_corr_m": (max(0.010 * s, 0.004), max(0.004 * s, 0.002), 0.002)})
    lc = lc.model_copy(update={"holes": holes})
    return scan, perception.model_copy(update={"preprocess": pp, "reconstruct": rc, "localize": lc}), ps
