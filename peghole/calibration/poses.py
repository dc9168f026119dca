"""Calibration pose plans: M robot poses that see the target from diverse directions, each one
reachable (FR3 inverse kinematics within the joint limits) and collision-free.

Candidates are drawn on a spherical cap: the line of sight tilted ``tilt_deg`` from the target's
normal in a random azimuth, at a distance in ``distance_m``, rolled about the optical axis.
They are ordered by greedy farthest-point sampling in orientation (so the first M carry the most
rotation diversity), then checked in that order:

* IK converges (CLIK pose task on the flange, posture in the null space) inside the joint limits
  with a margin;
* every link origin (link2..link7, flange, hand) and the camera stay ``clearance_m`` above the
  table; near the target they stay ``clearance_m`` in front of its plane (the camera is never
  inside or behind the target plane);
* the whole target projects into the image with ``image_margin_px`` to spare, seen from its
  front, not more obliquely than ``max_incidence_deg``;
* no link origin lies between the camera and the target inside the target's image (a coarse
  occlusion test on the arm's skeleton, padded by ``occlusion_pad_m``).

The resulting set is checked by ``handeye.check_rotation_diversity`` (degenerate sets are an
error that says why). Poses use the *nominal* mount; the true one differs by a few mm, which the
margins absorb.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.calibration.handeye import Mount, check_mount, check_rotation_diversity
from peghole.control.clik import PoseTask, PostureTask, solve_clik
from peghole.errors import CalibrationError
from peghole.robots.fr3 import Q_HOME, FR3Model
from peghole.sensors.camera import Intrinsics

LINK_FRAMES = ("link2", "link3", "link4", "link5", "link6", "link7", "flange", "hand")


class PosePlanConfig(BaseModel):
    """The spherical cap the calibration poses are drawn from, and the feasibility margins."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    n_poses: int = Field(20, ge=3, le=200)
    distance_m: tuple[float, float] = Field((0.38, 0.55), description="camera to target centre")
    tilt_deg: tuple[float, float] = Field((12.0, 38.0), description="line of sight vs the target normal")
    roll_deg: float = Field(50.0, ge=0.0, le=180.0, description="± roll about the optical axis")
    aim_jitter_m: float = Field(0.02, ge=0.0, description="the aim point moves this much around the centre")
    off_axis: float = Field(0.0, ge=0.0, le=1.0, description="the target centre lands anywhere within this "
                            "fraction of the half image (0: on the optical axis); covers the image corners")
    n_candidates: int = Field(400, ge=10)
    table_z_m: float = 0.0
    clearance_m: float = Field(0.04, ge=0.0)
    image_margin_px: float = Field(15.0, ge=0.0)
    max_incidence_deg: float = Field(50.0, gt=0.0, lt=89.0)
    joint_margin_rad: float = Field(0.05, ge=0.0)
    occlusion_pad_m: float = Field(0.06, ge=0.0)
    min_rotation_deg: float = Field(10.0, ge=0.0, description="diversity: largest rotation between two poses")


@dataclass
class PosePlan:
    """M feasible poses: joint configurations (M, 7) rad, flange poses and the nominal camera and
    target poses they give (M, 4, 4); ``rejected`` counts the candidates dropped, by reason."""

    q: np.ndarray
    T_base_flange: np.ndarray
    T_base_cam: np.ndarray
    T_base_target: np.ndarray
    rejected: dict[str, int] = field(default_factory=dict)


def solve_ik(model: FR3Model, T_base_flange: np.ndarray, q0: np.ndarray = Q_HOME, *, iterations: int = 60,
             tol_m: float = 1e-7, tol_rad: float = 1e-7, q_posture: np.ndarray = Q_HOME) -> np.ndarray | None:
    """Joint configuration (7,) putting the flange at ``T_base_flange``, by iterating the CLIK pose
    task (eq. 20, Gauss–Newton steps with damping) with a posture task in the null space;
    ``None`` when it does not converge."""
    q = np.array(q0, np.float64)
    task = PoseTask(T_base_flange, gain=np.full(6, 0.8), frame="flange")
    posture = PostureTask(q_posture, gain=0.1)
    for _ in range(iterations):
        e = task.error(model, q)
        if np.linalg.norm(e[:3]) < tol_m and np.linalg.norm(e[3:]) < tol_rad:
            return q
        q = q + solve_clik(model, q, [task], 1.0, damping=1e-3, posture=posture)
    return None


