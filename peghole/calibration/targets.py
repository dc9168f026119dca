"""Planar calibration targets: chessboard, ChArUco and (modified) circle grid.

Each target is a pydantic spec (sizes in metres) with three jobs:

* ``object_points()`` — every feature point in the target frame, (N, 3) float64, metres, z = 0;
* ``detect(image)`` — OpenCV's detector on a grayscale image, returning a ``Detection`` (ids,
  image points, object points) or ``None`` when the target is not found;
* ``texture(px_per_m)`` — the printed target as an image, for the simulator's renderer.

Target frames (z = x × y points *into* the board, away from a camera that sees its face, as in
OpenCV's chessboard convention):

* chessboard — origin at the board's outer top-left corner (square (0, 0), black); inner corner
  (c, r) at ((c + 1) s, (r + 1) s). With ``cols + rows`` odd the colour of square (0, 0) fixes
  the order OpenCV returns; with ``cols + rows`` even (8x6, 7x5) the board looks the same turned
  by 180°, so one image cannot tell the two orders apart: its detection carries the symmetry
  (``Detection.symmetry``) and the hand-eye pipeline resolves the turn per view from the robot's
  motions (``handeye.resolve_flips``); intrinsics do not need it;
* ChArUco — OpenCV's own board frame (``CharucoBoard.getChessboardCorners``), ids from the markers;
* circle grid — origin at the larger *origin dot*, dot (i, j) at (i p, j p); the grid's eight
  symmetries are resolved by the origin dot (which corner) and by the handedness of the image
  (which of the two labelings with that corner keeps z into the board).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal, Union

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from peghole.errors import CalibrationError


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


@dataclass(frozen=True)
class Detection:
    """One view's detected features: ``ids`` (N,) int, ``image_points`` (N, 2) float64 pixels,
    ``object_points`` (N, 3) float64 metres in the target frame."""

    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    #: for a target with a symmetry the image cannot resolve: F (4, 4) with the other labeling's
    #: pose T_cam_target · F, and its points in the reverse order; None = the labeling is certain
    symmetry: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def flipped(self) -> "Detection":
        """The other labeling of a symmetric detection: image points in the reverse order."""
        if self.symmetry is None:
            raise CalibrationError("this detection's labeling is certain; only a symmetric target's can flip")
        return Detection(self.ids, self.image_points[::-1].copy(), self.object_points, self.symmetry)


@dataclass(frozen=True)
class Texture:
    """The printed target as a grayscale image: board point (x, y) metres lies at texture pixel
    (x · px_per_m + origin_px[0] − 0.5, y · px_per_m + origin_px[1] − 0.5) (OpenCV's convention:
    pixel centres at integers, so a feature at a pixel boundary lands on a half-integer)."""

    image: np.ndarray  # (H, W) float32 albedo in [0, 1]
    px_per_m: float
    origin_px: tuple[float, float]


def _to_gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        raise CalibrationError(f"calibration images must be 8-bit, got {image.dtype}; convert with "
                               "np.clip(img, 0, 255).astype(np.uint8)")
    return image


class ChessboardTarget(_Spec):
    """A chessboard with ``cols`` × ``rows`` inner corners and square side ``square_m``."""

    kind: Literal["chessboard"] = "chessboard"
    cols: int = Field(9, ge=3, description="inner corners per row")
    rows: int = Field(6, ge=3, description="inner corners per column")
    square_m: float = Field(0.025, gt=0.001, lt=1.0)

    @property
    def symmetric(self) -> bool:
        """True for boards that look the same turned by 180° (``cols + rows`` even)."""
        return (self.cols + self.rows) % 2 == 0

    def flip_transform(self) -> np.ndarray:
        """F: the 180° turn about the board's centre, corner (c, r) -> (cols−1−c, rows−1−r)."""
        F = np.diag([-1.0, -1.0, 1.0, 1.0])
        F[:2, 3] = [(self.cols + 1) * self.square_m, (self.rows + 1) * self.square_m]
        return F

    @property
    def size_m(self) -> tuple[float, float]:
        return ((self.cols + 1) * self.square_m, (self.rows + 1) * self.square_m)

    def object_points(self) -> np.ndarray:
        c, r = np.meshgrid(np.arange(self.cols), np.arange(self.rows))  # OpenCV's row-major order
        xy = (np.column_stack([c.ravel(), r.ravel()]) + 1.0) * self.square_m
        return np.column_stack([xy, np.zeros(len(xy))])

    def detect(self, image: np.ndarray, **_: object) -> Detection | None:
        gray = _to_gray(image)
        size = (self.cols, self.rows)
        found, corners = cv2.findChessboardCorners(
            gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK)
        if not found:  # the sector-based detector copes with blur, glare and strong perspective
            found, corners = cv2.findChessboardCornersSB(
                gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE)
        if not found:
            return None
        # sub-pixel refinement in a window of ~0.4 of the shortest corner spacing
        grid = corners.reshape(self.rows, self.cols, 2)
        spacing = min(np.linalg.norm(np.diff(grid, axis=0), axis=2).min(),
                      np.linalg.norm(np.diff(grid, axis=1), axis=2).min())
        w = int(np.clip(0.4 * spacing, 2, 11))
        corners = cv2.cornerSubPix(gray, corners.astype(np.float32), (w, w), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
        uv = corners.reshape(-1, 2).astype(np.float64)
        obj = self.object_points()
        if self.symmetric:  # the turn is resolved later, from the robot's motions
            return Detection(np.arange(len(obj)), uv, obj, self.flip_transform())
        # the order is fixed up to a 180° turn: square (0, 0) is black, its opposite white
        H, _ = cv2.findHomography(obj[:, :2], uv)
        s = self.square_m
        first, last = (0.5 * s, 0.5 * s), ((self.cols + 0.5) * s, (self.rows + 0.5) * s)
        if _sample(gray, H, first) > _sample(gray, H, last):
            uv = uv[::-1].copy()
        return Detection(np.arange(len(obj)), uv, obj)

    def texture(self, px_per_m: float) -> Texture:
        n = max(1, int(round(self.square_m * px_per_m)))
        ppm = n / self.square_m
        squares = (np.add.outer(np.arange(self.rows + 1), np.arange(self.cols + 1)) % 2).astype(np.float32)
        board = np.kron(squares, np.ones((n, n), np.float32))  # 0 = black at square (0, 0)
        margin = n  # one square of white paper around the board
        return Texture(np.pad(board, margin, constant_values=1.0), ppm, (margin, margin))


def _sample(gray: np.ndarray, H: np.ndarray, xy: tuple[float, float]) -> float:
    """Mean gray level in a 3x3 window around the image of board point ``xy`` (m)."""
    p = cv2.perspectiveTransform(np.array([[xy]], np.float64), H)[0, 0]
    u, v = int(round(p[0])), int(round(p[1]))
    h, w = gray.shape
    u, v = min(max(u, 1), w - 2), min(max(v, 1), h - 2)
    return float(gray[v - 1:v + 2, u - 1:u + 2].mean())


ARUCO_DICTIONARIES = ("DICT_4X4_50", "DICT_4X4_100", "DICT_4X4_250", "DICT_5X5_50", "DICT_5X5_100",
                      "DICT_5X5_250", "DICT_6X6_50", "DICT_6X6_100", "DICT_6X6_250", "DICT_7X7_100")


class CharucoTarget(_Spec):
    """A ChArUco board of ``squares_x`` × ``squares_y`` squares (OpenCV 4.7+ ``CharucoBoard``)."""

    kind: Literal["charuco"] = "charuco"
    squares_x: int = Field(8, ge=3)
    squares_y: int = Field(6, ge=3)
    square_m: float = Field(0.030, gt=0.001, lt=1.0)
    marker_m: float = Field(0.022, gt=0.0005, lt=1.0)
    dictionary: Literal[ARUCO_DICTIONARIES] = "DICT_5X5_100"  # type: ignore[valid-type]
    legacy_pattern: bool = Field(False, description="boards printed by OpenCV < 4.6 or calib.io (even rows)")
    min_corners: int = Field(6, ge=4, description="fewer detected ChArUco corners: target not found")

    @model_validator(mode="after")
    def _marker_fits(self) -> "CharucoTarget":
        if not self.marker_m < self.square_m:
            raise ValueError(f"marker_m={self.marker_m} must be smaller than square_m={self.square_m}")
        return self

    @property
    def size_m(self) -> tuple[float, float]:
        return (self.squares_x * self.square_m, self.squares_y * self.square_m)

    def board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, d)
        b.setLegacyPattern(self.legacy_pattern)
        return b

    def object_points(self) -> np.ndarray:
        return np.asarray(self.board().getChessboardCorners(), np.float64).reshape(-1, 3)

    def detect(self, image: np.ndarray, **_: object) -> Detection | None:
        board = self.board()
        detector = cv2.aruco.CharucoDetector(board)
        corners, ids, _, _ = detector.detectBoard(_to_gray(image))
        if corners is None or ids is None or len(ids) < self.min_corners:
            return None
        ids = ids.ravel().astype(int)
        if board.checkCharucoCornersCollinear(ids.reshape(-1, 1).astype(np.int32)):
            return None
        # sub-pixel refinement in a small window (the markers come within half a square of a corner)
        uv = corners.reshape(-1, 2).astype(np.float32)
        d = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(len(uv)) * 1e9
        w = int(np.clip(0.12 * d.min(axis=1).min(), 2, 6))
        uv = cv2.cornerSubPix(_to_gray(image), uv.reshape(-1, 1, 2).copy(), (w, w), (-1, -1),
                              (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)).reshape(-1, 2)
        return Detection(ids, uv.astype(np.float64), self.object_points()[ids])

    def texture(self, px_per_m: float) -> Texture:
        n = max(4, int(round(self.square_m * px_per_m)))
        ppm = n / self.square_m
        img = self.board().generateImage((self.squares_x * n, self.squares_y * n), marginSize=0, borderBits=1)
        margin = n // 2
        board = img.astype(np.float32) / 255.0
        return Texture(np.pad(board, margin, constant_values=1.0), ppm, (margin, margin))


