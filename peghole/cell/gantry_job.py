"""The 2D vision gantry cell of seed 001: calibrate, learn templates, find, pick, insert.

One trial (``run_gantry``), a pure function of its config and seed:

1. both cameras are calibrated on rendered chessboard views (``calibration.render`` +
   ``calibration.intrinsics``: k1, k2, k3 and the principal point), and placed in the table
   frame by one more view of the board lying on the table (top camera) or standing on it (side
   camera) at a known gantry position (``calibration.intrinsics.target_pose``);
2. templates are learned from three images of a reference layout (one of each peg and hole at
   yaw 0, three brightnesses) and fused (``perception.template``);
3. the trial's scene is rendered by both cameras (ray cast, ``sensors.shaded``); the top image is
   undistorted with the calibrated model and every template is matched over 360°;
4. a peg's (u, v) becomes a table point by intersecting its ray with the plane of the peg's top
   face, whose height the side camera measures (the silhouette's top edge along the peg's
   vertical line); a hole's with the plane of its entry;
5. the gantry runs seed 001's steps (i)-(v) for each peg through the logging pulse driver,
   which the MuJoCo gantry executes; the insertion is judged from MuJoCo's state (the peg's
   tip depth in its hole).

Calibration and templates depend only on the cell (not on the trial), so they are cached per
process. Lengths are metres inside; the report is in mm and degrees.
"""

from __future__ import annotations

import json
import time
from functools import lru_cache
from pathlib import Path
from typing import Annotated, Literal, Optional

import cv2
import numpy as np
import typer
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.calibration.intrinsics import IntrinsicsConfig, calibrate_intrinsics, target_pose
from peghole.calibration.render import render_target
from peghole.sensors.optics import RenderConfig
from peghole.calibration.targets import ChessboardTarget
from peghole.cell.gantry_refine import prepare_views, refine_by_render
from peghole.errors import CalibrationError, ConfigError, PegholeError
from peghole.perception.template import (Match, MatchConfig, Template, TemplateNotFound, learn_template, match_all,
                                         match_template, recentre)
from peghole.robots.gantry import Gantry, GantryKinematicsConfig, LoggingDriver, PegTask, SequenceConfig, pick_and_insert
from peghole.sensors.camera import Intrinsics
from peghole.sensors.shaded import Camera, ShadingConfig, render_shaded
from peghole.sim.gantry import SYMMETRY, GantryScene, GantrySceneConfig, GantrySim, ObjectPose


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CellCameraConfig(_Cfg):
    """A true camera of the cell (what calibration has to find)."""

    width: int = 640
    height: int = 480
    f_px: float = 1160.0
    principal_offset_px: tuple[float, float] = Field((2.8, -1.9), description="principal point minus the image centre")
    dist: tuple[float, float, float, float, float] = (-0.12, 0.08, 0.0, 0.0, -0.02)
    eye_m: tuple[float, float, float] = (0.20, 0.16, 0.60)
    look_at_m: tuple[float, float, float] = (0.2005, 0.1604, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)

    def camera(self) -> Camera:
        K = Intrinsics(self.width, self.height, self.f_px, self.f_px, 0.5 * self.width - 0.5 + self.principal_offset_px[0],
                       0.5 * self.height - 0.5 + self.principal_offset_px[1])
        return Camera(K, np.array(self.dist), spatial.look_at(self.eye_m, self.look_at_m, self.up))


def _side_default() -> CellCameraConfig:
    return CellCameraConfig(f_px=560.0, principal_offset_px=(-1.5, 2.2), dist=(-0.08, 0.03, 0.0, 0.0, 0.0),
                            eye_m=(0.20, -0.22, 0.030), look_at_m=(0.20, 0.16, 0.029), up=(0.0, 0.0, 1.0))


