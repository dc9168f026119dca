"""``peghole doctor``: what this machine has and lacks for a real cell, and how to get it.

Checks, each with a status (ok / warn / fail), what was found and the fix:

* libraries — installed version against the version peghole pins (package metadata), and
  whether it imports (a wheel without its system library fails here, e.g. pyrealsense2
  without libusb); required ones fail, optional ones (robot, camera, CAD, learning) warn;
* libusb-1.0 and Intel's udev rules (RealSense access without root);
* connected RealSense cameras (name, serial, firmware, USB link);
* the robot, when ``--robot`` is given: the FCI port answers and libfranka's handshake succeeds (no control is
  taken), the gripper port, and a real-time kernel on this PC;
* calibration files (``--calibration``): readable, mount, age, residuals (intrinsics RMS px,
  hand-eye reprojection / point-to-point error mm); older than ``--max-age-days`` warns.

Nothing heavy is imported before a check runs; every check catches its own failure.
"""

from __future__ import annotations

import ctypes.util
import importlib
import json
import platform
import time
from dataclasses import asdict, dataclass
from importlib.metadata import PackageNotFoundError, requires, version
from pathlib import Path

import typer

OK, WARN, FAIL = "ok", "warn", "fail"

#: (distribution, import name, required, what it is for, how to get it)
LIBRARIES = (
    ("numpy", "numpy", True, "arrays", "pip install -e ."),
    ("scipy", "scipy", True, "optimisation, rotations", "pip install -e ."),
    ("open3d", "open3d", True, "point clouds, registration", "pip install -e ."),
    ("mujoco", "mujoco", False, "the simulated cells", "pip install -e '.[sim]'"),
    ("pin", "pinocchio", False, "FR3 kinematics and dynamics (simulated and real arm)", "pip install -e '.[sim]' or '.[hw]'"),
    ("opencv-python-headless", "cv2", True, "calibration, images", "pip install -e ."),
    ("pydantic", "pydantic", True, "configs", "pip install -e ."),
    ("franky-control", "franky", False, "the real Franka arm (FCI)", "pip install -e '.[hw]'"),
    ("pyrealsense2", "pyrealsense2", False, "RealSense cameras and recordings",
     "pip install -e '.[hw]' (and sudo apt install libusb-1.0-0)"),
    ("franky-sim", "franky_sim", False, "libfranka-protocol simulator (tests)", "pip install -e '.[sim]'"),
    ("torch", "torch", False, "the plug cell's segmentation U-net", "pip install -e '.[seg]'"),
    ("cadquery-ocp-novtk", "OCP", False, "STEP/IGES parts", "pip install -e '.[cad]'"),
)
UDEV_RULES = ("/etc/udev/rules.d/99-realsense-libusb.rules", "/lib/udev/rules.d/99-realsense-libusb.rules",
              "/usr/lib/udev/rules.d/99-realsense-libusb.rules", "/lib/udev/rules.d/60-librealsense2-udev-rules.rules")


@dataclass
class Check:
    group: str
    name: str
    status: str  # ok / warn / fail
    detail: str
    fix: str = ""


def pinned_versions() -> dict[str, str]:
    """Distribution name (lower case) → the exact version peghole pins, from its metadata."""
    out: dict[str, str] = {}
    try:
        reqs = requires("peghole") or []
    except PackageNotFoundError:
        return out
    for r in reqs:
        spec = r.split(";")[0].strip()
        if "==" in spec:
            name, ver = spec.split("==", 1)
            out.setdefault(name.strip().lower(), ver.strip())
    return out


def check_libraries() -> list[Check]:
    pins, out = pinned_versions(), []
    for dist, module, required, what, fix in LIBRARIES:
        bad = FAIL if required else WARN
        try:
            have = version(dist)
        except PackageNotFoundError:
            out.append(Check("library", dist, bad, f"not installed ({what})", fix))
            continue
        try:
            importlib.import_module(module)
        except Exception as e:  # an installed wheel whose system library is missing
            out.append(Check("library", dist, bad, f"{have} installed but `import {module}` fails: {e}", fix))
            continue
        pin = pins.get(dist.lower())
        if pin and pin != have.split("+")[0]:  # 2.13.0+cpu is the pinned 2.13.0 (a local build label)
            out.append(Check("library", dist, WARN, f"{have} (peghole pins {pin})", f"pip install '{dist}=={pin}'"))
        else:
            out.append(Check("library", dist, OK, f"{have}" + (" = pinned" if pin else "")))
    return out


