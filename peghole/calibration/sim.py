"""Simulated calibration sessions: drive the arm through a pose plan, photograph the target.

The session is written against two callables, so that the MuJoCo workcell can stand in for the
kinematic cell here without changing it:

* ``move(q) -> (T_base_flange_true, T_base_flange_reported)`` moves the arm (and whatever it
  carries) to joint configuration q; the second pose is what the robot reports;
* ``capture(T_base_cam) -> image`` photographs the scene as it is now from the true camera pose.

``KinematicCell`` is the stand-in: FR3 forward kinematics (Pinocchio) place the flange, the true
mount (nominal + a few mm and tenths of a degree) places the camera or the target, and
``render.render_target`` draws the image. ``simulate_hand_eye`` plans the poses, runs the
session, corrupts a chosen share of the samples (a robot pose off by a few mm / degrees, or an
image taken while the arm still moves) and returns everything with the truth.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Literal, Sequence

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.calibration.handeye import Mount, check_mount
from peghole.calibration.poses import PosePlan, PosePlanConfig, plan_poses
from peghole.calibration.render import render_target
from peghole.calibration.targets import ChessboardTarget, Target
from peghole.robots.fr3 import Q_HOME, FR3Model
from peghole.sensors.camera import Intrinsics
from peghole.sensors.optics import RenderConfig

#: The seed-000 cell's nominal (CAD) eye-in-hand mount: the camera beside the hand, its optical
#: axis along the flange z, turned −45° about it (as the workcell's scene places it).
NOMINAL_T_FLANGE_CAM = spatial.transform_from(spatial.rotvec_to_matrix([0.0, 0.0, -np.pi / 4]), [0.05, -0.05, 0.03])
#: The seed-002 cell's nominal fixed camera: in front of the robot, looking back down at the
#: workspace (the target rides on the flange).
NOMINAL_T_BASE_CAM = spatial.look_at([1.15, 0.10, 0.75], [0.50, 0.0, 0.40], up=[0.0, 0.0, 1.0])


class SimCameraConfig(BaseModel):
    """The simulated calibration camera (a D435-like colour camera at 640×480) and its lens."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width_px: int = Field(640, ge=32)
    height_px: int = Field(480, ge=32)
    fx_px: float = Field(615.0, gt=0)
    fy_px: float = Field(612.0, gt=0)
    cx_px: float = 322.5
    cy_px: float = 236.0
    k1: float = -0.10
    k2: float = 0.12
    p1: float = 0.0
    p2: float = 0.0
    k3: float = -0.03

    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.width_px, self.height_px, self.fx_px, self.fy_px, self.cx_px, self.cy_px)

    def dist(self) -> np.ndarray:
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])


class SimCalibrationConfig(BaseModel):
    """One simulated calibration session (SI units; mm/deg only where the name says so)."""

    model_config = ConfigDict(extra="forbid")

    mount: Literal["in-hand", "to-hand"] = "in-hand"
    target: Target = Field(default_factory=ChessboardTarget)
    camera: SimCameraConfig = Field(default_factory=SimCameraConfig)
    render: RenderConfig = Field(default_factory=RenderConfig)
    poses: PosePlanConfig = Field(default_factory=PosePlanConfig)
    n_check_views: int = Field(5, ge=0, description="extra views for the point-to-point check (Fig. 15-16)")
    target_xy_m: tuple[float, float] = Field((0.50, 0.05), description="eye-in-hand: target centre on the table")
    target_yaw_deg: float = 0.0
    table_z_m: float = 0.0
    target_standoff_m: float = Field(0.015, ge=0.0, description="eye-to-hand: target face in front of the flange")
    mount_error_m: float = Field(0.003, ge=0.0, description="true mount vs nominal: translation")
    mount_error_deg: float = Field(0.3, ge=0.0, description="true mount vs nominal: rotation")
    robot_noise_m: float = Field(2e-5, ge=0.0, description="reported flange pose: per-axis sigma "
                                 "(FR3 ISO 9283 repeatability ±0.1 mm)")
    robot_noise_deg: float = Field(0.003, ge=0.0)
    corrupt_fraction: float = Field(0.0, ge=0.0, le=0.5, description="share of corrupted samples")
    corrupt_pose_m: tuple[float, float] = Field((0.002, 0.006), description="robot pose offset range")
    corrupt_pose_deg: tuple[float, float] = Field((0.5, 2.0), description="robot pose rotation range")
    corrupt_kinds: tuple[Literal["robot_pose", "motion"], ...] = ("robot_pose", "motion")
    motion_blur_px: tuple[float, float] = Field((2.0, 5.0), description="'motion': blur streak length")