def _candidate_views(centre: np.ndarray, normal_out: np.ndarray, ref_x: np.ndarray, cfg: PosePlanConfig,
                     rng: np.random.Generator, n: int, K: Intrinsics | None = None) -> np.ndarray:
    """(n, 4, 4) camera poses looking at ``centre`` from the side ``normal_out`` points to, their x
    axis near ``ref_x`` up to the roll; with ``cfg.off_axis`` the centre is seen off the optical
    axis, at a random pixel."""
    T_ref = spatial.frame_from_axis(normal_out)
    out = []
    for _ in range(n):
        tilt = np.radians(rng.uniform(*cfg.tilt_deg))
        az = rng.uniform(0, 2 * np.pi)
        d = rng.uniform(*cfg.distance_m)
        v = spatial.rotate(T_ref, [np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        aim = centre + rng.uniform(-1, 1, 3) * cfg.aim_jitter_m
        eye = aim + d * v
        z = (aim - eye) / d
        x = ref_x - (ref_x @ z) * z
        if np.linalg.norm(x) < 1e-6:
            x = spatial.frame_from_axis(z)[:3, 0]
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z])
        R = R @ spatial.rotvec_to_matrix([0, 0, np.radians(rng.uniform(-cfg.roll_deg, cfg.roll_deg))])
        if cfg.off_axis > 0 and K is not None:  # turn the camera so the centre's ray passes pixel (u, v)
            u, v = rng.uniform(-cfg.off_axis, cfg.off_axis, 2) * [0.5 * K.width, 0.5 * K.height]
            ray = np.array([u / K.fx, v / K.fy, 1.0])
            R = R @ spatial.frame_from_axis(ray)[:3, :3].T
        out.append(spatial.transform_from(R, eye))
    return np.array(out)


def _farthest_rotation_order(T: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Greedy farthest-point order of poses by rotation angle plus position distance (m)."""
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    pos = T[:, :3, 3]
    n = len(T)
    order = [int(rng.integers(n))]
    dmin = np.full(n, np.inf)
    for _ in range(n - 1):
        last = order[-1]
        angle = 2.0 * np.arccos(np.clip(np.abs(quat @ quat[last]), 0.0, 1.0))
        dmin = np.minimum(dmin, angle + np.linalg.norm(pos - pos[last], axis=1))
        dmin[order] = -1.0
        order.append(int(np.argmax(dmin)))
    return np.array(order)


def plan_poses(model: FR3Model, target, T_base_target: np.ndarray | None, K: Intrinsics, mount: Mount,
               T_mount: np.ndarray, cfg: PosePlanConfig, rng: np.random.Generator, *,
               T_flange_target: np.ndarray | None = None) -> PosePlan:
    """M feasible calibration poses.

    ``in-hand``: the target lies still at ``T_base_target``; ``T_mount`` = nominal ``T_flange_cam``.
    ``to-hand``: the camera is fixed at ``T_mount`` = nominal ``T_base_cam``; the target rides on
    the flange at ``T_flange_target``; target poses are drawn in front of the camera.
    """
    check_mount(mount)
    obj = target.object_points()
    corners_t = _target_outline(target)
    centre_t = np.r_[0.5 * np.array(target.size_m), 0.0]  # every target's frame starts at a corner
    n_cand = max(cfg.n_candidates, 3 * cfg.n_poses)
    if mount == "in-hand":
        if T_base_target is None:
            raise CalibrationError("an eye-in-hand pose plan needs the target's pose T_base_target")
        centre = spatial.apply(T_base_target, centre_t[None])[0]
        normal_out = -T_base_target[:3, 2]  # the face looks against z (z points into the board)
        ref_x = spatial.rotate(model.fk(Q_HOME, "flange") @ T_mount, [1.0, 0.0, 0.0])
        T_base_cam_c = _candidate_views(centre, normal_out, ref_x, cfg, rng, n_cand, K)
        T_base_target_c = np.repeat(T_base_target[None], n_cand, axis=0)
        T_base_flange_c = T_base_cam_c @ spatial.invert(T_mount)
    else:
        if T_flange_target is None:
            raise CalibrationError("an eye-to-hand pose plan needs the target's mount T_flange_target")
        T_base_cam = T_mount
        # camera views of the target centre C (in C), turned around into target poses in front of the camera
        T_C_cam_c = _candidate_views(np.zeros(3), np.array([0.0, 0.0, -1.0]), np.array([1.0, 0.0, 0.0]),
                                cfg, rng, n_cand, K)
        # the views aim at the target centre C: T_base_target = T_base_cam T_cam_C T_C_target
        T_target_C = spatial.transform_from(p=centre_t)
        T_base_target_c = np.array([T_base_cam @ spatial.invert(Tc) @ spatial.invert(T_target_C) for Tc in T_C_cam_c])
        T_base_flange_c = T_base_target_c @ spatial.invert(T_flange_target)
        T_base_cam_c = np.repeat(T_base_cam[None], n_cand, axis=0)
    order = _farthest_rotation_order(T_base_flange_c, rng)
    rejected: dict[str, int] = {}
    chosen: list[int] = []
    qs: list[np.ndarray] = []
    lim = model.limits

    def reject(reason: str) -> None:
        rejected[reason] = rejected.get(reason, 0) + 1

    for k in order:
        if len(chosen) == cfg.n_poses:
            break
        T_cam_target = spatial.invert(T_base_cam_c[k]) @ T_base_target_c[k]
        reason = _view_problem(T_cam_target, obj, corners_t, K, cfg)
        if reason:
            reject(reason)
            continue
        q0 = qs[-1] if qs else Q_HOME
        q = solve_ik(model, T_base_flange_c[k], q0)
        if q is None and qs:
            q = solve_ik(model, T_base_flange_c[k], Q_HOME)
        if q is None:
            reject("unreachable (IK did not converge)")
            continue
        if not lim.within(q, cfg.joint_margin_rad):
            reject("joint limit")
            continue
        reason = _collision(model, q, T_base_cam_c[k], T_base_target_c[k], corners_t, K, mount, cfg)
        if reason:
            reject(reason)
            continue
        chosen.append(int(k))
        qs.append(q)
    if len(chosen) < cfg.n_poses:
        raise CalibrationError(
            f"only {len(chosen)} of {cfg.n_poses} calibration poses are feasible out of {n_cand} candidates "
            f"(rejected: {rejected}); move the target closer to the robot, widen distance_m/tilt_deg or "
            "ask for fewer poses")
    idx = np.array(chosen)
    plan = PosePlan(np.array(qs), T_base_flange_c[idx], T_base_cam_c[idx], T_base_target_c[idx], rejected)
    check_rotation_diversity(plan.T_base_flange, min_angle_deg=cfg.min_rotation_deg)
    return plan


def _target_outline(target) -> np.ndarray:
    """(4, 3) corners of the target's printed area (target frame)."""
    w, h = target.size_m
    if target.kind == "circle_grid":
        m = 0.5 * target.pitch_m
        return np.array([[-m, -m, 0], [w + m, -m, 0], [w + m, h + m, 0], [-m, h + m, 0]])
    return np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]], float)


