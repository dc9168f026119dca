"""``peghole calibrate intrinsics|hand-eye``: the typer sub-app (mounted by ``peghole.cli``).

Simulation (``--sim``) drives the kinematic FR3 cell, renders the target and solves; with files
(``--images DIR [--robot-poses FILE]``, formats in ``peghole.calibration.io``) it calibrates real
data. Heavy modules are imported inside the commands.
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path

import typer

from peghole.cli_common import fail as _fail

calibrate_app = typer.Typer(add_completion=False, no_args_is_help=True,
                            help="Camera intrinsics and hand-eye calibration (AX = XB, AX = ZB) with outlier filtering.")


class MountOpt(str, Enum):
    in_hand = "in-hand"
    to_hand = "to-hand"


class TargetOpt(str, Enum):
    chessboard = "chessboard"
    charuco = "charuco"
    circle_grid = "circle-grid"


class DistortionOpt(str, Enum):
    k1k2k3 = "k1k2k3"
    k1k2k3p1p2 = "k1k2k3p1p2"
    k1k2 = "k1k2"




def _target(kind: TargetOpt | None, cols: int | None, rows: int | None, square_mm: float | None,
            marker_mm: float | None, pitch_mm: float | None, default=None):
    """A target spec from the CLI options (a data set's own target when none is given)."""
    from peghole.calibration.targets import CharucoTarget, ChessboardTarget, CircleGridTarget

    if kind is None and default is not None:
        if pitch_mm is not None and default.kind == "circle_grid":
            p = pitch_mm * 1e-3
            return default.model_copy(update={"pitch_m": p, "dot_diameter_m": 0.5 * p, "origin_dot_diameter_m": p})
        return default
    kind = kind or TargetOpt.chessboard
    if kind == TargetOpt.chessboard:
        return ChessboardTarget(**_drop_none(cols=cols, rows=rows, square_m=_m(square_mm)))
    if kind == TargetOpt.charuco:
        return CharucoTarget(**_drop_none(squares_x=cols, squares_y=rows, square_m=_m(square_mm), marker_m=_m(marker_mm)))
    p = _m(pitch_mm) or 0.0254
    return CircleGridTarget(**_drop_none(cols=cols, rows=rows), pitch_m=p, dot_diameter_m=0.5 * p, origin_dot_diameter_m=p)


def _m(mm: float | None) -> float | None:
    return None if mm is None else mm * 1e-3


def _drop_none(**kw):
    return {k: v for k, v in kw.items() if v is not None}


def _write_json(path: Path | None, doc: dict) -> None:
    if path is not None:
        from peghole.calibration.io import _plain

        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(_plain(doc), indent=2))


def _show_warnings(caught, console) -> None:
    from peghole.calibration.diagnostics import CalibrationWarning

    for w in caught:
        if issubclass(w.category, CalibrationWarning):
            console.print(f"[yellow]warning:[/] {w.message}")


TARGET_HELP = "calibration target"