def check_usb() -> list[Check]:
    lib = ctypes.util.find_library("usb-1.0")
    out = [Check("usb", "libusb-1.0", OK if lib else WARN, lib or "not found (RealSense cameras need it)",
                 "" if lib else "sudo apt install libusb-1.0-0")]
    if platform.system() == "Linux":
        rules = [p for p in UDEV_RULES if Path(p).is_file()]
        out.append(Check("usb", "RealSense udev rules", OK if rules else WARN,
                         rules[0] if rules else "none installed: only root can open the camera",
                         "" if rules else "copy config/99-realsense-libusb.rules from librealsense to "
                                          "/etc/udev/rules.d/ and run `sudo udevadm control --reload-rules && "
                                          "sudo udevadm trigger`"))
    return out


def check_cameras() -> list[Check]:
    try:
        from peghole.hardware.realsense import HOW_TO_CONNECT, list_devices

        devices = list_devices()
    except Exception as e:
        return [Check("camera", "RealSense", WARN, f"cannot list cameras: {e}", "pip install -e '.[hw]'")]
    if not devices:
        return [Check("camera", "RealSense", WARN, "no camera connected", HOW_TO_CONNECT)]
    out = []
    for d in devices:
        usb3 = d["usb"].startswith("3")
        out.append(Check("camera", f"{d['name']} {d['serial']}", OK if usb3 else WARN,
                         f"firmware {d['firmware']}, USB {d['usb'] or '?'}",
                         "" if usb3 else "use a USB 3 port and cable (USB 2 limits depth modes and fps)"))
    return out


def realtime_kernel() -> bool:
    rt = Path("/sys/kernel/realtime")
    return (rt.is_file() and rt.read_text().strip() == "1") or "PREEMPT_RT" in platform.version()


_HANDSHAKE = """
import sys
import franky
# the real-time kernel is reported on its own line; the handshake is checked without it
robot = franky.Robot(sys.argv[1], realtime_config=franky.RealtimeConfig.Ignore)
print("libfranka handshake ok")
"""