class CircleGridTarget(_Spec):
    """A symmetric ``cols`` × ``rows`` grid of dark dots, pitch ``pitch_m``, one larger origin
    dot at a corner (ROS-Industrial's "modified circle grid")."""

    kind: Literal["circle_grid"] = "circle_grid"
    cols: int = Field(10, ge=3)
    rows: int = Field(10, ge=3)
    pitch_m: float = Field(0.0254, gt=0.001, lt=1.0, description="between dot centres")
    dot_diameter_m: float = Field(0.0127, gt=0.0)
    origin_dot_diameter_m: float = Field(0.0254, gt=0.0)
    # SimpleBlobDetector parameters (the rct defaults)
    min_area_px: float = Field(25.0, gt=0)
    max_area_px: float = Field(5000.0, gt=0)
    min_convexity: float = Field(0.95, ge=0, le=1)

    @model_validator(mode="after")
    def _sizes(self) -> "CircleGridTarget":
        if not self.dot_diameter_m < self.origin_dot_diameter_m < 1.0 * self.pitch_m + 1e-12:
            raise ValueError("need dot_diameter_m < origin_dot_diameter_m <= pitch_m "
                             f"(got {self.dot_diameter_m}, {self.origin_dot_diameter_m}, {self.pitch_m})")
        return self

    @property
    def size_m(self) -> tuple[float, float]:
        return ((self.cols - 1) * self.pitch_m, (self.rows - 1) * self.pitch_m)

    def object_points(self) -> np.ndarray:
        i, j = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        xy = np.column_stack([i.ravel(), j.ravel()]) * self.pitch_m
        return np.column_stack([xy, np.zeros(len(xy))])

    def blob_detector(self) -> cv2.SimpleBlobDetector:
        p = cv2.SimpleBlobDetector_Params()
        p.minThreshold, p.maxThreshold, p.thresholdStep = 20, 220, 10
        p.minRepeatability = 3
        p.filterByColor, p.blobColor = True, 0
        p.filterByArea, p.minArea, p.maxArea = True, self.min_area_px, self.max_area_px
        p.filterByCircularity = False
        p.filterByInertia, p.minInertiaRatio = True, 0.1
        p.filterByConvexity, p.minConvexity = True, self.min_convexity
        return cv2.SimpleBlobDetector_create(p)

    def detect(self, image: np.ndarray, **_: object) -> Detection | None:
        gray = _to_gray(image)
        blobs = self.blob_detector()
        found, centers = cv2.findCirclesGrid(gray, (self.cols, self.rows), flags=cv2.CALIB_CB_SYMMETRIC_GRID,
                                             blobDetector=blobs)
        if not found:
            found, centers = cv2.findCirclesGrid(gray, (self.cols, self.rows),
                                                 flags=cv2.CALIB_CB_SYMMETRIC_GRID | cv2.CALIB_CB_CLUSTERING,
                                                 blobDetector=blobs)
        if not found:
            return None
        grid = centers.reshape(self.rows, self.cols, 2).astype(np.float64)  # [row][col] as in the image
        # which corner holds the origin dot: the largest keypoint next to a corner centre
        keypoints = blobs.detect(gray)
        if not keypoints:
            return None
        kp_xy = np.array([k.pt for k in keypoints])
        kp_size = np.array([k.size for k in keypoints])
        corners = {(0, 0): grid[0, 0], (0, -1): grid[0, -1], (-1, 0): grid[-1, 0], (-1, -1): grid[-1, -1]}
        sizes = {}
        for key, c in corners.items():
            k = int(np.argmin(np.linalg.norm(kp_xy - c, axis=1)))
            sizes[key] = kp_size[k] if np.linalg.norm(kp_xy[k] - c) < 0.5 * kp_size[k] + 2.0 else 0.0
        origin = max(sizes, key=sizes.get)
        others = sorted(v for k, v in sizes.items() if k != origin)
        if not sizes[origin] > 1.2 * others[-1]:
            return None  # no corner dot stands out: the origin is ambiguous
        # every relabeling that puts the origin dot at (0, 0), index [i, j] = dot (x = i p, y = j p)
        uv = None
        for cand in _grid_symmetries(grid, square=self.cols == self.rows):
            if cand.shape[:2] != (self.cols, self.rows):
                continue
            if np.linalg.norm(cand[0, 0] - corners[origin]) > 1e-9:
                continue
            # handedness: z = x × y into the board <=> the image cross product of the x and y
            # directions is positive (image axes x right, y down, z into the scene)
            ex, ey = cand[1, 0] - cand[0, 0], cand[0, 1] - cand[0, 0]
            if ex[0] * ey[1] - ex[1] * ey[0] > 0:
                uv = cand
                break
        if uv is None:
            return None
        uv = uv.transpose(1, 0, 2).reshape(-1, 2)  # the order of object_points(): j-major, i fastest
        return Detection(np.arange(len(uv)), uv.copy(), self.object_points())

    def texture(self, px_per_m: float) -> Texture:
        ppm = float(px_per_m)
        margin_m = self.pitch_m  # white paper around the outer dots
        w = int(np.ceil(((self.cols - 1) * self.pitch_m + 2 * margin_m) * ppm))
        h = int(np.ceil(((self.rows - 1) * self.pitch_m + 2 * margin_m) * ppm))
        img = np.full((h, w), 255, np.uint8)
        shift = 4  # cv2.circle sub-pixel bits
        for (x, y, _) in self.object_points():
            d = self.origin_dot_diameter_m if x == 0 and y == 0 else self.dot_diameter_m
            # texture pixel coordinate of board point (x, y): (x + margin) ppm − 0.5
            cu, cv_ = ((x + margin_m) * ppm - 0.5), ((y + margin_m) * ppm - 0.5)
            cv2.circle(img, (int(round(cu * 2**shift)), int(round(cv_ * 2**shift))),
                       int(round(0.5 * d * ppm * 2**shift)), 0, -1, cv2.LINE_AA, shift)
        return Texture(img.astype(np.float32) / 255.0, ppm, (margin_m * ppm, margin_m * ppm))


def _grid_symmetries(grid: np.ndarray, square: bool) -> list[np.ndarray]:
    """The relabelings of a (rows, cols, 2) detected grid as [i, j] arrays (i along x): the four
    flips of its transpose, and when square, the four flips of the grid itself."""
    base = [grid.transpose(1, 0, 2)] + ([grid] if square else [])
    out = []
    for g in base:
        for fi in (False, True):
            for fj in (False, True):
                h = g[::-1] if fi else g
                out.append(h[:, ::-1] if fj else h)
    return out


Target = Annotated[Union[ChessboardTarget, CharucoTarget, CircleGridTarget], Field(discriminator="kind")]


def make_target(kind: str, **kwargs) -> ChessboardTarget | CharucoTarget | CircleGridTarget:
    """A target spec by kind name ('chessboard', 'charuco', 'circle_grid')."""
    classes = {"chessboard": ChessboardTarget, "charuco": CharucoTarget, "circle_grid": CircleGridTarget}
    if kind not in classes:
        raise CalibrationError(f"unknown target kind {kind!r}; use one of {sorted(classes)}")
    return classes[kind](**kwargs)