def offset_pose(T: np.ndarray, rng: np.random.Generator, dist_m: float, angle_rad: float) -> np.ndarray:
    """T moved by exactly ``dist_m`` in a random direction and turned by ``angle_rad`` about a random
    axis (in T's own frame)."""
    u = rng.normal(size=3)
    a = rng.normal(size=3)
    return T @ spatial.transform_from_rotvec(a / np.linalg.norm(a) * angle_rad, u / np.linalg.norm(u) * dist_m)


def table_target_pose(target, xy_m: tuple[float, float], yaw_deg: float, table_z_m: float) -> np.ndarray:
    """T_base_target of a target lying face-up on the table, centred at ``xy_m`` (its z, into the
    board, points down)."""
    R = spatial.rotvec_to_matrix([0, 0, np.radians(yaw_deg)]) @ np.diag([1.0, -1.0, -1.0])
    c = np.r_[0.5 * np.array(target.size_m), 0.0]
    return spatial.transform_from(R, np.array([xy_m[0], xy_m[1], table_z_m + 0.001]) - R @ c)


def flange_target_pose(target, standoff_m: float) -> np.ndarray:
    """T_flange_target of a target plate on the flange, its face looking along the flange z and
    centred on it, ``standoff_m`` out."""
    R = np.diag([1.0, -1.0, -1.0])  # z into the board = −z_flange
    c = np.r_[0.5 * np.array(target.size_m), 0.0]
    return spatial.transform_from(R, np.array([0.0, 0.0, standoff_m]) - R @ c)


