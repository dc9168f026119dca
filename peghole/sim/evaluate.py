"""Score a localization against the simulator's ground truth (pure function, no I/O)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole import spatial
from peghole.cad.workpiece import Workpiece
from peghole.perception.pipeline import LocalizationResult
from peghole.sim.scan import SimulatedScan


@dataclass
class HoleScore:
    name: str
    localized: bool
    source: str
    error_mm: float  # 3D distance of the estimated entry centre from the true one
    cad_error_mm: float  # the same for the CAD transfer alone
    axis_error_deg: float
    confidence: float
    estimate_m: list[float]
    truth_m: list[float]
    axis_estimate: list[float]  # the estimated axis (unit, base frame)
    axis_truth: list[float]
    plane_error_mm: float = float("nan")  # the error's part in the true hole's entry plane
    sigma_mm: float = float("nan")  # the estimate's stated uncertainty (per axis in the entry plane)
    yaw_sigma_deg: float | None = None  # a square/rect hole's stated yaw sigma


def score(result: LocalizationResult, scan: SimulatedScan, workpiece: Workpiece) -> list[HoleScore]:
    out = []
    truth = {h.name: h for h in scan.holes_true}
    for est in result.holes:
        t = truth[est.name]
        cad = workpiece.hole(est.name).transformed(result.T_base_part)
        out.append(HoleScore(
            est.name, est.localized, est.source,
            float(np.linalg.norm(est.hole.center - t.center) * 1e3) if est.localized else float("nan"),
            float(np.linalg.norm(cad.center - t.center) * 1e3),
            float(np.degrees(spatial.angle_between(est.hole.axis, t.axis))),
            est.confidence, est.hole.center.tolist(), t.center.tolist(), est.hole.axis.tolist(), t.axis.tolist(),
            _plane_mm(est.hole.center - t.center, t.axis) if est.localized else float("nan"),
            float(est.sigma_m * 1e3), est.yaw_sigma_deg))
    return out


def _plane_mm(d: np.ndarray, axis: np.ndarray) -> float:
    """|d| in the plane normal to ``axis``, mm."""
    return float(np.linalg.norm(d - (d @ axis) * axis) * 1e3)