@calibrate_app.command("intrinsics")
def intrinsics_command(
    sim: bool = typer.Option(False, "--sim", help="simulate: the FR3 moves the eye-in-hand camera over a table target"),
    images: Path | None = typer.Option(None, help="folder of images of the target (real data)"),
    views: int = typer.Option(20, "--views", "--poses", help="simulation: number of views (robot poses)"),
    target: TargetOpt | None = typer.Option(None, help=TARGET_HELP + " (default chessboard)"),
    cols: int | None = typer.Option(None, help="chessboard inner corners / ChArUco squares / dots per row"),
    rows: int | None = typer.Option(None, help="... per column"),
    square_mm: float | None = typer.Option(None, help="chessboard / ChArUco square side (mm)"),
    marker_mm: float | None = typer.Option(None, help="ChArUco marker side (mm)"),
    pitch_mm: float | None = typer.Option(None, help="circle grid: dot pitch (mm)"),
    distortion: DistortionOpt = typer.Option(DistortionOpt.k1k2k3, help="lens model: k1 k2 k3 radial (default), or more terms"),
    seed: int = typer.Option(0, help="simulation seed"),
    out: Path | None = typer.Option(None, help="write the intrinsics as a calibration YAML"),
    save_images: Path | None = typer.Option(None, help="simulation: also write the images to this folder"),
    json_path: Path | None = typer.Option(None, "--json", help="write the figures as JSON"),
) -> None:
    """Calibrate the camera's intrinsics and lens distortion (OpenCV), rejecting bad views."""
    import warnings

    import numpy as np
    from pydantic import ValidationError
    from rich.console import Console
    from rich.table import Table

    from peghole.calibration.intrinsics import IntrinsicsConfig, calibrate_intrinsics, image_size_of
    from peghole.calibration.io import load_images, save_calibration
    from peghole.errors import PegholeError

    console = Console()
    try:
        if sim == (images is not None):
            raise PegholeError("give either --sim or --images DIR")
        tgt = _target(target, cols, rows, square_mm, marker_mm, pitch_mm)
        truth = None
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if sim:
                from peghole.calibration.sim import SimCalibrationConfig, simulate_intrinsics

                cfg = SimCalibrationConfig(target=tgt)
                samples, K_true, dist_true = simulate_intrinsics(cfg, np.random.default_rng(seed), n_views=views)
                imgs = {f"{s.name}.png": s.image for s in samples}
                truth = (K_true, dist_true)
                if save_images is not None:
                    import cv2

                    save_images.mkdir(parents=True, exist_ok=True)
                    for n, im in imgs.items():
                        cv2.imwrite(str(save_images / n), im)
            else:
                imgs = load_images(images)
            size = image_size_of(imgs)
            dets = {n: tgt.detect(im) for n, im in imgs.items()}
            res = calibrate_intrinsics(dets, size, IntrinsicsConfig(distortion=distortion.value))
        _show_warnings(caught, console)
    except (PegholeError, ValidationError) as e:
        _fail(e)
    K = res.intrinsics
    fig = {"fx_px": K.fx, "fy_px": K.fy, "cx_px": K.cx, "cy_px": K.cy, "dist_k1_k2_p1_p2_k3": res.dist.tolist(),
           "rms_px": res.rms_px, "view_rms_px": res.view_rms_px, "rejected_views": res.rejected,
           "views_used": len(res.view_rms_px), "target": tgt.model_dump()}
    table = Table(title=f"intrinsics from {len(res.view_rms_px)} views ({tgt.kind})")
    for c in ("fx px", "fy px", "cx px", "cy px", "k1", "k2", "k3", "RMS px"):
        table.add_column(c, justify="right")
    table.add_row(*(f"{v:.2f}" for v in (K.fx, K.fy, K.cx, K.cy)), *(f"{v:.4f}" for v in res.dist[[0, 1, 4]]),
                  f"{res.rms_px:.3f}")
    if truth is not None:
        Kt, dt = truth
        table.add_row(*(f"{v:.2f}" for v in (Kt.fx, Kt.fy, Kt.cx, Kt.cy)), *(f"{v:.4f}" for v in dt[[0, 1, 4]]),
                      "true", style="dim")
        est, tru = np.array([K.fx, K.fy, K.cx, K.cy]), np.array([Kt.fx, Kt.fy, Kt.cx, Kt.cy])
        fig["K_error_percent"] = (100 * (est - tru) / tru).tolist()
    console.print(table)
    worst = sorted(res.view_rms_px, key=res.view_rms_px.get, reverse=True)[:3]
    console.print("worst views: " + ", ".join(f"{n} {res.view_rms_px[n]:.3f} px" for n in worst))
    if res.rejected:
        console.print("rejected: " + ", ".join(f"{n} ({r})" for n, r in res.rejected.items()))
    if out is not None:
        save_calibration(out, intrinsics=K, dist=res.dist, figures={"intrinsics_rms_px": res.rms_px},
                         intrinsics_info={"distortion_model": distortion.value, "rms_px": res.rms_px,
                                          "view_rms_px": res.view_rms_px, "rejected_views": res.rejected})
        console.print(f"wrote {out}")
    _write_json(json_path, fig)