class GantryCellConfig(_Cfg):
    """Everything one gantry trial depends on."""

    seed: int = 0
    scene: GantrySceneConfig = GantrySceneConfig()
    kinematics: GantryKinematicsConfig = GantryKinematicsConfig()
    sequence: SequenceConfig = SequenceConfig()
    shading: ShadingConfig = ShadingConfig()
    match: MatchConfig = MatchConfig()
    top: CellCameraConfig = CellCameraConfig()
    side: CellCameraConfig = Field(default_factory=_side_default)
    calib_views: int = Field(12, ge=5)
    calib_seed: int = 12345
    template_half_px: int = Field(34, ge=8)
    template_views: int = Field(9, ge=1, description="renders fused into each template (sub-pixel jitter)")
    template_turn_views: int = Field(3, ge=0, description="renders turned by half a period that put the template's "
                                     "centre on the object's centre of rotation (0: off)")
    use_side_height: bool = True
    renderer: Literal["raycast", "mujoco"] = Field("raycast", description="the cameras' images: ray cast and shaded "
                                                   "(every machine, CI) or MuJoCo's OpenGL renderer (needs EGL)")
    refine: Literal["render", "none"] = Field("render", description="render: matches corrected against a view of "
                                              "the object rendered at its pose (cell/gantry_refine.py); none: NCC only")
    refine_supersample: int = Field(4, ge=1, le=8, description="samples per pixel side at the rendered view's edges")
    refine_passes: int = Field(2, ge=1, description="renders per object at most (again after a large correction)")
    refine_again_px: float = Field(0.6, ge=0, description="a first correction larger than this renders again")
    refine_again_deg: float = Field(0.6, ge=0, description="(the second pass turned a keyed peg by up to 0.27° "
                                    "after first turns of 0.9-1.6°; 0.11° after 0.45°)")
    refine_objects: tuple[str, ...] = Field(("peg_round", "peg_hex", "hole_hex", "peg_keyed", "hole_keyed"),
                                            description="objects refined (~5 ms each; a round part in translation "
                                            "only): a square part's NCC pose is already within 0.22° and 0.27 px, "
                                            "a round hole's within 0.2 px; a round peg's lit wall pulled it 0.3 px")
    missing: tuple[str, ...] = Field((), description="object names left out of the scene (tests: 'not found')")


# ---------------------------------------------------------------- calibration

def _board() -> ChessboardTarget:
    return ChessboardTarget(cols=9, rows=6, square_m=0.02)


def _intrinsic_views(cam: Camera, board: ChessboardTarget, rng: np.random.Generator, n: int, dist_m: tuple[float, float]):
    """``n`` random board poses (camera frame) with the whole board in the image, 10 px inside
    its border, as an operator takes them (drawn poses with a corner outside are skipped)."""
    size = np.array([(board.cols + 1) * board.square_m, (board.rows + 1) * board.square_m, 0.0])
    corners = np.array([[0, 0, 0], [size[0], 0, 0], [0, size[1], 0], [size[0], size[1], 0]])
    cam0 = Camera(cam.K, cam.dist, np.eye(4))
    kept = 0
    for _ in range(50 * n):
        d = rng.uniform(*dist_m)
        tilt = spatial.rotvec_to_matrix(np.r_[rng.uniform(-0.6, 0.6, 2), rng.uniform(-0.4, 0.4)])
        off = np.array([rng.uniform(-0.25, 0.25) * d * cam.K.width / cam.K.fx,
                        rng.uniform(-0.25, 0.25) * d * cam.K.height / cam.K.fy, d])
        T = spatial.transform_from(tilt, off - tilt @ (0.5 * size))
        uv = cam0.project(spatial.apply(T, corners))
        if np.all((uv >= 10) & (uv <= [cam.K.width - 11, cam.K.height - 11])):
            kept += 1
            yield T
            if kept == n:
                return
    raise CalibrationError(f"drew no {n} board poses inside the image at {dist_m} m; move the board closer or farther")


