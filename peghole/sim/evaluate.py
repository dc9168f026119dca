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
            est.confidence, est.hole.center.tolist(), t.center.tolist(), est.hole.axis.tolist(), t.axis.tolist()))
    return out
