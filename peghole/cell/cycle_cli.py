"""`peghole run` (the FR3 cell): one full cycle with live progress, the per-hole table, the
timeline, and the run folder (``cycle_report``)."""

from __future__ import annotations

import json
import time
from pathlib import Path


def cycle_command(seed: int = 0, workpiece: str | None = None, config: Path | None = None, out: Path | None = None,
                  clearance_mm: float | None = None, light: str | None = None, views: int | None = None,
                  rerun: bool = False, json_path: Path | None = None, hand_eye: str | None = None,
                  calibration: Path | None = None, robot: str = "sim", camera: str | None = None) -> None:
    from rich.console import Console

    from peghole.cell.cycle import run_cycle
    from peghole.cell.cycle_config import CycleJob
    from peghole.cell.cycle_report import print_summary, write_run_folder
    from peghole.config import load_config

    job = load_config(config, CycleJob) if config else CycleJob()
    job.seed = seed
    if workpiece is not None:
        job.workpiece = workpiece
    if clearance_mm is not None:
        job.clearance_mm = clearance_mm
    if light is not None:
        job.camera.light = light
    if views is not None:
        job.scan.n_views = views
    if calibration is not None:
        job.hand_eye.calibration_file, job.hand_eye.mode = str(calibration), "file"
    if hand_eye is not None:
        job.hand_eye.mode = hand_eye
    job = CycleJob.model_validate(job.model_dump())  # the options are checked like the file
    if rerun:
        _require_rerun()
    console = Console()
    folder = out or Path("runs") / f"cycle-{seed}"
    t0 = time.perf_counter()
    hardware = _open_hardware(robot, camera, job)
    try:
        with console.status("starting") as status:
            def progress(stage: str) -> None:
                status.update(f"[{time.perf_counter() - t0:5.1f} s] {stage}")
                if ":" in stage and not stage.startswith("localize"):
                    console.log(stage)

            result = run_cycle(job, progress, hardware=hardware)
    finally:
        for device in hardware or ():
            device.close()
    print_summary(result, console)
    files = write_run_folder(result, folder)
    if rerun:
        files.append(_write_rerun(result, folder / "cycle.rrd"))
    console.print(f"run folder: {folder} ({len(files)} files); wall time {time.perf_counter() - t0:.0f} s")
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result.metrics(), indent=2))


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
