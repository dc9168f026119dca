"""Each hole's stated position uncertainty (issue #18): what the insertion's search scales with.

Per hole, sigma per axis in the entry plane (m), the independent error sources added in
quadrature:

    sigma² = sigma_hole² + sigma_reg² + sigma_pose²

* sigma_hole: the estimate's own — a rim-measured hole's fused variance var_rim var_cad /
  (var_rim + var_cad) (``perception.holes.measure_hole``: the views' scatter / n plus the shared
  floor against the transfer's ``cad_prior_sigma_m``), a CAD-transferred hole's
  ``cad_prior_sigma_m``;
* sigma_reg: the registration's inlier RMS times sqrt(1 − fitness) (``Registration.rmse``,
  ``fitness``): the RMS itself is mostly the scan's own noise, which averages out over the
  thousands of points (1.6-1.8 mm on the nominal panel, whose holes are 0.3-1.6 mm off); the
  share of the scan the pose does not explain says how much of it is a pose error (estimate);
* sigma_pose: the camera poses' stated error that every view shares (the hand-eye calibration's,
  ``holes.pose_sigma_m`` t / ``pose_sigma_deg`` θ, in the camera frame, random directions): view
  i moves the hole by R_i t + (R_i θ) × (c − o_i) (R_i, o_i: its camera's rotation and centre, c
  the hole); the views' registration averages them, so per axis
  sigma_pose² = (t² tr(MᵀM) + θ² tr(AᵀA)) / 9, M = mean R_i, A = mean −[c − o_i]× R_i
  (E|Mv|² = |v|² tr(MᵀM) / 3 for a random direction, a third of it per axis; 8 views of the
  panel from one side: tr(MᵀM) = 2.8 of 3, sigma_pose 1.35-1.6 mm for 1 mm / 0.3° at 0.5 m).

A square/rect hole's yaw sigma (deg) adds the camera poses' rotation to the fused yaw's
(``measure_hole``). benchmarks/sigma.py checks the statement against the truth (the share of
holes within 1, 2, 3 sigma).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from peghole.config import HoleMeasureConfig


def pose_sigma_at(center: np.ndarray, T_base_cam: list[np.ndarray], cfg: HoleMeasureConfig) -> float:
    """Per-axis sigma (m) that the camera poses' shared error gives a hole at ``center`` (module doc)."""
    if not T_base_cam:
        return float(np.hypot(cfg.pose_sigma_m, np.radians(cfg.pose_sigma_deg)) / np.sqrt(3.0))
    T = np.asarray(T_base_cam, float)
    R, o = T[:, :3, :3], T[:, :3, 3]
    M = R.mean(axis=0)
    r = np.asarray(center, float)[None] - o
    skew = np.zeros((len(r), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -r[:, 2], r[:, 1], -r[:, 0]
    skew -= skew.transpose(0, 2, 1)
    A = -(skew @ R).mean(axis=0)
    var = (cfg.pose_sigma_m**2 * np.trace(M.T @ M) + np.radians(cfg.pose_sigma_deg) ** 2 * np.trace(A.T @ A)) / 9.0
    return float(np.sqrt(var))


def state_uncertainty(estimates: list, registration_rmse: float, T_base_cam: list[np.ndarray],
                      cfg: HoleMeasureConfig, registration_fitness: float = 1.0) -> list:
    """The estimates with ``sigma_m`` (and a shaped hole's ``yaw_sigma_deg``) the whole error
    budget (module doc); a hole not localized keeps NaN."""
    out = []
    rmse = float(registration_rmse) if np.isfinite(registration_rmse) else 0.0
    s_reg = rmse * float(np.sqrt(max(1.0 - registration_fitness, 0.0))) if np.isfinite(registration_fitness) else rmse
    for e in estimates:
        if not e.localized or not np.isfinite(e.sigma_m):
            out.append(e)
            continue
        s_pose = pose_sigma_at(e.hole.center, T_base_cam, cfg)
        sigma = float(np.sqrt(e.sigma_m**2 + s_reg**2 + s_pose**2))
        yaw = None if e.yaw_sigma_deg is None else float(np.hypot(e.yaw_sigma_deg, cfg.pose_sigma_deg))
        out.append(dataclasses.replace(e, sigma_m=sigma, yaw_sigma_deg=yaw))
    return out
