"""``peghole run --cell plug``: seed 002's cell. A fixed structured-light camera sees workpiece B
among distractors; the depth image is segmented (attention U-net by default), B's 6D pose
estimated (Open3D RANSAC + ICP by default, SAC-IA optional), taken to the base frame through the
eye-to-hand calibration, and the robot mates A (the held peg) into B's bore with the insertion
skill in the MuJoCo workcell.

Eye-to-hand calibration (``calibration``): ``simulated`` runs a whole simulated eye-to-hand
session (``peghole.calibration.sim.calibrate_in_sim``, mount "to-hand": the board on the flange,
20 views, OpenCV AX = ZB, leave-one-out filtering) and carries its error in the calibrated
camera's frame, D = X_true^-1 X_est, over to the structured-light camera (believed T_base_cam =
true T_base_cam D); ``error`` draws D with the given RMS translation / rotation (cheaper, for
tests and benchmarks that calibrate once). The workcell holds B and, with ``distractors_in_workcell``
(default), the scene's distractors as static convex hulls (issue #22: the hand and the peg
collide with them; a tube's bore is filled). B's bore is keyed there (issue #22: the 3.0 x 1.5 mm slot, A's rib 0.4 mm smaller in
width and reach, ``workcell.key_clearance_m``): the perceived key direction is the skill's
hole x_axis (symmetry 1), the approach turns the peg's rib onto it (the square pegs' rotation,
``control/skill.py``), the rotation search adds its ±3 deg. The rib goes in with the peg within
±1.1 deg of the slot centred in the bore, ±2.4 deg pushed across the bore's 0.25 mm radial play.
The wrist starts ``start_yaw_deg`` from the key (the approach turns it); a key needing joint 7
past ±120 deg is reached with A taken turned by 180 deg in the hand (rib on the hand's -x: a
two-finger grasp holds either way), so every key angle is within the wrist's ±172.8 deg.
``key_error_deg`` turns the key direction handed to the skill (a wrong estimate: the jam test).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from peghole import spatial
from peghole.config import PoseError
from peghole.control.skill import SkillConfig
from peghole.perception.plug_pose import PoseConfig
from peghole.perception.segment.predict import NetName
from peghole.perception.segment.scene import PlugSceneConfig
from peghole.sim.workcell import WorkcellConfig


#: the rib's most turn within the slot (deg): 0.2 mm side play at 10.85 mm plus the peg's 0.25 mm
#: radial play in the bore at 10.3 mm (module docstring); an inserted peg beyond it is not "aligned"
KEY_ALIGNED_DEG = 2.5


class PlugJob(BaseModel):
    model_config = ConfigDict(extra="forbid")

    seed: int = 0
    segmenter: NetName | Literal["geometric"] = "attention_unet"
    model_path: str | None = Field(None, description="checkpoint; the shipped default when None")
    scene: PlugSceneConfig = Field(default_factory=PlugSceneConfig)
    pose: PoseConfig = Field(default_factory=PoseConfig)
    calibration: Literal["simulated", "error"] = "simulated"
    calibration_error: PoseError = Field(PoseError(translation_m=0.0001, rotation_deg=0.02),
                                         description="for calibration='error': believed vs true camera pose")
    min_depth_m: float = Field(0.007, gt=0.0, description="true depth that counts as inserted, m")
    insert: bool = Field(True, description="run the insertion (False: perception only)")
    workcell: WorkcellConfig = Field(default_factory=WorkcellConfig, validate_default=True)  # plug A's sharp rib
    skill: SkillConfig = Field(default_factory=SkillConfig)
    start_above_m: float = Field(0.06, gt=0.005, description="the insertion starts this far above the bore, m")
    start_yaw_deg: float = Field(30.0, ge=0.0, le=90.0, description="the wrist starts this far from the "
                                 "perceived key (towards joint 7's middle); the approach turns the peg onto it")
    distractors_in_workcell: bool = Field(True, description="the scene's distractors in MuJoCo too (convex hulls)")
    key_error_deg: float = Field(0.0, ge=-180.0, le=180.0, description="added to the perceived key angle "
                                 "(about the bore axis) before the skill gets it: a deliberately wrong key (tests)")

    @field_validator("workcell")
    @classmethod
    def _sharp_rib(cls, wc: WorkcellConfig) -> WorkcellConfig:
        """Plug A's rib is sharp (as cad/plugs.py draws it and as the cell was measured) unless the
        job says otherwise: a ``workcell`` section that leaves ``key_chamfer_m`` out keeps 0."""
        return wc if "key_chamfer_m" in wc.model_fields_set else wc.model_copy(update={"key_chamfer_m": 0.0})


def believed_camera(job: PlugJob, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """(believed T_base_cam, calibration report) of the cell's structured-light camera."""
    T_true = job.scene.T_base_cam()
    if job.calibration == "simulated":
        from peghole.calibration.sim import SimCalibrationConfig, calibrate_in_sim

        rep, data, truth = calibrate_in_sim(SimCalibrationConfig(mount="to-hand"), rng)
        D = spatial.invert(data.T_mount_true) @ rep.result.X
        info = {"method": "simulated eye-to-hand session", "translation_error_mm": truth["translation_error_mm"],
                "rotation_error_deg": truth["rotation_error_deg"]}
    else:
        D = job.calibration_error.draw(rng)
        info = {"method": "drawn error"}
    T_bel = T_true @ D
    t, r = spatial.pose_error(T_true, T_bel)
    info.update({"camera_translation_error_mm": t * 1e3, "camera_rotation_error_deg": float(np.degrees(r))})
    return T_bel, info