def calibrate_cell_camera(cam_true: Camera, T_world_board: np.ndarray, n_views: int, rng: np.random.Generator,
                          dist_m: tuple[float, float]) -> tuple[Camera, dict]:
    """Intrinsics (k1, k2, k3, principal point) from ``n_views`` rendered board views, then the
    pose from one view of the board at ``T_world_board``. Returns the calibrated camera and a
    summary (RMS px, board-point error in the world, mm)."""
    board = _board()
    tex = board.texture(6000.0)
    rcfg = RenderConfig()
    dets, images = {}, {}
    for i, T_cam_board in enumerate(_intrinsic_views(cam_true, board, rng, n_views, dist_m)):
        img = render_target(tex, T_cam_board, cam_true.K, cam_true.dist, rcfg, rng)
        dets[f"v{i}"] = board.detect(img)
    res = calibrate_intrinsics(dets, (cam_true.K.width, cam_true.K.height), IntrinsicsConfig(distortion="k1k2k3"))
    T_cam_board_true = spatial.invert(cam_true.T_world_cam) @ T_world_board
    img = render_target(tex, T_cam_board_true, cam_true.K, cam_true.dist, rcfg, rng)
    det = board.detect(img)
    if det is None:
        raise CalibrationError("the board placed in the cell is not seen by the camera; move it into the view")
    T_cam_board, rms = target_pose(det, res.K, res.dist)
    T_world_cam = T_world_board @ spatial.invert(T_cam_board)
    cam = Camera(res.intrinsics, res.dist, T_world_cam)
    # world error of the grid model: board points re-projected to the board plane vs truth
    obj_w = spatial.apply(T_world_board, board.object_points())
    uv = cam_true.project(obj_w)
    back = pixels_to_plane(cam, uv, T_world_board)
    err = np.linalg.norm(back - obj_w, axis=1)
    return cam, {"rms_px": res.rms_px, "pose_rms_px": rms, "plane_error_mm_mean": 1e3 * err.mean(),
                 "plane_error_mm_max": 1e3 * err.max(), "dist": res.dist.tolist(),
                 "K": [res.intrinsics.fx, res.intrinsics.fy, res.intrinsics.cx, res.intrinsics.cy]}


def pixels_to_plane(cam: Camera, uv_distorted: np.ndarray, T_world_plane: np.ndarray) -> np.ndarray:
    """(N, 2) distorted pixels -> (N, 3) world points on the plane z = 0 of ``T_world_plane``."""
    xn = cv2.undistortPoints(np.asarray(uv_distorted, np.float64).reshape(-1, 1, 2), cam.K.K, cam.dist).reshape(-1, 2)
    return _rays_to_plane(cam, xn, T_world_plane)


