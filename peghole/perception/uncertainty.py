"""Each hole's stated position uncertainty (issue #18): what the insertion's search scales with.

Per hole, sigma per axis in the entry plane (m), the independent error sources added in
quadrature:

    sigma² = sigma_hole² + sigma_reg² + sigma_pose²

* sigma_hole: the estimate's own — a rim-measured hole's fused variance var_rim var_cad /
  (var_rim + var_cad) (``perception.holes.measure_hole``: the views' scatter / n plus the shared
  floor against the transfer's ``cad_prior_sigma_m``), a CAD-transferred hole's
  ``cad_prior_sigma_m``;
* sigma_reg: the registration's inlier RMS (``Registration.rmse``: how far the scan sits from the
  CAD at the accepted pose; a pose wrong by a slip along the surface shows there first);
* sigma_pose: the camera poses' stated error that every view shares (the hand-eye calibration's,
  ``holes.pose_sigma_m`` / ``pose_sigma_deg``): a translation t and a rotation θ at the median
  camera-to-hole distance d move the hole by |t| + θ d in a random direction, sqrt(t² + (θ d)²)
  per ``sqrt(3)`` per axis.

A square/rect hole's yaw sigma (deg) adds the camera poses' rotation to the fused yaw's
(``measure_hole``). benchmarks/sigma.py checks the statement against the truth (the share of
holes within 1, 2, 3 sigma).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from peghole.config import HoleMeasureConfig


def pose_sigma_at(center: np.ndarray, T_base_cam: list[np.ndarray], cfg: HoleMeasureConfig) -> float:
    """Per-axis sigma (m) that the camera poses' shared error gives a hole at ``center``."""
    d = float(np.median([np.linalg.norm(np.asarray(T)[:3, 3] - center) for T in T_base_cam])) if T_base_cam else 0.0
    mag = np.hypot(cfg.pose_sigma_m, np.radians(cfg.pose_sigma_deg) * d)
    return float(mag / np.sqrt(3.0))


def state_uncertainty(estimates: list, registration_rmse: float, T_base_cam: list[np.ndarray],
                      cfg: HoleMeasureConfig) -> list:
    """The estimates with ``sigma_m`` (and a shaped hole's ``yaw_sigma_deg``) the whole error
    budget (module doc); a hole not localized keeps NaN."""
    out = []
    rmse = float(registration_rmse) if np.isfinite(registration_rmse) else 0.0
    for e in estimates:
        if not e.localized or not np.isfinite(e.sigma_m):
            out.append(e)
            continue
        s_pose = pose_sigma_at(e.hole.center, T_base_cam, cfg)
        sigma = float(np.sqrt(e.sigma_m**2 + rmse**2 + s_pose**2))
        yaw = None if e.yaw_sigma_deg is None else float(np.hypot(e.yaw_sigma_deg, cfg.pose_sigma_deg))
        out.append(dataclasses.replace(e, sigma_m=sigma, yaw_sigma_deg=yaw))
    return out