def probe_fci_protocol(host: str, timeout_s: float = 10.0) -> tuple[str, str]:
    """(status, detail) of a libfranka connect to ``host`` (the FCI handshake: the command
    connection and its library-version exchange), run in a child process that is killed after
    ``timeout_s`` (libfranka itself waits 60 s). WARN when franky is not installed."""
    import subprocess
    import sys

    try:
        import franky  # noqa: F401
    except ImportError:
        return WARN, "the TCP port answers; the FCI protocol is not checked (franky is not installed: " \
                     "pip install -e '.[hw]')"
    try:
        r = subprocess.run([sys.executable, "-c", _HANDSHAKE, host], capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return FAIL, (f"something accepts TCP on {host}:1337 but gave no libfranka handshake within {timeout_s:.0f} s: "
                      "it is not a Franka Control (check the address)")
    if r.returncode == 0:
        return OK, "libfranka connects (FCI handshake)"
    last = next((ln for ln in reversed((r.stderr or r.stdout).strip().splitlines()) if ln.strip()), "no message")
    return FAIL, f"libfranka could not connect: {last[-300:]}"


def check_robot(robot: str, timeout_s: float = 2.0, handshake_timeout_s: float = 10.0) -> list[Check]:
    from peghole.hardware.franka import probe_fci

    host = robot.split("://", 1)[1].strip("/") if "://" in robot else robot
    why = probe_fci(host, timeout_s)
    if why is None:
        status, detail = probe_fci_protocol(host, handshake_timeout_s)
    else:
        status, detail = FAIL, why
    out = [Check("robot", f"FCI {host}:1337", status, detail,
                 "" if status == OK else "see docs/hardware.md (network, Desk → Activate FCI)")]
    if why is None:
        gwhy = probe_fci(host, timeout_s, port=1338)
        out.append(Check("robot", f"gripper {host}:1338", OK if gwhy is None else WARN,
                         "answers" if gwhy is None else gwhy, "" if gwhy is None else "attach/enable the Franka Hand"))
    rt = realtime_kernel()
    out.append(Check("robot", "real-time kernel", OK if rt else WARN,
                     platform.release() + (" (PREEMPT_RT)" if rt else " (not real-time)"),
                     "" if rt else "install a PREEMPT_RT kernel for the 1 kHz loop (libfranka's docs: "
                                   "'Setting up the real-time kernel')"))
    return out


def check_calibration(paths: list[Path], max_age_days: float) -> list[Check]:
    from peghole.calibration.io import load_calibration

    if not paths:
        return [Check("calibration", "files", WARN, "none given (--calibration PATH)",
                      "peghole calibrate intrinsics ... && peghole calibrate hand-eye --mount in-hand --out PATH")]
    out = []
    for p in paths:
        try:
            cal = load_calibration(p)
        except Exception as e:
            out.append(Check("calibration", str(p), FAIL, str(e), "peghole calibrate hand-eye --out " + str(p)))
            continue
        age = (time.time() - Path(p).stat().st_mtime) / 86400.0
        parts = [f"{cal.mount or 'intrinsics only'}", f"{age:.1f} days old"]
        if "rms_px" in cal.intrinsics_info:
            parts.append(f"intrinsics RMS {float(cal.intrinsics_info['rms_px']):.3f} px")
        f = cal.figures
        if "reprojection_error_mm" in f:
            parts.append(f"hand-eye E {float(f['reprojection_error_mm']):.2f} mm")
        p2p = f.get("point_to_point_error_mm")
        if isinstance(p2p, dict) and "mean" in p2p:
            parts.append(f"point-to-point {float(p2p['mean']):.2f} mm mean")
        stale = age > max_age_days
        out.append(Check("calibration", str(p), WARN if stale else OK, ", ".join(parts),
                         f"older than {max_age_days:g} days: recalibrate (the camera mount may have moved)"
                         if stale else ""))
    return out


def run_doctor(robot: str | None = None, calibration: list[Path] | None = None,
               max_age_days: float = 30.0) -> list[Check]:
    checks = check_libraries() + check_usb() + check_cameras()
    if robot:
        checks += check_robot(robot)
    return checks + check_calibration(list(calibration or []), max_age_days)


def doctor_command(
    robot: str | None = typer.Option(None, "--robot", help="robot to probe: IP or franka://IP (FCI port only)"),
    calibration: list[Path] = typer.Option([], "--calibration", help="calibration YAML to check (repeatable)"),
    max_age_days: float = typer.Option(30.0, help="older calibration files warn"),
    json_path: Path | None = typer.Option(None, "--json", help="write the checks as JSON"),
) -> None:
    """Check libraries, libusb, cameras, the robot and calibration files; say what is missing."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    checks = run_doctor(robot, calibration, max_age_days)
    style = {OK: "green", WARN: "yellow", FAIL: "bold red"}
    table = Table(title="peghole doctor")
    for col in ("", "check", "status", "found", "how to fix"):
        table.add_column(col)
    for c in checks:
        table.add_row(c.group, c.name, f"[{style[c.status]}]{c.status}[/]", c.detail, c.fix)
    Console(width=200).print(table)
    if json_path is not None:
        json_path.write_text(json.dumps([asdict(c) for c in checks], indent=2))
    failed = [c for c in checks if c.status == FAIL]
    if failed:
        err = Console(stderr=True, soft_wrap=True)  # whole lines: a path in them can be copied
        err.print(f"[bold red]{len(failed)} check(s) failed[/]: " + ", ".join(f"{c.group} {c.name}" for c in failed))
        for c in failed:
            fix = f" ({escape(c.fix)})" if c.fix and c.fix not in c.detail else ""
            err.print(f"  {c.group} {c.name}: {escape(c.detail)}{fix}")
        raise typer.Exit(code=1)