def ideal_pixels_to_plane(cam: Camera, uv_ideal: np.ndarray, T_world_plane: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of the undistorted image -> (N, 3) world points on the plane."""
    uv = np.asarray(uv_ideal, np.float64).reshape(-1, 2)
    xn = np.column_stack([(uv[:, 0] - cam.K.cx) / cam.K.fx, (uv[:, 1] - cam.K.cy) / cam.K.fy])
    return _rays_to_plane(cam, xn, T_world_plane)


def _rays_to_plane(cam: Camera, xn: np.ndarray, T_world_plane: np.ndarray) -> np.ndarray:
    d = np.column_stack([xn, np.ones(len(xn))]) @ cam.T_world_cam[:3, :3].T
    o = cam.T_world_cam[:3, 3]
    n, p0 = T_world_plane[:3, 2], T_world_plane[:3, 3]
    t = ((p0 - o) @ n) / (d @ n)
    return o + t[:, None] * d


def _plane_z(z: float) -> np.ndarray:
    return spatial.transform_from(None, [0.0, 0.0, z])


@lru_cache(maxsize=4)
def _calibrated_cell(cfg_json: str) -> tuple[Camera, Camera, dict]:
    cfg = GantryCellConfig.model_validate_json(cfg_json)
    rng = np.random.default_rng(cfg.calib_seed)
    board = _board()
    size = np.array([(board.cols + 1) * board.square_m, (board.rows + 1) * board.square_m])
    # top: the board flat on the table, centred under the camera, board z into the table
    T_wb_top = spatial.transform_from(np.diag([1.0, -1.0, -1.0]), [0.2 - 0.5 * size[0], 0.16 + 0.5 * size[1], 0.0])
    top, top_info = calibrate_cell_camera(cfg.top.camera(), T_wb_top, cfg.calib_views, rng, (0.35, 0.6))
    # side: the board standing on the table at y = 0.16, facing the side camera (board z = +y)
    R_side = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    T_wb_side = spatial.transform_from(R_side, [0.2 - 0.5 * size[0], 0.16, 0.03 + 0.5 * size[1]])
    side, side_info = calibrate_cell_camera(cfg.side.camera(), T_wb_side, cfg.calib_views, rng, (0.25, 0.45))
    return top, side, {"top": top_info, "side": side_info}


# ---------------------------------------------------------------- templates

@lru_cache(maxsize=8)
def _undistort_maps(K: tuple, dist: tuple, size: tuple[int, int]):
    Km = np.array(K, np.float64).reshape(3, 3)
    return cv2.initUndistortRectifyMap(Km, np.array(dist), None, Km, size, cv2.CV_32FC1)


def _undistort(img: np.ndarray, cam: Camera) -> np.ndarray:
    """The image as an ideal pinhole would see it (maps computed once per camera)."""
    m1, m2 = _undistort_maps(tuple(np.asarray(cam.K.K, float).ravel()), tuple(np.asarray(cam.dist, float).ravel()),
                             (cam.K.width, cam.K.height))
    return cv2.remap(img, m1, m2, cv2.INTER_LINEAR)


def _sim(scene: GantryScene, cfg: "GantryCellConfig", settle_s: float = 0.3) -> GantrySim:
    """The MuJoCo gantry of a scene; with ``renderer="mujoco"`` its model carries the cameras."""
    rig = None
    if cfg.renderer == "mujoco":
        from peghole.sensors.mujoco_gray import rig as mujoco_rig

        rig = mujoco_rig({"top": cfg.top.camera(), "side": cfg.side.camera()}, cfg.shading)
    return GantrySim(scene, cfg.kinematics, settle_s=settle_s, rig=rig)


def _render(sim: GantrySim, which: str, cfg: "GantryCellConfig", rng: np.random.Generator,
            shading: ShadingConfig | None = None, roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """The true ``which`` camera's (top, side) uint8 image of the sim's scene (zero outside ``roi``)."""
    cam = (cfg.top if which == "top" else cfg.side).camera()
    sh = shading or cfg.shading
    if cfg.renderer == "raycast":
        if roi is None:
            return render_shaded(sim.geoms_for_render(), cam, sh, rng)
        img = np.zeros((cam.K.height, cam.K.width), np.uint8)
        img[roi[1]:roi[3], roi[0]:roi[2]] = render_shaded(sim.geoms_for_render(), cam, sh, rng, roi)
        return img
    from peghole.sensors.mujoco_gray import MujocoGrayCamera

    r = MujocoGrayCamera(sim.model)
    try:
        img = r.render(sim.data, which, cam, sh, rng)
    finally:
        r.close()
    if roi is not None:
        out = np.zeros_like(img)
        out[roi[1]:roi[3], roi[0]:roi[2]] = img[roi[1]:roi[3], roi[0]:roi[2]]
        img = out
    return img


def _face_z(name: str, sc: GantrySceneConfig) -> float:
    """Height of the face the top camera matches: a peg's top, a hole's entry."""
    return sc.peg_length_m if name.startswith("peg_") else sc.hole_depth_m


def table_pose(top_cal: Camera, m: Match, template: Template, z: float) -> tuple[np.ndarray, float]:
    """(x, y) and yaw on the plane at height ``z`` of a match in the undistorted top image."""
    d = m.direction_img(template)
    uv = np.array([m.centre_px, m.centre_px + 8.0 * np.array([np.cos(d), np.sin(d)])])
    w = ideal_pixels_to_plane(top_cal, uv, _plane_z(z))
    return w[0, :2], float(np.arctan2(*(w[1] - w[0])[:2][::-1]))


@lru_cache(maxsize=4)
def _templates(cfg_json: str) -> dict[str, Template]:
    """One fused template per object, learned from ``template_views`` renders of the object alone
    at yaw 0 on the optical axis (its centre on the principal point's ray), each with its own
    brightness and noise draw, so that no side wall (peg) or inner wall (hole) is baked in."""
    cfg = GantryCellConfig.model_validate_json(cfg_json)
    top_cal, _, _ = _calibrated_cell(cfg_json)
    sc = cfg.scene
    rng = np.random.default_rng(cfg.calib_seed + 1)
    r = int(np.ceil(cfg.template_half_px * np.sqrt(2.0))) + 12
    cx, cy = top_cal.K.cx, top_cal.K.cy
    roi = (int(cx) - r, int(cy) - r, int(cx) + r + 1, int(cy) + r + 1)
    shading = cfg.shading.model_copy(update={"supersample": 4})
    out = {}
    for kind in ("peg", "hole"):
        for s in sc.shapes:
            name = f"{kind}_{s}"
            z = _face_z(name, sc)
            xy_c = ideal_pixels_to_plane(top_cal, np.array([[cx, cy]]), _plane_z(z))[0, :2]
            images, centres = [], []
            for k in range(cfg.template_views):
                # sub-pixel jitter on a grid over one pixel, so the renderer's edge quantisation
                # (super-samples) averages out instead of biasing the template's centre
                jit = (np.array([k % 3, (k // 3) % 3]) / 3.0 + rng.uniform(0, 1 / 3.0, 2) - 0.5) / top_cal.K.fx * (
                    top_cal.T_world_cam[2, 3] - z)
                o = ObjectPose(name, s, kind, xy_c + jit, 0.0)
                sim = _sim(GantryScene(sc, [o] if kind == "peg" else [], [o] if kind == "hole" else []), cfg, 0.0)
                images.append(_undistort(_render(sim, "top", cfg, rng, shading, roi), top_cal))
                centres.append(top_cal.project_ideal(np.array([[o.xy[0], o.xy[1], z]]))[0])
            p = np.array([[xy_c[0], xy_c[1], z], [xy_c[0] + 0.005, xy_c[1], z]])
            uv = top_cal.project_ideal(p)
            a0 = float(np.arctan2(*(uv[1] - uv[0])[::-1]))
            period = 360.0 / SYMMETRY[s] if SYMMETRY[s] else 0.0
            t = learn_template(name, images, centres, cfg.template_half_px, period, a0)
            if period > 0 and cfg.template_turn_views > 0:
                # the object turned by half a period (180° keyed, 45° square, 30° hex): where the
                # turned template finds it says how far the template's centre is off its centre
                # of rotation (the calibrated camera's projection at the face's height is ~0.13 px
                # off the true one, and a turned template would carry that offset round)
                t.warm(cfg.match)
                offs, angs = [], []
                for k in range(cfg.template_turn_views):
                    jit = (rng.uniform(-0.5, 0.5, 2)) / top_cal.K.fx * (top_cal.T_world_cam[2, 3] - z)
                    o = ObjectPose(name, s, kind, xy_c + jit, np.radians(0.5 * period))
                    sim = _sim(GantryScene(sc, [o] if kind == "peg" else [], [o] if kind == "hole" else []), cfg, 0.0)
                    m = match_template(_undistort(_render(sim, "top", cfg, rng, shading, roi), top_cal), t, cfg.match)
                    offs.append(m.centre_px - top_cal.project_ideal(np.array([[o.xy[0], o.xy[1], z]]))[0])
                    angs.append(m.angle_deg)
                t = recentre(t, np.mean(offs, axis=0), float(np.mean(angs)))
            t.warm(cfg.match)
            out[name] = t
    return out


# ---------------------------------------------------------------- vision

def side_height(side: Camera, img_side: np.ndarray, xy: np.ndarray, apothem: float,
                z_range=(0.004, 0.07)) -> float | None:
    """Height (m) of the top of the object standing at table point ``xy``: the top edge of its
    silhouette along the vertical line through its front face, in the side image (sub-sample)."""
    y_front = xy[1] - apothem * np.sign(xy[1] - side.T_world_cam[1, 3])
    zs = np.linspace(*z_range, 300)
    uv = side.project(np.column_stack([np.full_like(zs, xy[0]), np.full_like(zs, y_front), zs]))
    prof = cv2.remap(img_side.astype(np.float32), uv[:, 0].astype(np.float32).reshape(1, -1),
                     uv[:, 1].astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR).ravel()
    fg = np.median(prof[(zs > 0.018) & (zs < 0.028)])
    bg = np.median(prof[zs > 0.06])
    if abs(fg - bg) < 10:
        return None
    mid = 0.5 * (fg + bg)
    above = (prof - mid) * np.sign(fg - bg) > 0
    idx = np.nonzero(above)[0]
    if len(idx) == 0 or idx[-1] == len(zs) - 1:
        return None
    i = idx[-1]
    f = (prof[i] - mid) / (prof[i] - prof[i + 1])
    return float(zs[i] + f * (zs[i + 1] - zs[i]))


def hidden_in_side(side: Camera, xy: np.ndarray, others_xy: list[np.ndarray], sc: GantrySceneConfig) -> bool:
    """Whether another peg (found by the top camera at ``others_xy``) stands nearer to the side
    camera and overlaps this peg's columns in the side image: its top edge, seen from below the
    pegs' tops, is higher in the image than this peg's and would read as a taller peg (1-2.3 mm
    over 50 trials, 0.2-0.37 mm of table error through the top camera's ray)."""
    r = sc.peg_apothem_m + sc.key_protrusion_m
    eye = side.T_world_cam[:3, 3]

    def columns(p):
        u = side.project(np.array([[p[0] - r, p[1], sc.peg_length_m], [p[0] + r, p[1], sc.peg_length_m]]))[:, 0]
        return min(u), max(u)

    a0, a1 = columns(xy)
    d = np.linalg.norm(np.asarray(xy) - eye[:2])
    for q in others_xy:
        b0, b1 = columns(q)
        if np.linalg.norm(np.asarray(q) - eye[:2]) < d and b0 < a1 and a0 < b1:
            return True
    return False


def _angle_err_deg(est: float, true: float, symmetry: int) -> float:
    if symmetry == 0:
        return 0.0
    p = 2 * np.pi / symmetry
    return float(np.degrees(abs((est - true + 0.5 * p) % p - 0.5 * p)))


def find_objects(und: np.ndarray, templates: dict[str, Template], top_cal: Camera, cfg: GantryCellConfig,
                 refined: list[str]) -> dict[str, Match | TemplateNotFound]:
    """The cell's vision on the undistorted top image: the NCC search over 360° for every
    template, then the objects ``refined`` corrected against views rendered at their poses."""
    matches = match_all(und, list(templates.values()), cfg.match, coarse=refined)
    und_f = und.astype(np.float32) if refined else None
    view_shading = cfg.shading.model_copy(update={"supersample": cfg.refine_supersample})
    for name in refined:
        m = matches[name]
        t, z = templates[name], _face_z(name, cfg.scene)
        for _ in range(cfg.refine_passes if isinstance(m, Match) else 0):
            xy, yaw = table_pose(top_cal, m, t, z)
            r = refine_by_render(und_f, m, name, xy, yaw, z, top_cal, cfg.scene, view_shading, t.half, t.period_deg)
            if r is None:
                break
            # a view rendered where the object is not shows its walls from a slightly other side:
            # after a large correction the next pass renders it again at the corrected pose
            P = t.period_deg or 360.0
            moved = np.linalg.norm(r.centre_px - m.centre_px) > cfg.refine_again_px or \
                abs((r.angle_deg - m.angle_deg + 0.5 * P) % P - 0.5 * P) > cfg.refine_again_deg
            matches[name] = m = r
            if not moved:
                break
    return matches


def refined_names(cfg: GantryCellConfig, templates: dict[str, Template]) -> list[str]:
    """The objects the render-and-compare stage refines (their models built here, once)."""
    names = [n for n in templates if n in cfg.refine_objects] if cfg.refine == "render" else []
    prepare_views(cfg.scene, names)
    return names


def run_gantry(cfg: GantryCellConfig = GantryCellConfig()) -> dict:
    """One trial of the cell; returns the report (mm, degrees, pulses)."""
    t_start = time.perf_counter()
    cfg_cell = cfg.model_copy(update={"seed": 0, "missing": ()}).model_dump_json()
    top_cal, side_cal, cal_info = _calibrated_cell(cfg_cell)
    templates = _templates(cfg_cell)
    rng = np.random.default_rng(cfg.seed)
    sc = cfg.scene
    scene = GantryScene.random(sc, rng)
    full_scene = scene
    if cfg.missing:
        scene = GantryScene(sc, [p for p in scene.pegs if p.name not in cfg.missing],
                            [h for h in scene.holes if h.name not in cfg.missing])
    sim = _sim(scene, cfg)
    refined = refined_names(cfg, templates)  # the parts' models, built once per cell like the templates
    img_top = _render(sim, "top", cfg, rng)
    img_side = _render(sim, "side", cfg, rng)
    t0, c0 = time.perf_counter(), time.process_time()
    und = _undistort(img_top, top_cal)
    matches = find_objects(und, templates, top_cal, cfg, refined)
    t_match, c_match = time.perf_counter() - t0, time.process_time() - c0
    truth = {o.name: o for o in full_scene.pegs + full_scene.holes}
    est: dict[str, dict] = {}
    pegs_xy = {n: ideal_pixels_to_plane(top_cal, m.centre_px, _plane_z(_face_z(n, sc)))[0, :2]
               for n, m in matches.items() if n.startswith("peg_") and isinstance(m, Match)}
    for name, m in matches.items():
        o = truth[name]
        if isinstance(m, TemplateNotFound):
            est[name] = {"found": False, "best_score": m.best_score, "reason": str(m)}
            continue
        z, z_source = _face_z(name, sc), "model"
        if name in pegs_xy and cfg.use_side_height:
            xy0 = pegs_xy[name]
            others = [p for n, p in pegs_xy.items() if n != name]
            h = None if hidden_in_side(side_cal, xy0, others, sc) else side_height(side_cal, img_side, xy0, sc.peg_apothem_m)
            if h is not None and abs(h - z) < 0.01:
                z, z_source = h, "side camera"
        xy, yaw = table_pose(top_cal, m, templates[name], z)
        est[name] = {"found": True, "xy": xy, "z": z, "z_source": z_source, "yaw": yaw, "score": m.score,
                     "uv": m.centre_px, "px_error": float(np.linalg.norm(m.centre_px - cfg_true_uv(cfg, o, sc)))}
    driver = LoggingDriver(sink=sim)
    gantry = Gantry(driver, cfg.kinematics)
    objects, per_peg = [], []
    for s in sc.shapes:
        pn, hn = f"peg_{s}", f"hole_{s}"
        ep, eh = est[pn], est[hn]
        entry = {"shape": s, "inserted": False, "pulses": None, "error": None}
        if ep["found"] and eh["found"]:
            n0 = len(driver.log)
            task = PegTask(pn, SYMMETRY[s], ep["xy"], ep["yaw"], ep["z"], eh["xy"], eh["yaw"])
            try:
                sent = pick_and_insert(gantry, task, cfg.sequence)
                depth, lateral = sim.insertion_depth(pn, truth[hn])
                entry.update(inserted=bool(depth > 0.8 * sc.hole_depth_m and lateral < 0.002),
                             depth_mm=1e3 * depth, pulses=sent,
                             commands=len(driver.log) - n0)
            except PegholeError as e:
                entry["error"] = str(e)
        else:
            entry["error"] = "not found: " + "; ".join(est[n]["reason"] for n in (pn, hn) if not est[n]["found"])
        per_peg.append(entry)
        for n in (pn, hn):
            o, e = truth[n], est[n]
            row = {"name": n, "found": e["found"], "inserted": entry["inserted"]}
            if e["found"]:
                row.update(true_xy_mm=(1e3 * o.xy).round(3).tolist(), detected_xy_mm=(1e3 * e["xy"]).round(3).tolist(),
                           position_error_mm=float(1e3 * np.linalg.norm(e["xy"] - o.xy)),
                           true_angle_deg=float(np.degrees(o.yaw) % 360), detected_angle_deg=float(np.degrees(e["yaw"]) % 360),
                           angle_error_deg=_angle_err_deg(e["yaw"], o.yaw, SYMMETRY[o.shape]),
                           angle_defined=SYMMETRY[o.shape] != 0, px_error=e["px_error"], score=e["score"],
                           height_mm=1e3 * e["z"], height_from=e["z_source"])
            else:
                row.update(position_error_mm=None, angle_error_deg=None, best_score=e["best_score"])
            objects.append(row)
    return {"seed": cfg.seed, "objects": objects, "pegs": per_peg, "pulse_totals": driver.pulse_totals(),
            "n_commands": len(driver.log), "match_time_s": t_match, "match_cpu_s": c_match, "calibration": cal_info,
            "sim_steps": sim.steps, "wall_s": time.perf_counter() - t_start}


def cfg_true_uv(cfg: GantryCellConfig, o: ObjectPose, sc: GantrySceneConfig) -> np.ndarray:
    """Where the object's centre truly lies in the undistorted top image (true camera, ideal pinhole)."""
    return cfg.top.camera().project_ideal(np.array([[o.xy[0], o.xy[1], _face_z(o.name, sc)]]))[0]


def format_report(rep: dict) -> str:
    lines = [f"gantry cell, seed {rep['seed']}: matching {1e3 * rep['match_time_s']:.0f} ms for "
             f"{sum(o['found'] for o in rep['objects'])}/{len(rep['objects'])} objects"]
    lines.append(f"{'object':12s} {'true x,y mm':>18s} {'found x,y mm':>18s} {'err mm':>7s} {'true °':>7s} "
                 f"{'found °':>7s} {'err °':>6s} {'inserted':>8s}")
    for o in rep["objects"]:
        if o["found"]:
            lines.append(f"{o['name']:12s} {o['true_xy_mm'][0]:8.2f},{o['true_xy_mm'][1]:8.2f} "
                         f"{o['detected_xy_mm'][0]:8.2f},{o['detected_xy_mm'][1]:8.2f} {o['position_error_mm']:7.3f} "
                         + (f"{o['true_angle_deg']:7.2f} {o['detected_angle_deg']:7.2f} {o['angle_error_deg']:6.2f} "
                            if o["angle_defined"] else f"{'-':>7s} {'-':>7s} {'-':>6s} ")  # a round part has no angle
                         + f"{str(o['inserted']):>8s}")
        else:
            lines.append(f"{o['name']:12s} NOT FOUND (best score {o['best_score']:.3f})")
    for p in rep["pegs"]:
        pulses = p["pulses"] or {}
        lines.append(f"peg {p['shape']:7s} inserted={p['inserted']} "
                     + " ".join(f"{k}:{v}" for k, v in pulses.items()) + (f"  {p['error']}" if p["error"] else ""))
    lines.append("pulses sent: " + ", ".join(f"{k} {v}" for k, v in rep["pulse_totals"].items()))
    return "\n".join(lines)


def gantry_command(seed: Annotated[int, typer.Option("--seed", help="trial seed")] = 0,
                   json_path: Annotated[Optional[Path], typer.Option("--json", help="write the report here")] = None,
                   renderer: str = "raycast") -> dict:
    """``peghole run --cell gantry [--seed N] [--json PATH] [--renderer raycast|mujoco]``: one
    trial, printed; with a path, writes ``objects`` (name, position_error_mm, angle_error_deg,
    inserted) and the rest."""
    echo = typer.echo
    if renderer not in ("raycast", "mujoco"):
        raise ConfigError(f"--renderer {renderer!r}: use raycast or mujoco")
    rep = run_gantry(GantryCellConfig(seed=seed, renderer=renderer))
    echo(format_report(rep))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(rep, indent=2, default=_jsonable))
    return rep


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(type(x))