class KinematicCell:
    """The stand-in workcell: FR3 kinematics + the true mount + the target renderer."""

    def __init__(self, model: FR3Model, target, K: Intrinsics, dist: np.ndarray, render: RenderConfig,
                 mount: Mount, T_mount_true: np.ndarray, T_target_true: np.ndarray, rng: np.random.Generator,
                 robot_noise_m: float = 0.0, robot_noise_rad: float = 0.0) -> None:
        """``T_target_true``: in-hand the target's ``T_base_target``, to-hand its ``T_flange_target``."""
        self.model, self.target, self.K, self.dist, self.render = model, target, K, np.asarray(dist), render
        self.mount = check_mount(mount)
        self.T_mount_true = T_mount_true
        self.T_target_true = T_target_true
        self.rng = rng
        self.robot_noise_m, self.robot_noise_rad = robot_noise_m, robot_noise_rad
        self.texture = target.texture(render.texture_px_per_m)
        self.T_base_flange_true = model.fk(Q_HOME, "flange")

    def move(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.T_base_flange_true = self.model.fk(q, "flange")
        reported = spatial.perturb(self.T_base_flange_true, self.rng, self.robot_noise_m, self.robot_noise_rad)
        return self.T_base_flange_true.copy(), reported

    def T_base_target_now(self) -> np.ndarray:
        if self.mount == "in-hand":
            return self.T_target_true
        return self.T_base_flange_true @ self.T_target_true

    def capture(self, T_base_cam: np.ndarray) -> np.ndarray:
        T_cam_target = spatial.invert(T_base_cam) @ self.T_base_target_now()
        return render_target(self.texture, T_cam_target, self.K, self.dist, self.render, self.rng)


@dataclass
class SimSample:
    """One captured view: its name, joint configuration, the reported flange pose, the image and
    the truth (true flange, camera and target poses)."""

    name: str
    q: np.ndarray
    T_base_flange: np.ndarray
    image: np.ndarray
    T_base_flange_true: np.ndarray
    T_base_cam_true: np.ndarray
    T_base_target_true: np.ndarray
    corruption: str = ""
    q_read: np.ndarray | None = None  # the joint readings where the arm settled (None: q, a stand-in that jumps there)

    @property
    def q_measured(self) -> np.ndarray:
        return self.q if self.q_read is None else self.q_read


def capture_session(joint_configs: Sequence[np.ndarray], move: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
                    capture: Callable[[np.ndarray], np.ndarray], mount: Mount, T_mount_true: np.ndarray,
                    T_base_target_true: Callable[[], np.ndarray], names: Sequence[str] | None = None) -> list[SimSample]:
    """Visit each configuration: move, place the camera by the true mount, capture. ``move(q)``
    returns (T_base_flange true, reported) or also the joint readings where the arm settled."""
    check_mount(mount)
    out = []
    for k, q in enumerate(joint_configs):
        moved = move(np.asarray(q, np.float64))
        T_true, T_reported = moved[0], moved[1]
        T_base_cam = T_true @ T_mount_true if mount == "in-hand" else T_mount_true
        image = capture(T_base_cam)
        name = names[k] if names is not None else f"view_{k:02d}"
        out.append(SimSample(name, np.asarray(q).copy(), T_reported, image, T_true, T_base_cam, T_base_target_true(),
                             q_read=None if len(moved) < 3 else np.asarray(moved[2], np.float64).copy()))
    return out


def motion_blur(image: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """A linear motion streak of ``length_px`` along ``angle_rad``."""
    n = int(np.ceil(length_px)) | 1
    k = np.zeros((n, n), np.float32)
    c = n // 2
    for s in np.linspace(-0.5 * length_px, 0.5 * length_px, 4 * n):
        k[int(round(c + s * np.sin(angle_rad))), int(round(c + s * np.cos(angle_rad)))] += 1.0
    return cv2.filter2D(image, -1, k / k.sum())


@dataclass
class SimHandEyeData:
    """A simulated hand-eye session: calibration samples, check samples (point-to-point), the
    truth, and which samples were corrupted (name -> kind)."""

    cfg: SimCalibrationConfig
    samples: list[SimSample]
    checks: list[SimSample]
    T_mount_true: np.ndarray
    T_mount_nominal: np.ndarray
    T_target_true: np.ndarray  # in-hand T_base_target, to-hand T_flange_target
    K_true: Intrinsics
    dist_true: np.ndarray
    corrupted: dict[str, str] = field(default_factory=dict)
    plan: PosePlan | None = None


def nominal_mount(mount: Mount) -> np.ndarray:
    return NOMINAL_T_FLANGE_CAM.copy() if mount == "in-hand" else NOMINAL_T_BASE_CAM.copy()


def simulate_hand_eye(cfg: SimCalibrationConfig, rng: np.random.Generator, model: FR3Model | None = None,
                      T_mount_true: np.ndarray | None = None,
                      drive: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None) -> SimHandEyeData:
    """Plan, drive, capture (and corrupt) a hand-eye session. The true mount is the nominal one
    off by ``mount_error_m``/``_deg``, or ``T_mount_true`` when the caller (the assembly cycle)
    owns the truth. ``drive(q) -> (T_base_flange_true, T_base_flange_reported[, q_read])`` moves a real
    (simulated) arm there — the MuJoCo workcell of the cycle; by default the kinematic stand-in
    jumps there and reports its pose with ``robot_noise``."""
    model = model or FR3Model()
    K, dist = cfg.camera.intrinsics(), cfg.camera.dist()
    mount = cfg.mount
    T_nom = nominal_mount(mount)
    T_true = (offset_pose(T_nom, rng, cfg.mount_error_m, np.radians(cfg.mount_error_deg)) if T_mount_true is None
              else spatial.check_transform(T_mount_true, "T_mount_true"))
    if mount == "in-hand":
        T_target = table_target_pose(cfg.target, cfg.target_xy_m, cfg.target_yaw_deg, cfg.table_z_m)
        T_base_target_plan, T_flange_target_plan = T_target, None
    else:
        T_target = flange_target_pose(cfg.target, cfg.target_standoff_m)
        T_base_target_plan, T_flange_target_plan = None, T_target
    pcfg = cfg.poses.model_copy(update={"n_poses": cfg.poses.n_poses + cfg.n_check_views, "table_z_m": cfg.table_z_m})
    plan = plan_poses(model, cfg.target, T_base_target_plan, K, mount, T_nom, pcfg, rng,
                      T_flange_target=T_flange_target_plan)
    cell = KinematicCell(model, cfg.target, K, dist, cfg.render, mount, T_true, T_target, rng,
                         cfg.robot_noise_m, np.radians(cfg.robot_noise_deg))
    M = cfg.poses.n_poses
    n_bad = int(round(cfg.corrupt_fraction * M))
    bad = rng.choice(M, size=n_bad, replace=False) if n_bad else np.zeros(0, int)
    kinds = {int(i): cfg.corrupt_kinds[j % len(cfg.corrupt_kinds)] for j, i in enumerate(sorted(bad))}
    state = {"k": 0}

    def move(q):
        q_read = None
        if drive is None:
            T_t, T_r = cell.move(q)
        else:
            T_t, T_r, *rest = drive(q)
            q_read = rest[0] if rest else None
            cell.T_base_flange_true = T_t
        if kinds.get(state["k"]) == "robot_pose":  # the reported pose is off
            T_r = offset_pose(T_r, rng, rng.uniform(*cfg.corrupt_pose_m), np.radians(rng.uniform(*cfg.corrupt_pose_deg)))
        return (T_t, T_r) if q_read is None else (T_t, T_r, q_read)

    def capture(T_base_cam):
        k = state["k"]
        state["k"] += 1
        if kinds.get(k) == "motion":  # photographed while the arm still moves: displaced and streaked
            d = rng.uniform(*cfg.corrupt_pose_m)
            a = np.radians(rng.uniform(*cfg.corrupt_pose_deg))
            img = cell.capture(offset_pose(T_base_cam, rng, d, 0.5 * a))
            return motion_blur(img, rng.uniform(*cfg.motion_blur_px), rng.uniform(0, np.pi))
        return cell.capture(T_base_cam)

    names = [f"view_{k:02d}" for k in range(M)] + [f"check_{k:02d}" for k in range(cfg.n_check_views)]
    samples = capture_session(plan.q, move, capture, mount, T_true, cell.T_base_target_now, names)
    for k, kind in kinds.items():
        samples[k].corruption = kind
    return SimHandEyeData(cfg, samples[:M], samples[M:], T_true, T_nom, T_target, K, dist,
                          {samples[k].name: kind for k, kind in kinds.items()}, plan)


#: Views for intrinsics: closer (the target fills the image, distortion shows at the corners) and
#: more tilted (focal length and principal point decouple) than for hand-eye.
INTRINSICS_POSES = PosePlanConfig(n_poses=20, distance_m=(0.30, 0.50), tilt_deg=(15.0, 45.0), roll_deg=70.0,
                                  aim_jitter_m=0.02, off_axis=0.7, image_margin_px=3.0, max_incidence_deg=55.0,
                                  min_rotation_deg=10.0, n_candidates=1500)


def simulate_intrinsics(cfg: SimCalibrationConfig, rng: np.random.Generator, n_views: int = 20,
                        model: FR3Model | None = None) -> tuple[list[SimSample], Intrinsics, np.ndarray]:
    """Images for intrinsic calibration taken by the eye-in-hand camera of the kinematic cell (the
    arm moves the camera over the table target); returns the samples and the true K and lens."""
    model = model or FR3Model()
    K, dist = cfg.camera.intrinsics(), cfg.camera.dist()
    T_mount = offset_pose(NOMINAL_T_FLANGE_CAM, rng, cfg.mount_error_m, np.radians(cfg.mount_error_deg))
    T_target = table_target_pose(cfg.target, cfg.target_xy_m, cfg.target_yaw_deg, cfg.table_z_m)
    pcfg = INTRINSICS_POSES.model_copy(update={"n_poses": n_views, "table_z_m": cfg.table_z_m})
    plan = plan_poses(model, cfg.target, T_target, K, "in-hand", NOMINAL_T_FLANGE_CAM, pcfg, rng)
    cell = KinematicCell(model, cfg.target, K, dist, cfg.render, "in-hand", T_mount, T_target, rng)
    samples = capture_session(plan.q, cell.move, cell.capture, "in-hand", T_mount, cell.T_base_target_now)
    return samples, K, dist


def evaluate_against_truth(rep, data: SimHandEyeData) -> dict:
    """Simulation only: every method's X against the true mount (with and without filtering), the
    chosen one's, and the point-to-point error (seed 002 Fig. 15-16) on the check views — where the
    calibrated chain puts the target's points vs where they are."""
    from peghole.calibration import handeye as he
    from peghole.calibration.intrinsics import target_pose

    def err(X):
        t, r = he.mount_error(X, data.T_mount_true)
        return t * 1e3, float(np.degrees(r))

    out = {"methods": {}}
    for m, r in rep.methods.items():
        t0, r0 = err(r.solution.X)
        t1, r1 = err(r.filtered.X)
        out["methods"][m] = {"translation_error_mm": t0, "rotation_error_deg": r0,
                             "filtered_translation_error_mm": t1, "filtered_rotation_error_deg": r1}
    out["translation_error_mm"], out["rotation_error_deg"] = err(rep.result.X)
    out["nominal_translation_error_mm"], out["nominal_rotation_error_deg"] = err(data.T_mount_nominal)
    out["corrupted_samples"] = dict(data.corrupted)
    target = data.cfg.target
    P = target.object_points()
    Tbc, Tct, truth = [], [], []
    for s in data.checks:
        det = target.detect(s.image)
        if det is None:
            continue
        Tbc.append(rep.result.T_base_cam(s.T_base_flange))
        Tct.append(target_pose(det, rep.K, rep.dist)[0])
        truth.append(spatial.apply(s.T_base_target_true, det.object_points))
        P = det.object_points
    if Tbc:
        d = he.point_to_point_error(np.array(Tbc), np.array(Tct), P, np.array(truth))
        out["point_to_point_error_mm"] = {"mean": float(d.mean() * 1e3), "max": float(d.max() * 1e3),
                                          "views": len(Tbc)}
    return out


def calibrate_in_sim(cfg: SimCalibrationConfig, rng: np.random.Generator, *, he_cfg=None, K: np.ndarray | None = None,
                     dist: np.ndarray | None = None, model: FR3Model | None = None,
                     T_mount_true: np.ndarray | None = None, drive=None):
    """A whole simulated hand-eye calibration: simulate the session, detect, calibrate (intrinsics
    from the same images unless ``K``/``dist`` are given) and compare with the truth. Returns
    (``pipeline.HandEyeReport``, ``SimHandEyeData``, truth figures)."""
    from peghole.calibration.pipeline import HandEyeConfig, calibrate_hand_eye

    data = simulate_hand_eye(cfg, rng, model, T_mount_true, drive)
    dets = {s.name: cfg.target.detect(s.image) for s in data.samples}
    poses = {s.name: s.T_base_flange for s in data.samples}
    rep = calibrate_hand_eye(dets, poses, cfg.mount, image_size=(data.K_true.width, data.K_true.height), K=K,
                             dist=dist, cfg=he_cfg or HandEyeConfig())
    return rep, data, evaluate_against_truth(rep, data)
