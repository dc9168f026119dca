"""What the gantry and plug cells saw, drawn over their images for the run folder (and the
Rerun recording): the gantry's undistorted top image with each found template's outline, centre
and angle beside the truth (``gantry_matches.png``); the plug camera's depth image with the
segmentation mask against the true one and B's CAD outline at the estimated and the true pose
(``plug_segmentation.png``).

A trial is a pure function of its config and seed, so the images are rendered again here from
the same seed (the first draws of ``gantry_job.run_gantry`` / ``plug_job.perceive``); the truth
rendered here is checked against the truth in the report, so a change in the order of the
trial's draws is an error here, never a picture of another scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from peghole.errors import PegholeError


# --------------------------------------------------------------------------- gantry


@dataclass
class GantryViews:
    top: np.ndarray  # (H, W) uint8, the top camera's raw (distorted) image
    undistorted: np.ndarray  # (H, W) uint8, as the matcher saw it
    top_camera: object  # the calibrated top camera (sensors.shaded.Camera)
    scene: object  # sim.gantry.GantryScene (the trial's truth)


def gantry_views(cfg, rep: dict) -> GantryViews:
    """The trial's top image again (the seed's scene, rendered as ``run_gantry`` does)."""
    from peghole.cell.gantry_calibrate import calibrated_cell, undistort
    from peghole.cell.gantry_vision import cell_sim, render_camera
    from peghole.sim.gantry import GantryScene

    cfg = cfg.model_copy(update={"seed": rep["seed"]})  # the run's seed (the config may hold another)
    cfg_cell = cfg.model_copy(update={"seed": 0, "missing": ()}).model_dump_json()
    top_cal, _, _ = calibrated_cell(cfg_cell)
    rng = np.random.default_rng(cfg.seed)
    scene = GantryScene.random(cfg.scene, rng)
    full = scene
    if cfg.missing:
        scene = GantryScene(cfg.scene, [p for p in scene.pegs if p.name not in cfg.missing],
                            [h for h in scene.holes if h.name not in cfg.missing])
    truth = {o.name: o for o in full.pegs + full.holes}
    for row in rep["objects"]:
        if "true_xy_mm" in row and np.linalg.norm(1e3 * truth[row["name"]].xy - row["true_xy_mm"]) > 0.01:
            raise PegholeError(f"gantry overlay: the scene rendered again for seed {cfg.seed} is not the trial's "
                               f"({row['name']} at {1e3 * truth[row['name']].xy} mm, the report says "
                               f"{row['true_xy_mm']}); gantry_job's draws changed order")
    top = render_camera(cell_sim(scene, cfg), "top", cfg, rng)
    return GantryViews(top, undistort(top, top_cal), top_cal, full)


def gantry_outlines(cfg, rep: dict, views: GantryViews) -> list[dict]:
    """Per object: name, found, and in the undistorted image the outline (n, 2) px, centre (2,)
    and a 15 mm direction tick for the estimate (when found) and the truth."""
    from peghole.cell.gantry_vision import face_z
    from peghole.sim.gantry import polygon

    sc = cfg.scene
    truth = {o.name: o for o in views.scene.pegs + views.scene.holes}
    cam = views.top_camera
    out = []
    for row in rep["objects"]:
        o = truth[row["name"]]
        apothem = sc.peg_apothem_m + (0.5 * sc.clearance_m if o.kind == "hole" else 0.0)
        z = face_z(o.name, sc)
        item = {"name": o.name, "found": row["found"], "inserted": row.get("inserted", False)}
        poses = {"truth": (o.xy, o.yaw, z)}
        if row["found"]:
            poses["estimate"] = (np.asarray(row["detected_xy_mm"]) * 1e-3, np.radians(row["detected_angle_deg"]),
                                 row["height_mm"] * 1e-3)
        for which, (xy, yaw, zz) in poses.items():
            c, s = np.cos(yaw), np.sin(yaw)
            R = np.array([[c, -s], [s, c]])
            poly = polygon(apothem, o.shape) @ R.T + xy
            tick = np.array([xy, xy + R @ np.array([0.015, 0.0])])
            pts = np.column_stack([np.vstack([poly, tick]), np.full(len(poly) + 2, zz)])
            uv = cam.project_ideal(pts)
            item[which] = {"outline_px": uv[:-2], "centre_px": uv[-2], "tick_px": uv[-2:]}
        item["angle_deg"] = row.get("detected_angle_deg")
        item["error_mm"] = row.get("position_error_mm")
        out.append(item)
    return out


def draw_gantry_matches(cfg, rep: dict, path: str | Path, views: GantryViews | None = None) -> Path:
    """gantry_matches.png: the undistorted top image; per object the found template's outline
    (green: inserted, orange: found, not inserted), centre and angle tick, the truth dashed white,
    and objects not found in red at their true place."""
    fig_plt = _pyplot()
    views = views or gantry_views(cfg, rep)
    items = gantry_outlines(cfg, rep, views)
    H, W = views.undistorted.shape[:2]
    fig, ax = fig_plt.subplots(figsize=(10, 10 * H / W + 0.6))
    ax.imshow(views.undistorted, cmap="gray", vmin=0, vmax=255)
    for it in items:
        t = it["truth"]
        ax.plot(*_closed(t["outline_px"]).T, "--", color="white", lw=0.8)
        if it["found"]:
            e = it["estimate"]
            color = "lime" if it["inserted"] else "orange"
            ax.plot(*_closed(e["outline_px"]).T, color=color, lw=1.2)
            ax.plot(*e["tick_px"].T, color=color, lw=1.2)
            ax.plot(*e["centre_px"], "+", color=color, ms=8)
            ax.annotate(f"{it['name']}\n{it['angle_deg']:.1f}°, {it['error_mm']:.2f} mm", e["centre_px"],
                        xytext=(14, -14), textcoords="offset points", color=color, fontsize=7,
                        bbox={"facecolor": "black", "alpha": 0.55, "pad": 1.0, "lw": 0})
        else:
            ax.plot(*_closed(t["outline_px"]).T, color="red", lw=1.2)
            ax.annotate(f"{it['name']}: not found", t["centre_px"], xytext=(12, -12), textcoords="offset points",
                        color="red", fontsize=7)
    from matplotlib.lines import Line2D

    ax.legend(handles=[Line2D([], [], color="lime", label="found, inserted"),
                       Line2D([], [], color="orange", label="found, not inserted"),
                       Line2D([], [], color="red", label="not found (true place)"),
                       Line2D([], [], color="white", ls="--", label="truth")],
              loc="lower right", fontsize=7, facecolor="0.3", labelcolor="white")
    ax.set(title=f"gantry cell, seed {rep['seed']}: template matches in the undistorted top image "
                 "(label: angle, position error)", xlim=(0, W), ylim=(H, 0))
    ax.title.set_fontsize(9)
    ax.axis("off")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    fig_plt.close(fig)
    return path


# --------------------------------------------------------------------------- plug


@dataclass
class PlugViews:
    depth: np.ndarray  # (H, W) float32, m (0: no return)
    label: np.ndarray  # (H, W) uint8, 1 where B truly is
    mask: np.ndarray  # (H, W) bool, what the segmenter said
    K: object  # sensors.camera.Intrinsics of the full image
    T_base_cam: np.ndarray  # the true camera pose
    T_cam_part_true: np.ndarray
    T_cam_part_estimated: np.ndarray
    scene: object  # perception.segment.scene.PlugScene


def plug_views(job, rep: dict, segmenter=None) -> PlugViews:
    """The trial's depth image, its true label and the segmenter's mask again (``perceive``'s
    first draws; the segmenter is loaded again unless given)."""
    from peghole.perception.segment.predict import load_segmenter, segment_full
    from peghole.perception.segment.scene import render_scene, sample_scene
    from peghole import spatial

    seed = rep["seed"]  # the run's seed (the config may hold another)
    _, r_scene, _ = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    scene = sample_scene(job.scene, r_scene)
    names = [o[0] for o in scene.objects]
    if names != rep["objects"]:
        raise PegholeError(f"plug overlay: the scene drawn again for seed {seed} holds {names}, the report "
                           f"{rep['objects']}; plug_job's draws changed order")
    depth, label = render_scene(job.scene, scene, r_scene, 1)
    if segmenter is None:
        segmenter = load_segmenter(job.segmenter, job.model_path, job.scene.camera.intrinsics(8))
    mask = segment_full(segmenter, depth, 8).astype(bool)
    T_base_cam = job.scene.T_base_cam()
    return PlugViews(depth, label, mask, job.scene.camera.intrinsics(1), T_base_cam,
                     spatial.invert(T_base_cam) @ scene.T_base_part, np.asarray(rep["T_cam_part_estimated"]), scene)


def _part_outlines_px(K, T_cam_part: np.ndarray) -> list[np.ndarray]:
    """B's CAD silhouette at the pose in the image: the outer and inner (bore) contours, each
    (n, 2) px (the projected triangles filled, then ``cv2.findContours``)."""
    import cv2

    from peghole.cad.plugs import plug_b

    mesh = plug_b().mesh
    p_cam = np.asarray(mesh.vertices) @ T_cam_part[:3, :3].T + T_cam_part[:3, 3]
    uv = np.round(K.project(p_cam) * 4).astype(np.int32)  # 1/4 px
    sil = np.zeros((K.height * 4, K.width * 4), np.uint8)
    for tri in uv[np.asarray(mesh.faces)]:  # one by one: fillPoly of many polygons leaves their overlaps empty
        cv2.fillConvexPoly(sil, tri, 255)
    contours, _ = cv2.findContours(sil, cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    return [c[:, 0, :] / 4.0 for c in contours if len(c) > 8]


def draw_plug(job, rep: dict, path: str | Path, views: PlugViews | None = None) -> Path:
    """plug_segmentation.png: (left) the depth image with the mask against the truth (green: B
    found, red: called B but is not, blue: B missed); (right) the depth image with B's CAD outline
    at the estimated pose (orange, dashed) and the true pose (cyan), and the bore axis of both."""
    from peghole.cad.plugs import bore_hole

    plt = _pyplot()
    views = views or plug_views(job, rep)
    d = np.where(views.depth > 0, views.depth, np.nan)
    tp, fp, fn = views.mask & (views.label > 0), views.mask & (views.label == 0), ~views.mask & (views.label > 0)
    rgba = np.zeros(views.depth.shape + (4,))
    rgba[tp] = (0.1, 0.9, 0.1, 0.55)
    rgba[fp] = (1.0, 0.1, 0.1, 0.7)
    rgba[fn] = (0.1, 0.3, 1.0, 0.7)
    ys, xs = np.nonzero(views.label | views.mask)
    pad = 60
    box = (max(xs.min() - pad, 0), min(xs.max() + pad, d.shape[1]), min(ys.max() + pad, d.shape[0]),
           max(ys.min() - pad, 0)) if len(xs) else None
    fig, ax = plt.subplots(1, 2, figsize=(13, 5.6))
    for a in ax:
        a.imshow(d, cmap="gray_r")
        a.set_xticks([])
        a.set_yticks([])
    ax[0].imshow(rgba)
    ax[0].set_title(f"segmentation ({rep['segmenter']}), Dice {rep['mask_dice']:.3f}: green B, red false B, "
                    "blue missed B", fontsize=8)
    hole = bore_hole()
    for T, color, name, lw, ls in ((views.T_cam_part_true, "cyan", "true pose", 2.2, "-"),
                                   (views.T_cam_part_estimated, "orange", "estimated pose", 1.0, "--")):
        for k, uv in enumerate(_part_outlines_px(views.K, T)):
            ax[1].plot(*np.vstack([uv, uv[:1]]).T, ls, color=color, lw=lw, label=f"{name}: CAD outline" if k == 0 else None)
        c = T[:3, :3] @ hole.center + T[:3, 3]
        a_ = T[:3, :3] @ hole.axis
        uv_axis = views.K.project(np.array([c, c + 0.03 * a_]))
        ax[1].plot(*uv_axis.T, ls, color=color, lw=lw, label=f"{name}: bore centre and axis (30 mm)")
        ax[1].plot(*uv_axis[0], "o", color=color, ms=3 + lw)
    ax[1].set_title(f"B's CAD at the estimated pose (orange) and the truth (cyan): off by "
                    f"{rep['pose_translation_error_mm']:.2f} mm / {rep['pose_rotation_error_deg']:.2f}°", fontsize=8)
    ax[1].legend(loc="lower right", fontsize=7)
    if box is not None:
        for a in ax:
            a.set_xlim(box[0], box[1])
            a.set_ylim(box[2], box[3])
    fig.suptitle(f"plug cell, seed {rep['seed']}: what the depth camera saw", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------


def _closed(uv: np.ndarray) -> np.ndarray:
    return np.vstack([uv, uv[:1]])


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