def perceive(job: PlugJob, segmenter, T_base_cam_believed: np.ndarray, rng: np.random.Generator) -> dict:
    """Render, segment, estimate the pose; the scene and all truth-vs-estimate numbers."""
    from peghole.cad.plugs import bore_hole
    from peghole.perception.plug_pose import estimate_pose, table_plane_in_camera
    from peghole.perception.segment.metrics import confusion, dice
    from peghole.perception.segment.predict import segment_full
    from peghole.perception.segment.scene import render_scene, sample_scene
    from peghole.sensors.camera import points_from_depth

    cfg = job.scene
    t = {}
    t0 = time.perf_counter()
    scene = sample_scene(cfg, rng)
    depth, label = render_scene(cfg, scene, rng, 1)
    t["render"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    mask = segment_full(segmenter, depth, 8)
    t["segment"] = time.perf_counter() - t0
    K = cfg.camera.intrinsics(1)
    from peghole.sensors.plug_sensor import on_stride

    # the pose sees every n-th pixel: a D435's or a ToF's density (sensors/plug_sensor.py)
    pts, idx = points_from_depth(np.where(on_stride(depth.shape, cfg.sensor.stride()), depth, 0.0), K)
    sel = mask.ravel()[idx]
    pose = estimate_pose(pts[sel], job.pose, "plug_b", table_plane_in_camera(T_base_cam_believed))
    t["pose"] = pose.timings_s["total"]
    T_cam_part_true = spatial.invert(cfg.T_base_cam()) @ scene.T_base_part
    et, er = spatial.pose_error(T_cam_part_true, pose.T_cam_part)
    T_base_part_est = T_base_cam_believed @ pose.T_cam_part
    hole = bore_hole()
    c_est = spatial.apply(T_base_part_est, hole.center[None])[0]
    c_true = spatial.apply(scene.T_base_part, hole.center[None])[0]
    a_est, a_true = spatial.rotate(T_base_part_est, hole.axis), spatial.rotate(scene.T_base_part, hole.axis)
    from peghole.cad.plugs import key_direction_b

    k_est, k_true = spatial.rotate(T_base_part_est, key_direction_b()), spatial.rotate(scene.T_base_part, key_direction_b())
    return {"scene": scene, "T_base_part_est": T_base_part_est, "mask_dice": dice(*confusion(mask, label > 0)),
            "objects": [o[0] for o in scene.objects], "pose_translation_error_mm": et * 1e3,
            "pose_rotation_error_deg": float(np.degrees(er)), "pose_fitness": pose.fitness,
            "hole_error_mm": float(np.linalg.norm(c_est - c_true) * 1e3),
            "axis_error_deg": float(np.degrees(spatial.angle_between(a_est, a_true))),
            "key_angle_deg": float(np.degrees(np.arctan2(k_est[1], k_est[0]))),
            "key_error_deg": float(np.degrees(spatial.angle_between(k_est, k_true))),
            "hole_estimate_m": c_est.tolist(), "axis_estimate": a_est.tolist(), "key_estimate": k_est.tolist(),
            "points": pose.n_points,
            "T_cam_part_estimated": np.asarray(pose.T_cam_part).tolist(),  # the overlays and the recording
            "timings_s": {**t, **{f"pose_{k}": v for k, v in pose.timings_s.items()}}}


def keyed_start(model, est, job: PlugJob) -> np.ndarray:
    """The start: the tip ``start_above_m`` over the perceived bore, joint 7 ``start_yaw_deg`` from
    the perceived key towards its range's middle (module docstring)."""
    from peghole.cell.insert_job import _ik_above
    from peghole.control.search import yaw_match

    q = _ik_above(model, est, job.start_above_m)
    T = model.fk(q, "tool")
    q7_key = float(np.mod(q[6] + yaw_match(T[:3, 0], est.x_axis, T[:3, 2], 1) + np.pi, 2 * np.pi) - np.pi)
    q = q.copy()
    q[6] = q7_key - np.sign(q7_key) * np.radians(job.start_yaw_deg)
    return q


def mate(job: PlugJob, T_base_part_true: np.ndarray, hole_center: np.ndarray, hole_axis: np.ndarray,
         rng: np.random.Generator, key_direction: np.ndarray | None = None, obstacles=()) -> dict:
    """The insertion of A into B's bore in the workcell from the perceived bore and key direction
    (base frame; None: the true one); ``obstacles``: the distractors, (name, mesh, T_base) each."""
    from peghole.cad.plugs import plug_b
    from peghole.cad.workpiece import Hole
    from peghole.cell.insert_job import _Recorder, keyed_grasp_turn
    from peghole.control.skill import InsertionSkill
    from peghole.robots import FR3Model, Payload
    from peghole.sim.workcell import Workcell

    wcfg = job.workcell.model_copy(deep=True)
    b = plug_b()
    bore = b.holes[0]
    a = np.asarray(hole_axis) / np.linalg.norm(hole_axis)
    k = spatial.rotate(T_base_part_true, bore.x_axis) if key_direction is None else np.asarray(key_direction, float)
    k = spatial.rotvec_to_matrix(a * np.radians(job.key_error_deg)) @ (k - (k @ a) * a)
    est = Hole("bore", np.asarray(hole_center), a, bore.diameter, bore.depth, x_axis=k, key=bore.key)
    # A is taken turned by 180 deg in the hand when its key would need joint 7 past +-120 deg (docstring)
    T_turn = keyed_grasp_turn(wcfg.grasp.nominal_T_flange_tip(), est, job.start_above_m)
    turned, T_turn = T_turn is not None, np.eye(4) if T_turn is None else T_turn
    T_nominal = wcfg.grasp.nominal_T_flange_tip() @ T_turn
    cell = Workcell(b, "bore", wcfg, rng, T_base_part=T_base_part_true,
                    T_flange_tip_true=wcfg.grasp.true_T_flange_tip(rng) @ T_turn, obstacles=obstacles)
    peg = cell.scene.peg
    com = T_nominal[:3, :3] @ np.array([0.0, 0.0, -0.5 * peg.length]) + T_nominal[:3, 3]
    model = FR3Model(T_flange_tool=T_nominal, payload=Payload(7850.0 * np.pi * peg.radius**2 * peg.length, com))
    cell.reset(keyed_start(model, est, job))
    rec = _Recorder(cell, False)
    w0 = time.perf_counter()
    skill = InsertionSkill(cell, model, est.center, est.axis, job.skill, monitor=rec, hole_x_axis=est.x_axis,
                           symmetry=1)
    res = skill.run()
    rec.close()
    depth = cell.released_depth if cell.released else cell.hole_depth()
    out_of_contact = not cell.robot_in_contact()
    ok = bool(res.success and cell.released and depth >= job.min_depth_m and out_of_contact)
    reason = res.failure_reason
    if res.success and not ok:
        reason = f"not inserted (true depth {depth * 1e3:.2f} mm, out of contact {out_of_contact})"
    key_off = cell.key_misalignment_deg()
    return {"success": ok, "failure_reason": reason, "search_s": float(res.search_s), "depth_mm": float(depth * 1e3),
            "key_misalignment_deg": key_off, "key_aligned": bool(ok and abs(key_off) <= KEY_ALIGNED_DEG),
            "wrist_turn_deg": float(np.degrees(skill.yaw_turn)), "grasp_turned": bool(turned),
            "sim_s": cell.time, "wall_s": time.perf_counter() - w0,
            "timeline": [{"phase": p.phase, "t_start_s": p.t_start, "t_end_s": p.t_end, "note": p.note}
                         for p in res.timeline]}


def run_plug(job: PlugJob, step: Callable[[str], None] | None = None, out: str | Path | None = None,
             segmenter=None, T_base_cam_believed: np.ndarray | None = None) -> dict:
    """One cycle (module docstring); ``segmenter`` / ``T_base_cam_believed`` reuse a loaded net and
    an existing calibration (benchmarks). Writes the run folder ``out``: report.json (this report)
    and config.yaml (the effective PlugJob, loadable with ``PlugJob(**yaml.safe_load(...))``)."""
    from peghole.perception.segment.predict import load_segmenter

    step = step or (lambda s: None)
    r_cal, r_scene, r_cell = (np.random.default_rng(s) for s in np.random.SeedSequence(job.seed).spawn(3))
    t0 = time.perf_counter()
    cal = {"method": "given"}
    if T_base_cam_believed is None:
        step("calibrate")
        T_base_cam_believed, cal = believed_camera(job, r_cal)
    t_cal = time.perf_counter() - t0
    step("segment")
    if segmenter is None:
        segmenter = load_segmenter(job.segmenter, job.model_path, job.scene.camera.intrinsics(8))
    p = perceive(job, segmenter, T_base_cam_believed, r_scene)
    rep = {"cell": "plug", "seed": job.seed, "segmenter": getattr(segmenter, "name", job.segmenter),
           "calibration": cal, **{k: v for k, v in p.items() if k not in ("scene", "T_base_part_est")}}
    rep["timings_s"]["calibrate"] = t_cal
    if job.insert:
        step("insert")
        rep["insertion"] = mate(job, p["scene"].T_base_part, np.array(p["hole_estimate_m"]), np.array(p["axis_estimate"]),
                                r_cell, np.array(p["key_estimate"]),
                                [o for o in p["scene"].objects if o[0] != "plug_b"] if job.distractors_in_workcell else ())
        rep["success"] = rep["insertion"]["success"]
    if out is not None:
        from peghole.config import write_config

        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(rep, indent=2, default=float))
        write_config(job, out / "config.yaml")
    return rep


