"""``peghole calibrate hand-eye --robot-poses FILE --target-poses FILE``: recorded pose pairs without
images (split from ``calibration.cli``; the options are documented there)."""

from __future__ import annotations

from peghole.calibration.cli import _fail, _show_warnings, _write_json


def pose_pair_hand_eye(console, robot_poses, target_poses, mount, method, pose_format, units, robot_units,
                        target_units, robot_convention, target_convention, robot_world, length_scale_mm, max_removed,
                        sim, images, out, json_path, loop_residual="pose", loop_weighting="model") -> None:
    """``hand-eye --robot-poses FILE --target-poses FILE``: recorded pose pairs, no images."""
    import warnings

    import numpy as np
    from rich.table import Table
    from scipy.spatial.transform import Rotation

    from peghole.calibration import io
    from peghole.calibration.pipeline import (
        ROBOT_CONVENTIONS,
        TARGET_CONVENTIONS,
        apply_convention,
        calibrate_pose_pairs,
    )
    from peghole.errors import PegholeError

    try:
        if sim or images is not None:
            raise PegholeError("--target-poses takes pose pairs without images: drop --sim / --images")
        if robot_poses is None:
            raise PegholeError("--target-poses needs --robot-poses FILE (the robot's pose at each station)")
        if length_scale_mm <= 0:
            raise PegholeError(f"--length-scale-mm {length_scale_mm}: must be positive")
        ru, tu = robot_units or units, target_units or units
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            rob = io.load_pose_file(robot_poses, pose_format, ru)
            tgt = io.load_pose_file(target_poses, pose_format, tu)
            io.check_pose_units(rob, "robot", ru, "--robot-units" if robot_units else "--units")
            io.check_pose_units(tgt, "target", tu, "--target-units" if target_units else "--units")
            names, R, T = io.pair_pose_tables(rob, tgt)
            A = apply_convention(R, robot_convention, ROBOT_CONVENTIONS, "--robot-convention")
            B = apply_convention(T, target_convention, TARGET_CONVENTIONS, "--target-convention")
            rep = calibrate_pose_pairs(A, B, names, mount, robot_world=robot_world, method=method,
                                       length_scale_m=length_scale_mm * 1e-3, max_removed=max_removed,
                                       robot_file=str(robot_poses), target_file=str(target_poses),
                                       residual=loop_residual, weighting=loop_weighting)
        _show_warnings(caught, console)
    except PegholeError as e:
        _fail(e)
    L = rep.length_scale_m
    console.print(f"pose pairs: {len(names)} stations, {mount}, "
                  f"{'AX = ZB (robot-world-hand-eye)' if robot_world else 'AX = XB'}; refinement on the pose loop "
                  "(no image points): per station the chain's target pose against the measured one, "
                  + ({"model": f"whitened by each station's modelled covariance (PnP of a ±{L * 1e3:.0f} mm "
                               "target, depth worst, plus the robot's noise; levels by maximum likelihood)",
                      "covariance": "whitened by one pooled covariance in the camera frame",
                      "isotropic": f"translation in m + angle × {L * 1e3:.0f} mm"}[loop_weighting]
                     if loop_residual == "pose" else f"a virtual target of ±{L * 1e3:.0f} mm compared in the image")
                  + ", soft-L1 loss")
    table = Table(title="closed forms and their refinement (loop residual RMS over all stations)")
    for c in ("method", "closed mm", "closed °", "refined mm", "refined °"):
        table.add_column(c, justify="right")
    for m, p in rep.methods.items():
        row = [m + (" *" if rep.method.split("+")[0] == m else ""), f"{p.t_rms_m * 1e3:.3f}",
               f"{np.degrees(p.r_rms_rad):.4f}"]
        if m in rep.refined:
            f = rep.refined[m]
            row += [f"{_rms(f.station_t_m) * 1e3:.3f}", f"{np.degrees(_rms(f.station_r_rad)):.4f}"]
        else:
            row += ["", ""]
        table.add_row(*row)
    console.print(table)
    st = Table(title=f"stations: the result's loop residual ({rep.method})")
    for c in ("station", "mm", "°", "status"):
        st.add_column(c, justify="left" if c == "status" else "right")
    for n in rep.names:
        st.add_row(n, f"{rep.station_t_m[n] * 1e3:.3f}", f"{np.degrees(rep.station_r_rad[n]):.4f}",
                   f"removed: {rep.removal_reasons[n]}" if n in rep.removal_reasons else "kept")
    console.print(st)
    if rep.fit is not None and rep.fit.noise:
        nz = rep.fit.noise
        console.print(f"noise levels (maximum likelihood): PnP {nz['pnp_normalized'] * 1e3:.3f} mrad per image point "
                      f"(normalized), robot {nz['robot_t_m'] * 1e3:.3g} mm / {np.degrees(nz['robot_r_rad']):.4f}° "
                      "per axis")
    x_name, z_name = ("T_flange_cam", "T_base_target") if mount == "in-hand" else ("T_base_cam", "T_flange_target")
    for nm, T in ((x_name, rep.result.X), (z_name, rep.result.Y)):
        console.print(f"{nm}: t = {np.round(T[:3, 3] * 1e3, 3).tolist()} mm, rotvec = "
                      f"{np.round(np.degrees(Rotation.from_matrix(T[:3, :3]).as_rotvec()), 4).tolist()} deg")
    doc = {"mount": mount, "method": rep.method, "stations": len(names), "robot_world": robot_world,
           "loop_residual": loop_residual, "loop_weighting": loop_weighting if loop_residual == "pose" else "isotropic",
           "noise_levels": rep.fit.noise if rep.fit is not None else None,
           "kept": rep.kept,
           "length_scale_mm": L * 1e3, x_name: io.pose_to_dict(rep.result.X), z_name: io.pose_to_dict(rep.result.Y),
           "methods": {m: {"loop_translation_rms_mm": p.t_rms_m * 1e3, "loop_rotation_rms_deg": np.degrees(p.r_rms_rad),
                           **({"refined_translation_rms_mm": _rms(rep.refined[m].station_t_m) * 1e3,
                               "refined_rotation_rms_deg": float(np.degrees(_rms(rep.refined[m].station_r_rad)))}
                              if m in rep.refined else {})} for m, p in rep.methods.items()},
           "station_translation_mm": {n: v * 1e3 for n, v in rep.station_t_m.items()},
           "station_rotation_deg": {n: float(np.degrees(v)) for n, v in rep.station_r_rad.items()},
           "removed": rep.removal_reasons,
           "readings": [{"invert_robot": h.invert_robot, "invert_target": h.invert_target,
                         "robot_scale": h.robot_scale, "target_scale": h.target_scale,
                         "translation_rms_mm": h.t_rms_m * 1e3, "rotation_rms_deg": float(np.degrees(h.r_rms_rad))}
                        for h in rep.readings]}
    if out is not None:
        io.save_calibration(out, intrinsics=None, dist=None, mount=mount, method=rep.method, X=rep.result.X,
                            Y=rep.result.Y, figures={k: doc[k] for k in ("methods", "station_translation_mm",
                                                                          "station_rotation_deg", "removed")},
                            samples=rep.names)
        console.print(f"wrote {out}")
    _write_json(json_path, doc)


def _rms(x) -> float:
    import numpy as np

    return float(np.sqrt((np.asarray(x, float) ** 2).mean()))

