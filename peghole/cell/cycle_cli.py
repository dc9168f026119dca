"""What `peghole run --cell arm` needs besides the cell itself: the real robot and camera opened
(checked before anything connects) and the Rerun recording."""

from __future__ import annotations

from pathlib import Path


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


def _require_rerun() -> None:
    from peghole.errors import ConfigError

    try:
        import rerun  # noqa: F401
    except ImportError as e:
        raise ConfigError("--rerun needs rerun-sdk: pip install rerun-sdk (then open the .rrd with `rerun`)") from e


def _write_rerun(result, path: Path) -> Path:
    """Clouds, camera poses, estimated holes and contact forces as a Rerun recording."""
    import numpy as np
    import rerun as rr

    rr.init("peghole-cycle", spawn=False)
    rr.save(str(path))
    loc = result.localization
    if loc is not None:
        rr.log("world/reconstruction", rr.Points3D(np.asarray(loc.reconstruction.cloud.points), radii=0.001))
        for k, T in enumerate(loc.reconstruction.T_base_cam):
            rr.log(f"world/cameras/{k}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        for h in loc.holes:
            rr.log(f"world/holes/{h.name}", rr.Arrows3D(origins=[h.hole.center], vectors=[0.03 * h.hole.axis]))
    for h in result.holes:
        tr = h.traces
        for t, f in zip(tr.get("t", [])[::10], tr.get("f_est_abs", [])[::10]):
            rr.set_time("robot_time", duration=float(t))
            rr.log(f"force/{h.name}", rr.Scalars(float(f)))
    return path
