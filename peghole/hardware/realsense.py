"""An Intel RealSense depth camera (D4xx) behind the simulated camera's interface, on pyrealsense2.

``RealSenseCamera`` gives what ``peghole.sim.scan`` gives the pipeline: ``intrinsics``
(``peghole.sensors.camera.Intrinsics``, from the device) and ``capture()`` → an (H, W) float32
z-depth image in metres, 0 where there is no return; ``view(T_base_flange)`` wraps it as the
``peghole.perception.preprocess.View`` perception consumes, with ``T_flange_cam`` from a
calibration file (``peghole.calibration.io.load_calibration``)::

    cam = RealSenseCamera(RealSenseConfig(calibration="cal/hand_eye.yaml", record="scan.db3"))
    views = [cam.view(T_base_flange) for T_base_flange in poses_reached]   # live, and recorded
    ...
    cam = RealSenseCamera(RealSenseConfig(playback="scan.db3"))            # the same scan, offline

The depth frames go through librealsense's post-processing in the order Intel recommends —
decimation, depth→disparity, spatial (edge-preserving), temporal, disparity→depth, hole filling —
each switchable in ``FilterConfig``; ``align_to_color`` maps depth onto the colour camera
(``rs.align``; the intrinsics are then the colour stream's). Depth units come from the device
(``depth_scale``), pixels beyond ``[min_depth_m, max_depth_m]`` become 0. librealsense, like
OpenCV and peghole, puts pixel centres at integer coordinates, so ppx/ppy are used as they are.

Recording and replay: librealsense 2.57+ records to ROS 2 bags (``.db3``, SQLite; the recorder
refuses other names) and still replays the ROS 1 ``.bag`` files older versions and the RealSense
Viewer wrote — so ``record`` must end in ``.db3`` and ``playback`` takes ``.db3`` or ``.bag``.
Replay is not real-time (every recorded frame is delivered, none dropped); it ends with a
``SensorError`` when the recording has no more frames. ``write_recording`` writes depth images
(simulated scans, tests) as a recording through librealsense's software device.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from peghole.errors import ConfigError, SensorError
from peghole.sensors.camera import Intrinsics

#: D4xx depth modes this driver offers (width, height).
DEPTH_MODES = ((848, 480), (640, 480), (1280, 720), (640, 360), (480, 270), (424, 240))
HOW_TO_CONNECT = ("plug the camera into a USB 3 port (a USB 2 link limits the modes), install Intel's udev rules "
                  "(99-realsense-libusb.rules from librealsense's config/ folder, then `sudo udevadm control "
                  "--reload-rules`), check `rs-enumerate-devices` — or replay a recording with --camera bag:PATH")


class _Cfg(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FilterConfig(_Cfg):
    """librealsense post-processing (``rs.*_filter``); option names as in the RealSense Viewer."""

    decimation: int = Field(1, ge=1, le=8, description="1 = off; 2+ shrinks the image (and its intrinsics)")
    disparity_domain: bool = Field(True, description="run spatial/temporal on disparity, as Intel recommends")
    spatial: bool = True
    spatial_magnitude: int = Field(2, ge=1, le=5)
    spatial_alpha: float = Field(0.5, ge=0.25, le=1.0)
    spatial_delta: int = Field(20, ge=1, le=50)
    spatial_holes_fill: int = Field(0, ge=0, le=5)
    temporal: bool = True
    temporal_alpha: float = Field(0.4, ge=0.0, le=1.0)
    temporal_delta: int = Field(20, ge=1, le=100)
    temporal_persistence: int = Field(3, ge=0, le=8, description="holes_fill index of the temporal filter")
    hole_filling: bool = False
    hole_filling_mode: int = Field(1, ge=0, le=2, description="0 fill from left, 1 farthest, 2 nearest")


class RealSenseConfig(_Cfg):
    """Which camera, which stream, which filters; record to or replay from a file."""

    serial: str | None = Field(None, description="a device's serial number; None: the only one connected")
    width: int = 848
    height: int = 480
    fps: int = Field(30, description="6, 15, 30, 60 or 90 (what the mode allows)")
    color: bool = Field(False, description="also stream colour (1280x720 rgb8 unless color_width/height)")
    color_width: int = 1280
    color_height: int = 720
    align_to_color: bool = Field(False, description="depth mapped onto the colour camera (needs color)")
    visual_preset: str | None = Field("high_accuracy", description="D4xx preset (live only): default, "
                                      "high_accuracy, high_density, medium_density; None: leave as is")
    frames_per_capture: int = Field(5, ge=1, le=60, description="frames through the filters per capture "
                                    "(the temporal filter averages them); replay: frames consumed")
    warmup_frames: int = Field(15, ge=0, le=300, description="dropped after start (auto exposure), live only")
    min_depth_m: float = Field(0.1, ge=0.0)
    max_depth_m: float = Field(3.0, gt=0.0)
    timeout_ms: int = Field(5000, ge=100)
    filters: FilterConfig = FilterConfig()
    record: str | None = Field(None, description="record the streams to this .db3 (live only)")
    playback: str | None = Field(None, description="replay this .bag / .db3 instead of a device")
    calibration: str | None = Field(None, description="calibration YAML with T_flange_cam (eye-in-hand)")

    @model_validator(mode="after")
    def _check(self) -> "RealSenseConfig":
        if (self.width, self.height) not in DEPTH_MODES:
            raise ValueError(f"depth mode {self.width}x{self.height} is not one of "
                             f"{', '.join(f'{w}x{h}' for w, h in DEPTH_MODES)}")
        if self.align_to_color and not self.color:
            raise ValueError("align_to_color needs color: true")
        if self.min_depth_m >= self.max_depth_m:
            raise ValueError("min_depth_m must be below max_depth_m")
        if self.record is not None and self.playback is not None:
            raise ValueError("record and playback exclude each other")
        if self.record is not None and not self.record.endswith(".db3"):
            raise ValueError(f"record {self.record!r}: librealsense >= 2.57 records ROS 2 bags; name it *.db3")
        if self.playback is not None and Path(self.playback).suffix not in (".bag", ".db3"):
            raise ValueError(f"playback {self.playback!r}: expected a .bag (ROS 1) or .db3 (ROS 2) recording")
        return self


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as e:  # the wheel is there but libusb is not, or no wheel at all
        raise SensorError(f"pyrealsense2 cannot be imported ({e}); `pip install -e '.[hw]'` and, on "
                          "Linux, `sudo apt install libusb-1.0-0`; `peghole doctor` checks both") from None
    return rs


def list_devices() -> list[dict[str, str]]:
    """The connected RealSense devices: name, serial, firmware, USB type, product line."""
    rs = _rs()
    out = []
    for dev in rs.context().query_devices():
        def info(key: Any) -> str:
            return dev.get_info(key) if dev.supports(key) else ""

        out.append({"name": info(rs.camera_info.name), "serial": info(rs.camera_info.serial_number),
                    "firmware": info(rs.camera_info.firmware_version),
                    "usb": info(rs.camera_info.usb_type_descriptor),
                    "product_line": info(rs.camera_info.product_line)})
    return out


def _intrinsics(profile: Any) -> tuple[Intrinsics, np.ndarray]:
    i = profile.as_video_stream_profile().get_intrinsics()
    return Intrinsics(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx), float(i.ppy)), \
        np.asarray(i.coeffs, dtype=np.float64)


class RealSenseCamera:
    """A started RealSense pipeline (a device or a recording). ``close()`` (or ``with``) stops it."""

    def __init__(self, config: RealSenseConfig | None = None) -> None:
        self.config = cfg = config or RealSenseConfig()
        rs = _rs()
        self._rs = rs
        self._T_flange_cam: np.ndarray | None = None
        if cfg.calibration is not None:
            from peghole.calibration.io import load_calibration

            self._T_flange_cam = load_calibration(cfg.calibration).T_flange_cam
        self.frames_captured = 0
        rsc = rs.config()
        if cfg.playback is not None:
            path = Path(cfg.playback)
            if not path.is_file():
                raise SensorError(f"recording {path} not found")
            rsc.enable_device_from_file(str(path), repeat_playback=False)
        else:
            self._check_device(rs)
            if cfg.serial:
                rsc.enable_device(cfg.serial)
            rsc.enable_stream(rs.stream.depth, cfg.width, cfg.height, rs.format.z16, cfg.fps)
            if cfg.color:
                rsc.enable_stream(rs.stream.color, cfg.color_width, cfg.color_height, rs.format.rgb8, cfg.fps)
            if cfg.record is not None:
                Path(cfg.record).parent.mkdir(parents=True, exist_ok=True)
                rsc.enable_record_to_file(cfg.record)
        self._pipe = rs.pipeline()
        try:
            if cfg.playback is not None:
                # non-real-time before the first frame: set after start, the playback has already
                # run ahead in real time and drops frames while no one reads (a cycle captures
                # seconds apart); the device the config resolves is the one start uses
                rsc.resolve(rs.pipeline_wrapper(self._pipe)).get_device().as_playback().set_real_time(False)
            self._profile = self._pipe.start(rsc)
        except RuntimeError as e:
            where = f"recording {cfg.playback}" if cfg.playback else f"camera {cfg.serial or '(any)'}"
            raise SensorError(f"{where}: librealsense could not start the stream ({e}); "
                              + ("is it a RealSense recording?" if cfg.playback else
                                 f"check the mode {cfg.width}x{cfg.height}@{cfg.fps} is supported; "
                                 + HOW_TO_CONNECT)) from None
        dev = self._profile.get_device()
        try:
            depth_sensor = dev.first_depth_sensor()
            self.depth_scale = float(depth_sensor.get_depth_scale())
        except RuntimeError as e:
            self.close()
            raise SensorError(f"{cfg.playback or 'the camera'} has no depth sensor ({e})") from None
        if cfg.playback is None and cfg.visual_preset is not None:
            self._set_preset(depth_sensor, cfg.visual_preset)
        try:
            depth_profile = self._profile.get_stream(rs.stream.depth)
        except RuntimeError:
            self.close()
            raise SensorError(f"{cfg.playback or 'the camera'} has no depth stream") from None
        self.device_name = dev.get_info(rs.camera_info.name) if dev.supports(rs.camera_info.name) else "?"
        self.serial = (dev.get_info(rs.camera_info.serial_number)
                       if dev.supports(rs.camera_info.serial_number) else "")
        self._align = None
        if cfg.align_to_color:
            try:
                color_profile = self._profile.get_stream(rs.stream.color)
            except RuntimeError:
                self.close()
                raise SensorError(f"{cfg.playback or 'the camera'} has no colour stream to align to") from None
            self._align = rs.align(rs.stream.color)
            self._K, self.distortion = _intrinsics(color_profile)
        else:
            self._K, self.distortion = _intrinsics(depth_profile)
        self._filters = self._make_filters(rs, cfg.filters)
        if cfg.playback is None:
            for _ in range(cfg.warmup_frames):
                self._wait()

    # --- setup ---------------------------------------------------------------------------------------
    def _check_device(self, rs: Any) -> None:
        devices = list_devices()
        if not devices:
            raise SensorError("no RealSense camera found: " + HOW_TO_CONNECT)
        serials = [d["serial"] for d in devices]
        if self.config.serial is None and len(devices) > 1:
            raise SensorError(f"{len(devices)} RealSense cameras are connected ({', '.join(serials)}); "
                              "choose one with --camera realsense:SERIAL")
        if self.config.serial is not None and self.config.serial not in serials:
            raise SensorError(f"no RealSense camera with serial {self.config.serial}; connected: "
                              f"{', '.join(serials)}")
        usb = next(d["usb"] for d in devices if self.config.serial in (None, d["serial"]))
        if usb.startswith("2") and (self.config.width, self.config.height) != (640, 480):
            raise SensorError(f"the camera is on a USB {usb} link; use a USB 3 port (or 640x480 at 15 fps)")

    def _set_preset(self, sensor: Any, name: str) -> None:
        rs = self._rs
        presets = {"default": rs.rs400_visual_preset.default, "high_accuracy": rs.rs400_visual_preset.high_accuracy,
                   "high_density": rs.rs400_visual_preset.high_density,
                   "medium_density": rs.rs400_visual_preset.medium_density}
        if name not in presets:
            raise ConfigError(f"visual_preset {name!r}: expected one of {sorted(presets)} or null")
        if sensor.supports(rs.option.visual_preset):
            sensor.set_option(rs.option.visual_preset, int(presets[name]))

    @staticmethod
    def _make_filters(rs: Any, f: FilterConfig) -> list[Any]:
        out: list[Any] = []
        if f.decimation > 1:
            dec = rs.decimation_filter()
            dec.set_option(rs.option.filter_magnitude, f.decimation)
            out.append(dec)
        smoothing = f.spatial or f.temporal
        if smoothing and f.disparity_domain:
            out.append(rs.disparity_transform(True))
        if f.spatial:
            sp = rs.spatial_filter()
            sp.set_option(rs.option.filter_magnitude, f.spatial_magnitude)
            sp.set_option(rs.option.filter_smooth_alpha, f.spatial_alpha)
            sp.set_option(rs.option.filter_smooth_delta, f.spatial_delta)
            sp.set_option(rs.option.holes_fill, f.spatial_holes_fill)
            out.append(sp)
        if f.temporal:
            tf = rs.temporal_filter()
            tf.set_option(rs.option.filter_smooth_alpha, f.temporal_alpha)
            tf.set_option(rs.option.filter_smooth_delta, f.temporal_delta)
            tf.set_option(rs.option.holes_fill, f.temporal_persistence)
            out.append(tf)
        if smoothing and f.disparity_domain:
            out.append(rs.disparity_transform(False))
        if f.hole_filling:
            hf = rs.hole_filling_filter()
            hf.set_option(rs.option.holes_fill, f.hole_filling_mode)
            out.append(hf)
        return out

    # --- the camera interface -------------------------------------------------------------------------
    @property
    def intrinsics(self) -> Intrinsics:
        """Of the images ``capture`` returns (after decimation: of the last capture)."""
        return self._K

    @property
    def T_flange_cam(self) -> np.ndarray:
        """The eye-in-hand calibration (``calibration:`` in the config)."""
        if self._T_flange_cam is None:
            from peghole.errors import CalibrationError

            raise CalibrationError("the camera has no hand-eye calibration; set calibration: PATH "
                                   "(peghole calibrate hand-eye --mount in-hand --out PATH)")
        return self._T_flange_cam.copy()

    def _wait(self) -> Any:
        ok, frames = self._pipe.try_wait_for_frames(self.config.timeout_ms)
        if not ok:
            if self.config.playback is not None:
                raise SensorError(f"recording {self.config.playback} has no more frames "
                                  f"({self.frames_captured} captured)")
            raise SensorError(f"no frame from the camera within {self.config.timeout_ms} ms; " + HOW_TO_CONNECT)
        return frames

    def capture(self) -> np.ndarray:
        """(H, W) float32 z-depth in metres, 0 = no return, after ``frames_per_capture`` frames
        through the filters."""
        cfg = self.config
        depth = None
        for _ in range(cfg.frames_per_capture):
            frames = self._wait()
            if self._align is not None:
                frames = self._align.process(frames)
            d = frames.get_depth_frame()
            if not d:
                raise SensorError("a frame set without a depth frame; is the depth stream enabled?")
            for f in self._filters:
                d = f.process(d)
            depth = d
            self.frames_captured += 1
        z = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self.depth_scale)
        z[(z < cfg.min_depth_m) | (z > cfg.max_depth_m)] = 0.0
        if self.config.filters.decimation > 1:
            self._K, _ = _intrinsics(depth.get_profile())
        return z

    def view(self, T_base_flange: np.ndarray):
        """One capture as perception's ``View``: T_base_cam = T_base_flange · T_flange_cam."""
        from peghole import spatial
        from peghole.sensors.camera import View

        T = spatial.check_transform(np.asarray(T_base_flange, dtype=np.float64), "T_base_flange")
        depth = self.capture()
        return View(depth, self.intrinsics, T @ self.T_flange_cam)

    def close(self) -> None:
        pipe, self._pipe = getattr(self, "_pipe", None), None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:
                pass

    def __enter__(self) -> "RealSenseCamera":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_recording(path: str | Path, depths_m: Sequence[np.ndarray], K: Intrinsics, depth_scale: float = 0.001,
                    fps: int = 30, serial: str = "000000000000") -> Path:
    """Write depth images (metres, 0 = no return) as a RealSense recording (``.db3``) through
    librealsense's software device, so that ``RealSenseCamera(playback=...)`` replays them."""
    rs = _rs()
    path = Path(path)
    if path.suffix != ".db3":
        raise ConfigError(f"{path}: librealsense >= 2.57 records ROS 2 bags; name it *.db3")
    if not depths_m:
        raise ConfigError("write_recording needs at least one depth image")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, "peghole software depth camera")
    dev.register_info(rs.camera_info.serial_number, serial)
    sensor = dev.add_sensor("Stereo Module")
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = K.width, K.height, K.fx, K.fy, K.cx, K.cy
    intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps = rs.stream.depth, 0, 0, K.width, K.height, fps
    vs.bpp, vs.fmt, vs.intrinsics = 2, rs.format.z16, intr
    profile = sensor.add_video_stream(vs)
    sensor.add_read_only_option(rs.option.depth_units, float(depth_scale))
    recorder = rs.recorder(str(path), dev)
    queue = rs.frame_queue(len(depths_m) + 1)
    sensor.open(profile)
    sensor.start(queue)
    try:
        for i, depth in enumerate(depths_m):
            depth = np.asarray(depth, dtype=np.float64)
            if depth.shape != (K.height, K.width):
                raise ConfigError(f"depth image {i} has shape {depth.shape}, the intrinsics say "
                                  f"{(K.height, K.width)}")
            raw = np.where(np.isfinite(depth), depth, 0.0) / depth_scale
            f = rs.software_video_frame()
            f.pixels = np.ascontiguousarray(np.clip(np.round(raw), 0, 65535).astype(np.uint16))
            f.bpp, f.stride, f.frame_number = 2, 2 * K.width, i
            f.timestamp, f.domain = i * 1000.0 / fps, rs.timestamp_domain.hardware_clock
            f.profile = profile.as_video_stream_profile()
            sensor.on_video_frame(f)
            queue.wait_for_frame(5000)
    finally:
        sensor.stop()
        sensor.close()
        del recorder  # flushes and closes the file
    return path