@calibrate_app.command("hand-eye")
def hand_eye_command(
    mount: MountOpt = typer.Option(MountOpt.in_hand, help="in-hand: camera on the flange; "
                                   "to-hand: fixed camera, target on the flange"),
    poses: int = typer.Option(20, help="simulation: number of robot poses M"),
    sim: bool = typer.Option(False, "--sim", help="simulate: plan poses, drive the FR3, render, solve"),
    arm: str = typer.Option("mujoco", help="simulation: mujoco (the FR3 of the workcell moves, 1 kHz joint "
                                           "interface, reported pose = kinematics at the measured joints) or "
                                           "kinematic (jumps to each pose, reported with ISO 9283 noise)"),
    images: Path | None = typer.Option(None, help="folder of images (real data)"),
    robot_poses: Path | None = typer.Option(None, help="T_base_flange per image: YAML, CSV or an rct cal_data.yaml"),
    intrinsics: Path | None = typer.Option(None, help="calibration YAML with intrinsics (default: calibrate "
                                           "them from the same images)"),
    method: str = typer.Option("auto", help="auto: every closed form refined (on the image, or on the pose loop "
                               "for pose pairs), the lowest refined residual wins, then leave-one-out; refined: only "
                               "the lowest-E closed form refined; or one closed form: tsai, park, horaud, andreff, "
                               "daniilidis, shah, li"),
    target_poses: Path | None = typer.Option(None, help="pose pairs without images: the target's pose seen from "
                                             "the camera per station (CSV or YAML; see --pose-format)"),
    pose_format: str = typer.Option("auto", help="pose files' numbers: auto, matrix (4x4 row by row), xyz-qxyzw, "
                                    "xyz-qwxyz (quaternion w last / first), xyz-rotvec (radians)"),
    units: str = typer.Option("m", help="translations in the pose files: m or mm"),
    robot_units: str | None = typer.Option(None, help="the robot file's unit if not --units"),
    target_units: str | None = typer.Option(None, help="the target file's unit if not --units"),
    robot_convention: str = typer.Option("base-flange", help="the robot file holds T_base_flange (base-flange: the "
                                         "flange's pose in the base) or T_flange_base (flange-base)"),
    target_convention: str = typer.Option("cam-target", help="the target file holds T_cam_target (cam-target: the "
                                          "target's pose in the camera, as solvePnP) or T_target_cam (target-cam)"),
    robot_world: bool = typer.Option(False, "--robot-world", help="pose pairs: the robot-world-hand-eye closed forms "
                                     "AX = ZB (Shah, Li) giving X and Z together, instead of AX = XB"),
    length_scale_mm: float = typer.Option(100.0, help="pose-loop refinement: an angle error θ counts as θ times "
                                          "this length (points: the virtual target's half size)"),
    loop_residual: str = typer.Option("pose", help="pose pairs: refine on the pose (translation m + angle × "
                                      "length) or on points (a virtual target seen through the chain and the "
                                      "measured pose, compared in the image: PnP's weak depth counts little)"),
    loop_weighting: str = typer.Option("model", help="pose pairs, pose residual: model (each station's residual "
                                       "whitened by its modelled covariance: PnP's, depth worst, plus the robot's; "
                                       "levels by maximum likelihood), covariance (one pooled covariance) or "
                                       "isotropic (translation + angle × length)"),
    refine_intrinsics: bool = typer.Option(False, "--refine-intrinsics", help="images: refine fx, fy, cx, cy, k1, "
                                           "k2, k3 with X and Z"),
    robot_sigma_mm: float | None = typer.Option(None, help="images: also correct each robot pose within this noise "
                                                "(bundle adjustment; with --robot-sigma-deg)"),
    robot_sigma_deg: float | None = typer.Option(None, help="... the robot poses' rotation noise"),
    robot_sigma_auto: bool = typer.Option(False, "--robot-sigma-auto", help="images: the bundle adjustment with the "
                                          "pixel and robot noise estimated from the data (variance components), "
                                          "kept whatever they come out"),
    bundle: bool = typer.Option(True, "--bundle/--no-bundle", help="images, auto/refined: after the filter the "
                                "bundle adjustment (robot poses corrected within their noise, levels estimated), "
                                "kept unless the robot noise comes out beyond 2 mm / 0.2° (then the plain chain)"),
    filter_samples: bool = typer.Option(True, "--filter/--no-filter", help="leave-one-out filtering of bad stations (each station's effect on the error)"),
    max_removed: int = typer.Option(5, help="filtering: at most k samples removed"),
    corrupt: float = typer.Option(0.0, help="simulation: share of corrupted samples (pose off / image while moving)"),
    target: TargetOpt | None = typer.Option(None, help=TARGET_HELP + " (default chessboard, or the data set's)"),
    cols: int | None = typer.Option(None, help="chessboard inner corners / ChArUco squares / dots per row"),
    rows: int | None = typer.Option(None, help="... per column"),
    square_mm: float | None = typer.Option(None, help="chessboard / ChArUco square side (mm)"),
    marker_mm: float | None = typer.Option(None, help="ChArUco marker side (mm)"),
    pitch_mm: float | None = typer.Option(None, help="circle grid: dot pitch (mm)"),
    seed: int = typer.Option(0, help="simulation seed: true mount, poses, noise, corruptions"),
    out: Path | None = typer.Option(None, help="write the calibration YAML (and a PNG of its figures beside it)"),
    save_images: Path | None = typer.Option(None, help="simulation: write images + robot_poses.yaml to this folder"),
    json_path: Path | None = typer.Option(None, "--json", help="write method, errors, E and removed samples as JSON"),
    arm_kinematics: bool | None = typer.Option(None, "--arm-kinematics/--no-arm-kinematics", help="images: also "
                                               "calibrate the arm's own geometry (every joint's zero and link offset, "
                                               "a prior of an uncalibrated FR3) with X on the same images, from each "
                                               "pose's joints_rad; default: on where the pose file has them (and "
                                               "in simulation with --arm-errors)"),
    arm_errors: bool = typer.Option(False, "--arm-errors", help="simulation (--arm mujoco): the arm is an "
                                    "uncalibrated FR3 (the hard world's joint zero and link errors, drawn by --seed)"),
) -> None:
    """Hand-eye calibration: every OpenCV method refined, leave-one-out filtering of bad stations, the error E and the result."""
    import warnings

    import numpy as np
    from pydantic import ValidationError
    from rich.console import Console
    from rich.table import Table

    from peghole.calibration import io
    from peghole.calibration.intrinsics import image_size_of
    from peghole.calibration.pipeline import HandEyeConfig, calibrate_hand_eye, report_figures
    from peghole.errors import CalibrationError, PegholeError

    console = Console()
    truth = None
    if target_poses is not None:
        from peghole.calibration.pairs_cli import pose_pair_hand_eye

        pose_pair_hand_eye(console, robot_poses, target_poses, mount.value, method, pose_format, units,
                            robot_units, target_units, robot_convention, target_convention, robot_world,
                            length_scale_mm, max_removed if filter_samples else 0, sim, images, out, json_path,
                            loop_residual, loop_weighting)
        return
    try:
        if sim == (images is not None or robot_poses is not None):
            raise PegholeError("give either --sim or real data (--images DIR --robot-poses FILE, or pose pairs: "
                               "--robot-poses FILE --target-poses FILE)")
        if sim and poses < 3:
            raise PegholeError(f"--poses {poses}: hand-eye calibration needs at least 3 poses (15-25 recommended)")
        he_cfg = HandEyeConfig(method=method, filter_max_removed=max_removed if filter_samples else 0,
                               refine_intrinsics=refine_intrinsics, robot_sigma_mm=robot_sigma_mm,
                               robot_sigma_deg=robot_sigma_deg, robot_sigma_auto=robot_sigma_auto,
                               bundle="auto" if bundle else "off")
        K = dist = None
        if intrinsics is not None:
            cal = io.load_calibration(intrinsics)
            if cal.intrinsics is None:
                raise PegholeError(f"{intrinsics} holds no intrinsics")
            K, dist = cal.intrinsics.K, cal.dist
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if sim:
                from peghole.calibration.poses import PosePlanConfig
                from peghole.calibration.sim import SimCalibrationConfig, calibrate_in_sim
                from peghole.cell.calibrate_arm import sim_arm_drive

                tgt = _target(target, cols, rows, square_mm, marker_mm, pitch_mm)
                cfg = SimCalibrationConfig(mount=mount.value, target=tgt, poses=PosePlanConfig(n_poses=poses),
                                           corrupt_fraction=corrupt)
                stage = (f"simulated session: the {arm} arm through {poses} poses, capturing, detecting the "
                         "target, solving every method and refining")
                with _stage(console, stage):
                    true_kin = None
                    if arm_errors:
                        from peghole.config import KinematicErrors
                        from peghole.robots.kinematic_errors import ArmKinematics, perturbed_kinematics

                        if arm != "mujoco":
                            raise PegholeError("--arm-errors needs --arm mujoco (the kinematic stand-in is exact)")
                        true_kin = perturbed_kinematics(ArmKinematics.nominal(),
                                                        np.random.default_rng([seed, 0xA12]), KinematicErrors())
                    rep, data, truth = calibrate_in_sim(cfg, np.random.default_rng(seed), he_cfg=he_cfg, K=K,
                                                        dist=dist, drive=sim_arm_drive(arm, seed, true_kin))
                    joints = {s.name: s.q_measured for s in data.samples}
                    if arm_kinematics is None:
                        arm_kinematics = arm_errors
                if save_images is not None:
                    import cv2

                    save_images.mkdir(parents=True, exist_ok=True)
                    for s in data.samples:
                        cv2.imwrite(str(save_images / f"{s.name}.png"), s.image)
                    io.save_robot_poses(save_images / "robot_poses.yaml",
                                        {f"{s.name}.png": s.T_base_flange for s in data.samples},
                                        {f"{s.name}.png": s.q_measured for s in data.samples})
            else:
                default_target = None
                if robot_poses is None:
                    raise PegholeError("real data needs --robot-poses FILE (YAML, CSV or rct cal_data.yaml)")
                import yaml

                doc = yaml.safe_load(robot_poses.read_text()) if robot_poses.suffix.lower() != ".csv" else None
                if isinstance(doc, dict) and "data" in doc:  # rct: images and target from its cal_data.yaml
                    imgs, pose_map, default_target = io.load_rct(robot_poses)
                    if images is not None:
                        imgs = io.load_images(images)
                    src = str(robot_poses)
                else:
                    if images is None:
                        raise PegholeError("real data needs --images DIR")
                    imgs, pose_map, src = io.load_images(images), io.load_robot_poses(robot_poses), str(images)
                io.match_images_and_poses(imgs, pose_map, src, str(robot_poses))
                tgt = _target(target, cols, rows, square_mm, marker_mm, pitch_mm, default=default_target)
                with _stage(console, f"detecting the target in {len(imgs)} images"):
                    dets = {n: tgt.detect(im) for n, im in imgs.items()}
                with _stage(console, "solving every AX = XB method, refining each, filtering stations"):
                    rep = calibrate_hand_eye(dets, pose_map, mount.value, image_size=image_size_of(imgs), K=K,
                                             dist=dist, cfg=he_cfg)
                joints = {}
                if arm_kinematics is not False:  # asked for, or (None) on where every pose carries its readings
                    try:
                        joints = io.load_joint_readings(robot_poses)
                    except CalibrationError:
                        if arm_kinematics:
                            raise
                    arm_kinematics = bool(joints)
            kin_fit = _arm_geometry(console, rep, joints) if arm_kinematics else None
        _show_warnings(caught, console)
    except (PegholeError, ValidationError) as e:
        _fail(e)
    fig = report_figures(rep)
    table = Table(title=f"hand-eye {mount.value}, {len(rep.names)} samples")
    for c in ("method", "E mm", "E filt mm", "rm"):
        table.add_column(c, justify="right")
    if truth:
        for c in ("err mm", "err °", "filt mm", "filt °"):
            table.add_column(c, justify="right")
    for m, r in rep.methods.items():
        row = [m + (" *" if m == rep.method.split("+")[0] else ""), f"{r.E_m * 1e3:.3f}", f"{r.E_filtered_m * 1e3:.3f}",
               str(len(r.removed))]
        if truth:
            t = truth["methods"][m]
            row += [f"{t['translation_error_mm']:.3f}", f"{t['rotation_error_deg']:.4f}",
                    f"{t['filtered_translation_error_mm']:.3f}", f"{t['filtered_rotation_error_deg']:.4f}"]
        table.add_row(*row)
    console.print(table)
    if rep.refined:
        console.print("refined chain RMS per closed-form start (the lowest wins): "
                      + ", ".join(f"{m} {f.rms:.3f} px" for m, f in rep.refined.items()))
        st = Table(title=f"stations: the result's chain reprojection with the reported robot poses ({rep.method})")
        corr = rep.station_correction_m_rad
        cols = ("station", "px") + (("robot fix mm", "robot fix °") if corr else ()) + ("status",)
        for c in cols:
            st.add_column(c, justify="left" if c == "status" else "right")
        for n in rep.names:
            fix = [f"{corr[n][0] * 1e3:.3f}", f"{np.degrees(corr[n][1]):.4f}"] if corr and n in corr else \
                (["", ""] if corr else [])
            st.add_row(n, f"{rep.station_px[n]:.3f}", *fix,
                       f"removed: {rep.removal_reasons[n]}" if n in rep.removal_reasons else "kept")
        console.print(st)
        if rep.flipped:
            console.print(f"symmetric board: labeling turned by 180° in {', '.join(rep.flipped)} (from the robot's motions)")
    if rep.bundle is not None:
        b = rep.bundle
        est = robot_sigma_mm is None and robot_sigma_deg is None
        console.print(f"bundle adjustment: pixel noise {b.px_sigma:.3f} px, robot noise "
                      f"{b.robot_sigma[0] * 1e3:.3f} mm / {np.degrees(b.robot_sigma[1]):.4f}° per axis"
                      + (" (estimated)" if est else " (given)")
                      + ("; kept" if not rep.bundle_note else "; not kept (the plain chain is the result)"))
    console.print(f"removed by filtering ({rep.method}): {', '.join(rep.removed) or 'none'}")
    x_name = "T_flange_cam" if mount == MountOpt.in_hand else "T_base_cam"
    from scipy.spatial.transform import Rotation

    X = rep.result.X if kin_fit is None else kin_fit.X
    console.print(f"{x_name}: t = {np.round(X[:3, 3] * 1e3, 2).tolist()} mm, rotvec = "
                  f"{np.round(np.degrees(Rotation.from_matrix(X[:3, :3]).as_rotvec()), 3).tolist()} deg; "
                  f"E = {rep.E_m * 1e3:.3f} mm ({rep.method})")
    doc = {"method": rep.method, "reprojection_error_mm": rep.E_m * 1e3, "removed_samples": list(rep.removed),
           "reprojection_error_unfiltered_mm": fig["reprojection_error_unfiltered_mm"], "mount": mount.value,
           "samples": len(rep.names), "methods": fig["methods"],
           "station_chain_px": fig["station_chain_px"], "removal_reasons": fig["removal_reasons"],
           "refined_chain_rms_px": fig["refined_chain_rms_px"], "bundle": fig["bundle"],
           "station_robot_correction": fig["station_robot_correction"]}
    if truth:
        doc.update({k: truth[k] for k in ("translation_error_mm", "rotation_error_deg")})
        doc["point_to_point_error_mm"] = truth.get("point_to_point_error_mm")
        doc["corrupted_samples"] = truth["corrupted_samples"]
        for m, t in truth["methods"].items():
            doc["methods"][m].update(t)
        fig.update({k: v for k, v in truth.items() if k != "methods"})
        console.print(f"against the true mount: {truth['translation_error_mm']:.3f} mm, "
                      f"{truth['rotation_error_deg']:.4f}° (nominal CAD mount: "
                      f"{truth['nominal_translation_error_mm']:.2f} mm, "
                      f"{truth['nominal_rotation_error_deg']:.3f}°)")
    if kin_fit is not None:
        doc["arm_kinematics"] = kin_fit.summary()
        if sim and true_kin is not None:
            doc["arm_kinematics"]["true_joint_offset_deg"] = np.round(np.degrees(true_kin.joint_ref), 4).tolist()
            dX = kin_fit.X[:3, 3] - data.T_mount_true[:3, 3]
            doc["arm_kinematics"]["translation_error_mm"] = float(np.linalg.norm(dX) * 1e3)
    if not sim:  # real data: is the target's printed size right? (the robot carries the metric scale)
        from peghole.calibration.pipeline import check_target_scale

        sc = check_target_scale(rep)
        fig["target_scale"], fig["target_scale_std"] = sc.scale, sc.scale_std
        fig["chain_reprojection_rms_px"] = sc.rms_px
        console.print(f"chain vs per-image PnP: {fig['pnp_agreement_mm']:.1f} mm, {fig['pnp_agreement_deg']:.2f}° "
                      f"(mean); target scale from the robot: {sc.scale:.4f} ± {sc.scale_std:.4f} "
                      f"(chain reprojection {sc.rms_px:.2f} px)")
        if abs(sc.scale - 1.0) > max(0.01, 5 * sc.scale_std):
            console.print(f"[yellow]warning:[/] the target seems {100 * (sc.scale - 1):+.1f} % off its specified size; "
                          "measure the printed target")
        doc.update({k: fig[k] for k in ("target_scale", "target_scale_std", "chain_reprojection_rms_px",
                                        "pnp_agreement_mm", "pnp_agreement_deg")})
    if out is not None:
        intr_info = {}
        if rep.intrinsics is not None:
            intr_info = {"rms_px": rep.intrinsics.rms_px, "view_rms_px": rep.intrinsics.view_rms_px,
                         "rejected_views": rep.intrinsics.rejected}
        from peghole.sensors.camera import Intrinsics

        w, h = (rep.intrinsics.intrinsics.width, rep.intrinsics.intrinsics.height) if rep.intrinsics else \
            (cal.intrinsics.width, cal.intrinsics.height)
        Kc = Intrinsics(w, h, rep.K[0, 0], rep.K[1, 1], rep.K[0, 2], rep.K[1, 2])
        io.save_calibration(out, intrinsics=Kc, dist=rep.dist, mount=mount.value, method=rep.method,
                            X=X, Y=rep.result.Y if kin_fit is None else kin_fit.Y, figures=fig, samples=rep.names,
                            intrinsics_info=intr_info, arm_kinematics=None if kin_fit is None else kin_fit.kinematics,
                            arm_figures=None if kin_fit is None else doc["arm_kinematics"])
        png = io.plot_report(rep, out.with_suffix(".png"))
        console.print(f"wrote {out} and {png}")
    _write_json(json_path, doc)


