"""Is the pose files' convention (A→B or B→A) and unit (m or mm) plausible? The loop residual of
the closed forms tells: a wrong reading leaves it far larger than the right one."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from peghole import spatial
from peghole.calibration.handeye import LOOP_LENGTH_SCALE_M, HandEyeSolution, Mount, chain_residuals, solve_hand_eye
from peghole.errors import CalibrationError


@dataclass(frozen=True)
class LoopHypothesis:
    """One reading of the two pose files: robot/target poses inverted or not, translations
    rescaled or not, and the closed-form loop residual it leaves (RMS over the stations)."""

    invert_robot: bool
    invert_target: bool
    robot_scale: float
    target_scale: float
    t_rms_m: float
    r_rms_rad: float
    length_scale_m: float = LOOP_LENGTH_SCALE_M
    mount_m: float = 0.0  # how far the solution puts the mount (in-hand X, to-hand Y) from the flange
    other_m: float = 0.0  # ... and the other constant from its origin

    @property
    def plausible_sizes(self) -> bool:
        """The mount near the flange (within 0.5 m, or nearer than the other constant)."""
        return self.mount_m <= 0.5 or self.mount_m <= self.other_m

    @property
    def score_m(self) -> float:
        return float(np.hypot(self.t_rms_m, self.length_scale_m * self.r_rms_rad))

    def describe(self) -> str:
        return f"{self.t_rms_m * 1e3:.3g} mm / {np.degrees(self.r_rms_rad):.3g}°"


def _apply_reading(T: np.ndarray, invert: bool, scale: float) -> np.ndarray:
    T = np.array(T, np.float64)
    T[:, :3, 3] *= scale
    return np.array([spatial.invert(t) for t in T]) if invert else T


def loop_hypothesis(T_robot: np.ndarray, T_target: np.ndarray, mount: Mount, invert_robot: bool = False,
                    invert_target: bool = False, robot_scale: float = 1.0, target_scale: float = 1.0,
                    methods: Sequence[str] = ("park", "shah")) -> LoopHypothesis:
    """The loop residual (``chain_residuals``) of the best of ``methods`` with the poses read so."""
    A = _apply_reading(T_robot, invert_robot, robot_scale)
    B = _apply_reading(T_target, invert_target, target_scale)
    best = (np.inf, np.inf, 0.0, 0.0)
    for m in methods:
        try:
            s = solve_hand_eye(A, B, mount, m)
        except (CalibrationError, ValueError, cv2.error):
            continue
        dt, dr = chain_residuals(s.X, s.Y, A, B, mount)
        small, big = (s.X, s.Y) if mount == "in-hand" else (s.Y, s.X)
        cand = (float(np.sqrt((dt ** 2).sum(axis=1).mean())), float(np.sqrt((dr ** 2).sum(axis=1).mean())),
                float(np.linalg.norm(small[:3, 3])), float(np.linalg.norm(big[:3, 3])))
        if np.hypot(cand[0], LOOP_LENGTH_SCALE_M * cand[1]) < np.hypot(best[0], LOOP_LENGTH_SCALE_M * best[1]):
            best = cand
    return LoopHypothesis(invert_robot, invert_target, robot_scale, target_scale, best[0], best[1],
                          mount_m=best[2], other_m=best[3])


def _plausible_scales(T: np.ndarray) -> list[float]:
    """1, and the unit fixes (× 1e-3, × 1e3) that keep the median translation within 5 mm – 5 m."""
    med = float(np.median(np.linalg.norm(np.asarray(T)[:, :3, 3], axis=1)))
    return [1.0] + [s for s in (1e-3, 1e3) if 0.005 <= med * s <= 5.0]


def check_loop_readings(T_robot: np.ndarray, T_target: np.ndarray, mount: Mount, *, ratio: float = 3.0,
                        min_residual_m: float = 0.002,
                        robot_file: str = "the robot poses",
                        target_file: str = "the target poses") -> list[LoopHypothesis]:
    """Refuse a reading of the pose files that another reading explains far better: the loop
    residual as given against the robot or target poses inverted (A→B vs B→A) and the translations
    of one file rescaled by 1000 (mm vs m). Raises ``CalibrationError`` saying which reading fits
    when it leaves a residual ``ratio`` times smaller than as given (and as given is above
    ``min_residual_m``). Returns every hypothesis tried, as given first."""
    # (both files inverted fits exactly as well as neither, with X and Y swapped: the loop cannot
    # tell those two apart; ``swapped_roles`` looks at the sizes instead)
    hyps = [loop_hypothesis(T_robot, T_target, mount)]
    for ir, it in ((True, False), (False, True)):
        hyps.append(loop_hypothesis(T_robot, T_target, mount, ir, it))
    for s in _plausible_scales(T_robot)[1:]:
        hyps.append(loop_hypothesis(T_robot, T_target, mount, robot_scale=s))
    for s in _plausible_scales(T_target)[1:]:
        hyps.append(loop_hypothesis(T_robot, T_target, mount, target_scale=s))
    given = hyps[0]
    # near-ties (a wrong robot reading fits as well by inverting the target: X and Y swap) go to
    # the reading whose mount is near the flange
    lo = min(h.score_m for h in hyps[1:])
    best = min((h for h in hyps[1:] if h.score_m <= 2.0 * lo), key=lambda h: (not h.plausible_sizes, h.score_m))
    if given.score_m > min_residual_m and best.score_m * ratio < given.score_m:
        raise CalibrationError(f"loop residual {given.describe()} with the poses as given, {best.describe()} "
                               f"{_reading_text(best, mount, robot_file, target_file)}")
    return hyps


def swapped_roles(sol: HandEyeSolution, max_mount_m: float = 0.5) -> str | None:
    """Both pose files inverted give a loop as consistent as the right reading, with X and Y
    swapped. The sizes tell: a mount (in-hand X = T_flange_cam, to-hand Y = T_flange_target) is
    within ``max_mount_m`` of the flange, the other constant usually farther. A warning text or None."""
    small, big = (sol.X, sol.Y) if sol.mount == "in-hand" else (sol.Y, sol.X)
    ns, nb = float(np.linalg.norm(small[:3, 3])), float(np.linalg.norm(big[:3, 3]))
    if ns > max_mount_m and nb < ns:
        what = "T_flange_cam" if sol.mount == "in-hand" else "T_flange_target"
        return (f"{what} comes out {ns:.2f} m from the flange and the other constant {nb:.2f} m: both pose files "
                "may be inverted (that reading closes the loop as well, with the two swapped); check --robot-convention "
                "and --target-convention")
    return None


def _reading_text(h: LoopHypothesis, mount: str, robot_file: str, target_file: str) -> str:
    parts = []
    if h.invert_robot:
        other = "to-hand" if mount == "in-hand" else "in-hand"
        parts.append(f"with the robot poses inverted: {robot_file} look like T_flange_base (the base in the flange "
                     f"frame), not T_base_flange; pass --robot-convention flange-base (or, if the camera is "
                     f"{'fixed and the target on the flange' if other == 'to-hand' else 'on the flange'}, "
                     f"--mount {other})")
    if h.invert_target:
        parts.append(f"{'and' if parts else 'with'} the target poses inverted: {target_file} look like T_target_cam "
                     "(the camera in the target frame), not T_cam_target; pass --target-convention target-cam")
    if h.robot_scale != 1.0:
        parts.append(f"with the robot translations × {h.robot_scale:g}: {robot_file} look like "
                     f"{'millimetres' if h.robot_scale < 1 else 'metres'}; pass --robot-units "
                     f"{'mm' if h.robot_scale < 1 else 'm'}")
    if h.target_scale != 1.0:
        parts.append(f"with the target translations × {h.target_scale:g}: {target_file} look like "
                     f"{'millimetres' if h.target_scale < 1 else 'metres'}; pass --target-units "
                     f"{'mm' if h.target_scale < 1 else 'm'}")
    return " ".join(parts)
