"""Real hardware behind the interfaces the simulation implements (issue #8).

* ``FrankaRobot`` (``peghole.hardware.franka``, franky-control): a
  ``peghole.control.skill.RobotInterface`` plus gripper and PTP moves;
* ``RealSenseCamera`` (``peghole.hardware.realsense``, pyrealsense2): ``intrinsics`` and
  ``capture() -> (H, W) float32 depth in metres``, live or replayed from a recording.

The factories turn the CLI's ``--robot`` / ``--camera`` strings into drivers; nothing heavy is
imported until a driver is asked for.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from peghole.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from peghole.hardware.franka import FrankaConfig, FrankaRobot
    from peghole.hardware.realsense import RealSenseCamera, RealSenseConfig

_LAZY = {"FrankaRobot": "franka", "FrankaConfig": "franka", "RealSenseCamera": "realsense",
         "RealSenseConfig": "realsense", "list_devices": "realsense"}

__all__ = ["open_robot", "open_camera", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(f"peghole.hardware.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'peghole.hardware' has no attribute {name!r}")


def open_robot(url: str, config: "FrankaConfig | None" = None) -> "FrankaRobot":
    """``franka://HOST`` → a connected ``FrankaRobot`` (HOST: the robot's FCI address, e.g.
    ``franka://172.16.0.2``). ``sim://…`` belongs to the simulated cell (``peghole.cell``)."""
    scheme, sep, rest = str(url).partition("://")
    if not sep or scheme != "franka":
        hint = " (sim:// is the simulated cell's, handled by the cycle)" if scheme == "sim" else ""
        raise ConfigError(f"robot {url!r}: expected franka://HOST, e.g. franka://172.16.0.2{hint}")
    host = rest.strip("/")
    if not host or "/" in host:
        raise ConfigError(f"robot {url!r}: franka://HOST needs the robot's address (no path), e.g. franka://172.16.0.2")
    from peghole.hardware.franka import FrankaRobot

    return FrankaRobot(host, config)


def open_camera(name: str, config: "RealSenseConfig | None" = None) -> "RealSenseCamera":
    """``realsense`` (the only connected camera), ``realsense:SERIAL``, or ``bag:PATH`` (replay a
    recording, ``.bag`` or ``.db3``) → a started ``RealSenseCamera``."""
    from peghole.hardware.realsense import RealSenseCamera, RealSenseConfig

    name = str(name)
    cfg = config or RealSenseConfig()
    kind, _, arg = name.partition(":")
    if kind == "realsense":
        return RealSenseCamera(cfg.model_copy(update={"serial": arg or cfg.serial}))
    if kind == "bag":
        if not arg:
            raise ConfigError(f"camera {name!r}: bag:PATH needs the recording's path")
        return RealSenseCamera(cfg.model_copy(update={"playback": arg}))
    raise ConfigError(f"camera {name!r}: expected realsense, realsense:SERIAL or bag:PATH")
