"""The gantry cell's cameras calibrated on rendered chessboards (k1 k2 k3 + principal point) and
placed on the table; pixels to table planes through the calibrated lens. Cached per process
(the calibration depends only on the cell, not on the trial)."""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from peghole import spatial
from peghole.calibration.intrinsics import IntrinsicsConfig, calibrate_intrinsics, target_pose
from peghole.calibration.render import render_target
from peghole.calibration.targets import ChessboardTarget
from peghole.cell.gantry_config import GantryCellConfig
from peghole.errors import CalibrationError
from peghole.sensors.optics import RenderConfig
from peghole.sensors.shaded import Camera


def calibration_board() -> ChessboardTarget:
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
    board = calibration_board()
    tex = board.texture(6000.0)
    rcfg = RenderConfig()
    dets = {}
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


def plane_at_z(z: float) -> np.ndarray:
    return spatial.transform_from(None, [0.0, 0.0, z])


@lru_cache(maxsize=4)
def calibrated_cell(cfg_json: str) -> tuple[Camera, Camera, dict]:
    cfg = GantryCellConfig.model_validate_json(cfg_json)
    rng = np.random.default_rng(cfg.calib_seed)
    board = calibration_board()
    size = np.array([(board.cols + 1) * board.square_m, (board.rows + 1) * board.square_m])
    # top: the board flat on the table, centred under the camera, board z into the table
    T_wb_top = spatial.transform_from(np.diag([1.0, -1.0, -1.0]), [0.2 - 0.5 * size[0], 0.16 + 0.5 * size[1], 0.0])
    top, top_info = calibrate_cell_camera(cfg.top.camera(), T_wb_top, cfg.calib_views, rng, (0.35, 0.6))
    # side: the board standing on the table at y = 0.16, facing the side camera (board z = +y)
    R_side = np.column_stack([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    T_wb_side = spatial.transform_from(R_side, [0.2 - 0.5 * size[0], 0.16, 0.03 + 0.5 * size[1]])
    side, side_info = calibrate_cell_camera(cfg.side.camera(), T_wb_side, cfg.calib_views, rng, (0.25, 0.45))
    return top, side, {"top": top_info, "side": side_info}


@lru_cache(maxsize=8)
def _undistort_maps(K: tuple, dist: tuple, size: tuple[int, int]):
    Km = np.array(K, np.float64).reshape(3, 3)
    return cv2.initUndistortRectifyMap(Km, np.array(dist), None, Km, size, cv2.CV_32FC1)


def undistort(img: np.ndarray, cam: Camera) -> np.ndarray:
    """The image as an ideal pinhole would see it (maps computed once per camera)."""
    m1, m2 = _undistort_maps(tuple(np.asarray(cam.K.K, float).ravel()), tuple(np.asarray(cam.dist, float).ravel()),
                             (cam.K.width, cam.K.height))
    return cv2.remap(img, m1, m2, cv2.INTER_LINEAR)