def _view_problem(T_cam_target: np.ndarray, obj: np.ndarray, outline: np.ndarray, K: Intrinsics,
                  cfg: PosePlanConfig) -> str:
    """'' when the whole target is in the image, seen from the front, not too obliquely."""
    p = spatial.apply(T_cam_target, np.vstack([obj, outline]))
    if np.any(p[:, 2] < 0.05):
        return "target behind the camera"
    if T_cam_target[:3, 2] @ T_cam_target[:3, 3] <= 0:
        return "target seen from behind"
    los = T_cam_target[:3, 3] / np.linalg.norm(T_cam_target[:3, 3])
    if np.degrees(np.arccos(np.clip(T_cam_target[:3, 2] @ los, -1, 1))) > cfg.max_incidence_deg:
        return "target seen too obliquely"
    uv = K.project(p)
    m = cfg.image_margin_px
    if np.any(uv[:, 0] < m) or np.any(uv[:, 0] > K.width - 1 - m) or np.any(uv[:, 1] < m) or \
            np.any(uv[:, 1] > K.height - 1 - m):
        return "target not fully in the image"
    return ""


def _collision(model: FR3Model, q: np.ndarray, T_base_cam: np.ndarray, T_base_target: np.ndarray,
               outline_t: np.ndarray, K: Intrinsics, mount: str, cfg: PosePlanConfig) -> str:
    """'' when the arm skeleton clears the table, the target plane and the line of sight."""
    pts = {f: model.fk(q, f)[:3, 3] for f in LINK_FRAMES}
    if mount == "in-hand":
        pts["camera"] = T_base_cam[:3, 3]
    else:  # the hand's fingertips swing low when the carried target faces the camera
        pts["hand_tcp"] = model.fk(q, "hand_tcp")[:3, 3]
    outline_b = spatial.apply(T_base_target, outline_t)
    if mount == "to-hand":  # the carried target too
        pts.update({f"target corner {i}": c for i, c in enumerate(outline_b)})
    low = min(pts, key=lambda f: pts[f][2])
    if pts[low][2] < cfg.table_z_m + cfg.clearance_m:
        return f"below the table clearance ({low.split(' ')[0]})"
    # eye-in-hand, the target plane: near the board, everything on its front side (eye-to-hand the
    # arm is behind the board it carries; only the occlusion test applies)
    T_target_base = spatial.invert(T_base_target)
    w = outline_t[:, :2].max(axis=0)
    lo = outline_t[:, :2].min(axis=0)
    carried = ("flange", "hand", "link7") if mount == "to-hand" else ()
    for f, p in pts.items():
        if mount == "to-hand":
            break
        pt = spatial.apply(T_target_base, p[None])[0]
        near = np.all(pt[:2] > lo - 0.05) and np.all(pt[:2] < w + 0.05)
        if near and -pt[2] < cfg.clearance_m:  # front side = negative z (z points into the board)
            return f"{f} inside or behind the target plane"
    # coarse occlusion: a link origin between the camera and the target, inside the target's image
    T_cam_base = spatial.invert(T_base_cam)
    oc = spatial.apply(T_cam_base, outline_b)
    depth = float(oc[:, 2].min())
    uv_o = K.project(oc)
    for f, p in pts.items():
        if f == "camera" or f in carried or f.startswith("target"):
            continue
        pc = spatial.apply(T_cam_base, p[None])[0]
        if not 0.02 < pc[2] < depth:
            continue
        pad_px = cfg.occlusion_pad_m * K.fx / pc[2]
        uv = K.project(pc[None])[0]
        if (uv_o[:, 0].min() - pad_px < uv[0] < uv_o[:, 0].max() + pad_px
                and uv_o[:, 1].min() - pad_px < uv[1] < uv_o[:, 1].max() + pad_px):
            return f"{f} occludes the target"
    return ""