def _arm_geometry(console, rep, joints: dict):
    """The arm's joint zeros and link offsets with X on the kept stations' images (``--arm-kinematics``)."""
    import numpy as np

    from peghole.calibration.arm_kinematics import calibrate_kinematics
    from peghole.config import KinematicErrors
    from peghole.errors import PegholeError

    names = list(rep.kept_names or rep.names)
    missing = [n for n in names if n not in joints]
    if missing:
        raise PegholeError(f"--arm-kinematics: no joint readings for {', '.join(missing[:5])}"
                           + (" ..." if len(missing) > 5 else "") + " (joints_rad in the robot-pose YAML)")
    prior = KinematicErrors()  # an uncalibrated FR3's accuracy class (config.KinematicErrors)
    with _stage(console, f"calibrating the arm's geometry with X on {len(names)} stations"):
        fit = calibrate_kinematics(rep.result.X, rep.result.Y, np.array([joints[n] for n in names]),
                                   [rep.detections[n].image_points for n in names],
                                   [rep.detections[n].object_points for n in names], rep.K, rep.dist,
                                   joint_sigma_deg=prior.joint_offset_deg, link_sigma_m=prior.link_offset_m,
                                   mount=rep.mount)
    console.print(f"arm geometry: chain reprojection {fit.rms_px_nominal:.3f} px (nominal arm) -> {fit.rms_px:.3f} px "
                  f"(detector noise {fit.px_sigma:.3f} px); joint zeros "
                  + ", ".join(f"{d:+.4f}±{s:.4f}°" for d, s in zip(fit.joint_offset_deg, fit.sigma_joint_deg))
                  + f"; the flange moves {fit.flange_change_mm:.3f} mm RMS over the stations")
    return fit


def _stage(console, text: str):
    """The current stage: a live status on a terminal, one plain line otherwise."""
    import contextlib
    import sys

    if console.is_terminal:
        return console.status(text)
    print(text, file=sys.stderr, flush=True)
    return contextlib.nullcontext()
