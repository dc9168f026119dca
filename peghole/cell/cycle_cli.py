"""What `peghole run --cell arm` needs besides the cell itself: the real robot and camera opened
(checked before anything connects). Its Rerun recording is ``cell.recording``, its video ``cell.video``."""

from __future__ import annotations



def _open_hardware(robot: str, camera: str | None, job):
    """(robot, camera) of a real cell, or None for the simulated one. Checked before anything
    connects: a real robot needs a camera and a hand-eye calibration file."""
    from peghole.errors import ConfigError

    if robot == "sim" or robot.startswith("sim://"):
        if camera is not None:
            raise ConfigError("--camera is for a real cell (--robot franka://HOST); the simulated cell has its own")
        return None
    if camera is None:
        raise ConfigError(f"--robot {robot} needs --camera (realsense, realsense:SERIAL or bag:PATH)")
    if job.hand_eye.mode != "file" or not job.hand_eye.calibration_file:
        raise ConfigError("a real cell needs its hand-eye from a calibration file: --calibration FILE")
    from peghole.calibration.io import load_calibration
    from peghole.hardware import open_camera, open_robot

    load_calibration(job.hand_eye.calibration_file)  # a missing or broken file fails before anything connects

    cam = open_camera(camera)
    try:
        return open_robot(robot), cam
    except Exception:
        cam.close()
        raise