def format_report(rep: dict) -> str:
    lines = [f"plug cell, seed {rep['seed']}: segmenter {rep['segmenter']}, objects {', '.join(rep['objects'])}",
             f"calibration ({rep['calibration']['method']}): camera pose off by "
             f"{rep['calibration'].get('camera_translation_error_mm', 0):.3f} mm / "
             f"{rep['calibration'].get('camera_rotation_error_deg', 0):.4f} deg",
             f"segmentation Dice {rep['mask_dice']:.3f}; pose error {rep['pose_translation_error_mm']:.3f} mm / "
             f"{rep['pose_rotation_error_deg']:.3f} deg (camera frame, fitness {rep['pose_fitness']:.2f}); bore "
             f"{rep['hole_error_mm']:.3f} mm / axis {rep['axis_error_deg']:.3f} deg (base frame); key at "
             f"{rep['key_angle_deg']:.1f} deg (off {rep['key_error_deg']:.2f} deg)"]
    t = rep["timings_s"]
    lines.append("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in t.items() if not k.startswith("pose_")))
    if "insertion" in rep:
        ins = rep["insertion"]
        lines.append(f"{'phase':10s} {'start (s)':>10s} {'end (s)':>10s}  note")
        for p in ins["timeline"]:
            lines.append(f"{p['phase']:10s} {p['t_start_s']:10.3f} {p['t_end_s']:10.3f}  {p['note']}")
        lines.append(("inserted" if ins["success"] else f"FAILED: {ins['failure_reason']}")
                     + f" (depth {ins['depth_mm']:.2f} mm, search {ins['search_s']:.2f} s, wall {ins['wall_s']:.1f} s); "
                     f"key: wrist turned {ins['wrist_turn_deg']:.1f} deg, rib {ins['key_misalignment_deg']:+.2f} deg "
                     f"from the slot{' (A turned in the hand)' if ins['grasp_turned'] else ''}")
    return "\n".join(lines)
