"""``--video run.mp4``: the simulated workcell filmed while a cell runs, by MuJoCo's own
renderer offscreen through EGL (``sensors.mujoco_gray`` makes the context and says why there is
none), at ``fps`` frames per second of robot time, encoded by OpenCV's ``VideoWriter`` (mp4v).

Each frame is two views side by side: the whole cell (the arm, the part) and a close-up of the
hole being worked on. Frames are taken by a hook on every physics step of every ``Workcell``
(``Workcell.step_hooks``), so a cycle that rebuilds its workcell per peg is filmed throughout;
a frame is due every 1/fps s of simulated time, so the frame count is the simulated duration
times fps (plus the first frame).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from peghole.errors import ConfigError

FPS = 30.0
VIEW_PX = (480, 480)  # width, height of each of the two views


def video_unavailable() -> str | None:
    """None where the video can be rendered here; else the reason (no EGL)."""
    from peghole.sensors.mujoco_gray import gl_unavailable

    return gl_unavailable()


def check_video_path(path: Path) -> None:
    """Refuses a path that is not a writable .mp4 in an existing folder, or a machine without EGL."""
    path = Path(path)
    if path.suffix.lower() != ".mp4":
        raise ConfigError(f"--video {path}: give a .mp4 file name (the video is MPEG-4, mp4v)")
    if not path.parent.exists() or path.is_dir():
        raise ConfigError(f"--video {path}: the folder {path.parent} does not exist (or the path is a folder)")
    reason = video_unavailable()
    if reason:
        raise ConfigError(f"--video needs MuJoCo's offscreen renderer here, and it is not available: {reason}. "
                          "Run on a machine with a GPU driver or Mesa's EGL (libegl1), or leave --video out")


class Filmer:
    """The hook: renders the cell every 1/fps s of simulated time into an mp4."""

    def __init__(self, path: Path, fps: float = FPS, view_px: tuple[int, int] = VIEW_PX) -> None:
        import cv2

        from peghole.sensors.mujoco_gray import _gl

        _gl()  # the EGL context, current in this thread
        self.path, self.fps, (self.w, self.h) = Path(path), float(fps), view_px
        self._part = self.path.with_name(f".{self.path.name}.part.mp4")
        self.writer = cv2.VideoWriter(str(self._part), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (2 * self.w, self.h))
        if not self.writer.isOpened():
            raise ConfigError(f"--video {path}: OpenCV cannot write an mp4v video there")
        self.frames = 0
        self.t_first: float | None = None
        self.t_last: float | None = None
        self._model = None

    def __call__(self, cell) -> None:
        t = float(cell.data.time)
        if self.t_first is None:
            self.t_first = t
        if self.t_last is not None and t < self.t_last - 1e-9:  # a clock that went back (a new cell at t0=0)
            self.t_first = t - self.frames / self.fps
        self.t_last = t
        if t + 1e-9 < self.t_first + self.frames / self.fps:
            return
        self.writer.write(self._frame(cell))
        self.frames += 1

    def _frame(self, cell) -> np.ndarray:
        import mujoco

        if cell.model is not self._model:  # a new workcell: new scene and GPU context for its model
            self._close_context()
            m = cell.model
            m.vis.global_.offwidth, m.vis.global_.offheight = max(m.vis.global_.offwidth, self.w), \
                max(m.vis.global_.offheight, self.h)
            m.vis.headlight.active = 1  # the workcell has no lights of its own: a brighter head light
            m.vis.headlight.ambient[:], m.vis.headlight.diffuse[:] = 0.35, 0.65
            self._model = m
            self._scene = mujoco.MjvScene(m, maxgeom=20000)
            self._ctx = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_100)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
            self._opt = mujoco.MjvOption()
            self._opt.geomgroup[:] = 1  # the arm's meshes are in group 3, hidden by default
        hole = cell.T_base_hole[:3, 3]
        views = []
        for lookat, distance, azimuth, elevation in ((0.5 * (hole + np.array([0.0, 0.0, 0.45])), 1.6, 135.0, -22.0),
                                                      (hole, 0.22, 135.0, -30.0)):
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            cam.lookat[:], cam.distance, cam.azimuth, cam.elevation = lookat, distance, azimuth, elevation
            mujoco.mjv_updateScene(cell.model, cell.data, self._opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            rect = mujoco.MjrRect(0, 0, self.w, self.h)
            mujoco.mjr_render(rect, self._scene, self._ctx)
            mujoco.mjr_overlay(mujoco.mjtFontScale.mjFONTSCALE_100, mujoco.mjtGridPos.mjGRID_TOPLEFT, rect,
                               f"t = {cell.data.time:6.3f} s" if not views else "hole close-up", "", self._ctx)
            rgb = np.empty((self.h, self.w, 3), np.uint8)
            mujoco.mjr_readPixels(rgb, None, rect, self._ctx)
            views.append(np.flipud(rgb))
        return np.ascontiguousarray(np.hstack(views)[:, :, ::-1])  # RGB -> OpenCV's BGR

    def _close_context(self) -> None:
        if self._model is not None:
            self._ctx.free()
            self._model = None

    def close(self, keep: bool) -> Path | None:
        """Finish the file: moved into place when ``keep``, else removed."""
        self._close_context()
        self.writer.release()
        if keep and self.frames:
            os.replace(self._part, self.path)
            return self.path
        self._part.unlink(missing_ok=True)
        return None


@contextlib.contextmanager
def filming(path: Path | None, fps: float = FPS):
    """Film every workcell step inside the block into ``path`` (nothing when None); yields the
    ``Filmer`` (``frames``). The file appears only when the block ends without an error."""
    if path is None:
        yield None
        return
    from peghole.sim.workcell import Workcell

    check_video_path(path)
    filmer = Filmer(Path(path), fps)
    Workcell.step_hooks.append(filmer)
    ok = False
    try:
        yield filmer
        ok = True
    finally:
        Workcell.step_hooks.remove(filmer)
        filmer.close(ok)
