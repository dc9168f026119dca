"""The 2D vision gantry cell of seed 001: calibrate, learn templates, find, pick, insert.

One trial (``run_gantry``), a pure function of its config and seed:

1. both cameras are calibrated on rendered chessboard views (``calibration.render`` +
   ``calibration.intrinsics``: k1, k2, k3 and the principal point), and placed in the table
   frame by one more view of the board lying on the table (top camera) or standing on it (side
   camera) at a known gantry position (``calibration.intrinsics.target_pose``);
2. templates are learned from three images of a reference layout (one of each peg and hole at
   yaw 0, three brightnesses) and fused (``perception.template``);
3. the trial's scene is rendered by both cameras (ray cast, ``sensors.shaded``); the top image is
   undistorted with the calibrated model and every template is matched over 360°;
4. a peg's (u, v) becomes a table point by intersecting its ray with the plane of the peg's top
   face, whose height the side camera measures (the silhouette's top edge along the peg's
   vertical line); a hole's with the plane of its entry;
5. the gantry runs seed 001's steps (i)-(v) for each peg through the logging pulse driver,
   which the MuJoCo gantry executes; the insertion is judged from MuJoCo's state (the peg's
   tip depth in its hole).

Calibration and templates depend only on the cell (not on the trial), so they are cached per
process. Lengths are metres inside; the report is in mm and degrees.
"""

from __future__ import annotations

import time

import numpy as np

from peghole.cell.gantry_calibrate import calibrated_cell, ideal_pixels_to_plane, plane_at_z, undistort
from peghole.cell.gantry_config import GantryCellConfig
from peghole.cell.gantry_vision import (
    angle_error_deg,
    cell_sim,
    face_z,
    find_objects,
    hidden_in_side,
    learned_templates,
    refined_names,
    render_camera,
    side_height,
    table_pose,
)
from peghole.errors import PegholeError
from peghole.perception.template import Match, TemplateNotFound
from peghole.robots.gantry import Gantry, LoggingDriver, PegTask, pick_and_insert
from peghole.sim.gantry import SYMMETRY, GantryScene, GantrySceneConfig, ObjectPose


def run_gantry(cfg: GantryCellConfig = GantryCellConfig()) -> dict:
    """One trial of the cell; returns the report (mm, degrees, pulses)."""
    t_start = time.perf_counter()
    cfg_cell = cfg.model_copy(update={"seed": 0, "missing": ()}).model_dump_json()
    top_cal, side_cal, cal_info = calibrated_cell(cfg_cell)
    templates = learned_templates(cfg_cell)
    rng = np.random.default_rng(cfg.seed)
    sc = cfg.scene
    scene = GantryScene.random(sc, rng)
    full_scene = scene
    if cfg.missing:
        scene = GantryScene(sc, [p for p in scene.pegs if p.name not in cfg.missing],
                            [h for h in scene.holes if h.name not in cfg.missing])
    sim = cell_sim(scene, cfg)
    refined = refined_names(cfg, templates)  # the parts' models, built once per cell like the templates
    img_top = render_camera(sim, "top", cfg, rng)
    img_side = render_camera(sim, "side", cfg, rng)
    t0, c0 = time.perf_counter(), time.process_time()
    und = undistort(img_top, top_cal)
    matches = find_objects(und, templates, top_cal, cfg, refined)
    t_match, c_match = time.perf_counter() - t0, time.process_time() - c0
    truth = {o.name: o for o in full_scene.pegs + full_scene.holes}
    est: dict[str, dict] = {}
    pegs_xy = {n: ideal_pixels_to_plane(top_cal, m.centre_px, plane_at_z(face_z(n, sc)))[0, :2]
               for n, m in matches.items() if n.startswith("peg_") and isinstance(m, Match)}
    for name, m in matches.items():
        o = truth[name]
        if isinstance(m, TemplateNotFound):
            est[name] = {"found": False, "best_score": m.best_score, "reason": str(m)}
            continue
        z, z_source = face_z(name, sc), "model"
        if name in pegs_xy and cfg.use_side_height:
            xy0 = pegs_xy[name]
            others = [p for n, p in pegs_xy.items() if n != name]
            h = None if hidden_in_side(side_cal, xy0, others, sc) else side_height(side_cal, img_side, xy0, sc.peg_apothem_m)
            if h is not None and abs(h - z) < 0.01:
                z, z_source = h, "side camera"
        xy, yaw = table_pose(top_cal, m, templates[name], z)
        est[name] = {"found": True, "xy": xy, "z": z, "z_source": z_source, "yaw": yaw, "score": m.score,
                     "uv": m.centre_px, "px_error": float(np.linalg.norm(m.centre_px - cfg_true_uv(cfg, o, sc)))}
    driver = LoggingDriver(sink=sim)
    gantry = Gantry(driver, cfg.kinematics)
    objects, per_peg = [], []
    for s in sc.shapes:
        pn, hn = f"peg_{s}", f"hole_{s}"
        ep, eh = est[pn], est[hn]
        entry = {"shape": s, "inserted": False, "pulses": None, "error": None}
        if ep["found"] and eh["found"]:
            n0 = len(driver.log)
            task = PegTask(pn, SYMMETRY[s], ep["xy"], ep["yaw"], ep["z"], eh["xy"], eh["yaw"])
            try:
                sent = pick_and_insert(gantry, task, cfg.sequence)
                depth, lateral = sim.insertion_depth(pn, truth[hn])
                entry.update(inserted=bool(depth > 0.8 * sc.hole_depth_m and lateral < 0.002),
                             depth_mm=1e3 * depth, pulses=sent,
                             commands=len(driver.log) - n0)
            except PegholeError as e:
                entry["error"] = str(e)
        else:
            entry["error"] = "not found: " + "; ".join(est[n]["reason"] for n in (pn, hn) if not est[n]["found"])
        per_peg.append(entry)
        for n in (pn, hn):
            o, e = truth[n], est[n]
            row = {"name": n, "found": e["found"], "inserted": entry["inserted"]}
            if e["found"]:
                row.update(true_xy_mm=(1e3 * o.xy).round(3).tolist(), detected_xy_mm=(1e3 * e["xy"]).round(3).tolist(),
                           position_error_mm=float(1e3 * np.linalg.norm(e["xy"] - o.xy)),
                           true_angle_deg=float(np.degrees(o.yaw) % 360), detected_angle_deg=float(np.degrees(e["yaw"]) % 360),
                           angle_error_deg=angle_error_deg(e["yaw"], o.yaw, SYMMETRY[o.shape]),
                           angle_defined=SYMMETRY[o.shape] != 0, px_error=e["px_error"], score=e["score"],
                           height_mm=1e3 * e["z"], height_from=e["z_source"])
            else:
                row.update(position_error_mm=None, angle_error_deg=None, best_score=e["best_score"])
            objects.append(row)
    return {"seed": cfg.seed, "objects": objects, "pegs": per_peg, "pulse_totals": driver.pulse_totals(),
            "n_commands": len(driver.log), "match_time_s": t_match, "match_cpu_s": c_match, "calibration": cal_info,
            "sim_steps": sim.steps, "wall_s": time.perf_counter() - t_start}


def cfg_true_uv(cfg: GantryCellConfig, o: ObjectPose, sc: GantrySceneConfig) -> np.ndarray:
    """Where the object's centre truly lies in the undistorted top image (true camera, ideal pinhole)."""
    return cfg.top.camera().project_ideal(np.array([[o.xy[0], o.xy[1], face_z(o.name, sc)]]))[0]
