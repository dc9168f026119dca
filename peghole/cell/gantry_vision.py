"""The gantry cell's vision: its cameras' images (ray cast or MuJoCo), the templates learned
once per cell, matching + render-and-compare refinement, table poses, peg heights from the side
camera."""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from peghole.cell.gantry_calibrate import calibrated_cell, ideal_pixels_to_plane, plane_at_z, undistort
from peghole.cell.gantry_config import GantryCellConfig
from peghole.cell.gantry_refine import prepare_views, refine_by_render
from peghole.perception.template import (
    Match,
    Template,
    TemplateNotFound,
    learn_template,
    match_all,
    match_template,
    recentre,
)
from peghole.sensors.shaded import Camera, ShadingConfig, render_shaded
from peghole.sim.gantry import SYMMETRY, GantryScene, GantrySceneConfig, GantrySim, ObjectPose


def cell_sim(scene: GantryScene, cfg: "GantryCellConfig", settle_s: float = 0.3) -> GantrySim:
    """The MuJoCo gantry of a scene; with ``renderer="mujoco"`` its model carries the cameras."""
    rig = None
    if cfg.renderer == "mujoco":
        from peghole.sensors.mujoco_gray import rig as mujoco_rig

        rig = mujoco_rig({"top": cfg.top.camera(), "side": cfg.side.camera()}, cfg.shading)
    return GantrySim(scene, cfg.kinematics, settle_s=settle_s, rig=rig)


def render_camera(sim: GantrySim, which: str, cfg: "GantryCellConfig", rng: np.random.Generator,
            shading: ShadingConfig | None = None, roi: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """The true ``which`` camera's (top, side) uint8 image of the sim's scene (zero outside ``roi``)."""
    cam = (cfg.top if which == "top" else cfg.side).camera()
    sh = shading or cfg.shading
    if cfg.renderer == "raycast":
        if roi is None:
            return render_shaded(sim.geoms_for_render(), cam, sh, rng)
        img = np.zeros((cam.K.height, cam.K.width), np.uint8)
        img[roi[1]:roi[3], roi[0]:roi[2]] = render_shaded(sim.geoms_for_render(), cam, sh, rng, roi)
        return img
    from peghole.sensors.mujoco_gray import MujocoGrayCamera

    r = MujocoGrayCamera(sim.model)
    try:
        img = r.render(sim.data, which, cam, sh, rng)
    finally:
        r.close()
    if roi is not None:
        out = np.zeros_like(img)
        out[roi[1]:roi[3], roi[0]:roi[2]] = img[roi[1]:roi[3], roi[0]:roi[2]]
        img = out
    return img


def face_z(name: str, sc: GantrySceneConfig) -> float:
    """Height of the face the top camera matches: a peg's top, a hole's entry."""
    return sc.peg_length_m if name.startswith("peg_") else sc.hole_depth_m


def table_pose(top_cal: Camera, m: Match, template: Template, z: float) -> tuple[np.ndarray, float]:
    """(x, y) and yaw on the plane at height ``z`` of a match in the undistorted top image."""
    d = m.direction_img(template)
    uv = np.array([m.centre_px, m.centre_px + 8.0 * np.array([np.cos(d), np.sin(d)])])
    w = ideal_pixels_to_plane(top_cal, uv, plane_at_z(z))
    return w[0, :2], float(np.arctan2(*(w[1] - w[0])[:2][::-1]))


@lru_cache(maxsize=4)
def learned_templates(cfg_json: str) -> dict[str, Template]:
    """One fused template per object, learned from ``template_views`` renders of the object alone
    at yaw 0 on the optical axis (its centre on the principal point's ray), each with its own
    brightness and noise draw, so that no side wall (peg) or inner wall (hole) is baked in."""
    cfg = GantryCellConfig.model_validate_json(cfg_json)
    top_cal, _, _ = calibrated_cell(cfg_json)
    sc = cfg.scene
    rng = np.random.default_rng(cfg.calib_seed + 1)
    r = int(np.ceil(cfg.template_half_px * np.sqrt(2.0))) + 12
    cx, cy = top_cal.K.cx, top_cal.K.cy
    roi = (int(cx) - r, int(cy) - r, int(cx) + r + 1, int(cy) + r + 1)
    shading = cfg.shading.model_copy(update={"supersample": 4})
    out = {}
    for kind in ("peg", "hole"):
        for s in sc.shapes:
            name = f"{kind}_{s}"
            z = face_z(name, sc)
            xy_c = ideal_pixels_to_plane(top_cal, np.array([[cx, cy]]), plane_at_z(z))[0, :2]
            images, centres = [], []
            for k in range(cfg.template_views):
                # sub-pixel jitter on a grid over one pixel, so the renderer's edge quantisation
                # (super-samples) averages out instead of biasing the template's centre
                jit = (np.array([k % 3, (k // 3) % 3]) / 3.0 + rng.uniform(0, 1 / 3.0, 2) - 0.5) / top_cal.K.fx * (
                    top_cal.T_world_cam[2, 3] - z)
                o = ObjectPose(name, s, kind, xy_c + jit, 0.0)
                sim = cell_sim(GantryScene(sc, [o] if kind == "peg" else [], [o] if kind == "hole" else []), cfg, 0.0)
                images.append(undistort(render_camera(sim, "top", cfg, rng, shading, roi), top_cal))
                centres.append(top_cal.project_ideal(np.array([[o.xy[0], o.xy[1], z]]))[0])
            p = np.array([[xy_c[0], xy_c[1], z], [xy_c[0] + 0.005, xy_c[1], z]])
            uv = top_cal.project_ideal(p)
            a0 = float(np.arctan2(*(uv[1] - uv[0])[::-1]))
            period = 360.0 / SYMMETRY[s] if SYMMETRY[s] else 0.0
            t = learn_template(name, images, centres, cfg.template_half_px, period, a0)
            if period > 0 and cfg.template_turn_views > 0:
                # the object turned by half a period (180° keyed, 45° square, 30° hex): where the
                # turned template finds it says how far the template's centre is off its centre
                # of rotation (the calibrated camera's projection at the face's height is ~0.13 px
                # off the true one, and a turned template would carry that offset round)
                t.warm(cfg.match)
                offs, angs = [], []
                for k in range(cfg.template_turn_views):
                    jit = (rng.uniform(-0.5, 0.5, 2)) / top_cal.K.fx * (top_cal.T_world_cam[2, 3] - z)
                    o = ObjectPose(name, s, kind, xy_c + jit, np.radians(0.5 * period))
                    sim = cell_sim(GantryScene(sc, [o] if kind == "peg" else [], [o] if kind == "hole" else []), cfg, 0.0)
                    m = match_template(undistort(render_camera(sim, "top", cfg, rng, shading, roi), top_cal), t, cfg.match)
                    offs.append(m.centre_px - top_cal.project_ideal(np.array([[o.xy[0], o.xy[1], z]]))[0])
                    angs.append(m.angle_deg)
                t = recentre(t, np.mean(offs, axis=0), float(np.mean(angs)))
            t.warm(cfg.match)
            out[name] = t
    return out


def side_height(side: Camera, img_side: np.ndarray, xy: np.ndarray, apothem: float,
                z_range=(0.004, 0.07)) -> float | None:
    """Height (m) of the top of the object standing at table point ``xy``: the top edge of its
    silhouette along the vertical line through its front face, in the side image (sub-sample)."""
    y_front = xy[1] - apothem * np.sign(xy[1] - side.T_world_cam[1, 3])
    zs = np.linspace(*z_range, 300)
    uv = side.project(np.column_stack([np.full_like(zs, xy[0]), np.full_like(zs, y_front), zs]))
    prof = cv2.remap(img_side.astype(np.float32), uv[:, 0].astype(np.float32).reshape(1, -1),
                     uv[:, 1].astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR).ravel()
    fg = np.median(prof[(zs > 0.018) & (zs < 0.028)])
    bg = np.median(prof[zs > 0.06])
    if abs(fg - bg) < 10:
        return None
    mid = 0.5 * (fg + bg)
    above = (prof - mid) * np.sign(fg - bg) > 0
    idx = np.nonzero(above)[0]
    if len(idx) == 0 or idx[-1] == len(zs) - 1:
        return None
    i = idx[-1]
    f = (prof[i] - mid) / (prof[i] - prof[i + 1])
    return float(zs[i] + f * (zs[i + 1] - zs[i]))


def hidden_in_side(side: Camera, xy: np.ndarray, others_xy: list[np.ndarray], sc: GantrySceneConfig) -> bool:
    """Whether another peg (found by the top camera at ``others_xy``) stands nearer to the side
    camera and overlaps this peg's columns in the side image: its top edge, seen from below the
    pegs' tops, is higher in the image than this peg's and would read as a taller peg (1-2.3 mm
    over 50 trials, 0.2-0.37 mm of table error through the top camera's ray)."""
    r = sc.peg_apothem_m + sc.key_protrusion_m
    eye = side.T_world_cam[:3, 3]

    def columns(p):
        u = side.project(np.array([[p[0] - r, p[1], sc.peg_length_m], [p[0] + r, p[1], sc.peg_length_m]]))[:, 0]
        return min(u), max(u)

    a0, a1 = columns(xy)
    d = np.linalg.norm(np.asarray(xy) - eye[:2])
    for q in others_xy:
        b0, b1 = columns(q)
        if np.linalg.norm(np.asarray(q) - eye[:2]) < d and b0 < a1 and a0 < b1:
            return True
    return False


def angle_error_deg(est: float, true: float, symmetry: int) -> float:
    if symmetry == 0:
        return 0.0
    p = 2 * np.pi / symmetry
    return float(np.degrees(abs((est - true + 0.5 * p) % p - 0.5 * p)))


def find_objects(und: np.ndarray, templates: dict[str, Template], top_cal: Camera, cfg: GantryCellConfig,
                 refined: list[str]) -> dict[str, Match | TemplateNotFound]:
    """The cell's vision on the undistorted top image: the NCC search over 360° for every
    template, then the objects ``refined`` corrected against views rendered at their poses."""
    matches = match_all(und, list(templates.values()), cfg.match, coarse=refined)
    und_f = und.astype(np.float32) if refined else None
    view_shading = cfg.shading.model_copy(update={"supersample": cfg.refine_supersample})
    for name in refined:
        m = matches[name]
        t, z = templates[name], face_z(name, cfg.scene)
        for _ in range(cfg.refine_passes if isinstance(m, Match) else 0):
            xy, yaw = table_pose(top_cal, m, t, z)
            r = refine_by_render(und_f, m, name, xy, yaw, z, top_cal, cfg.scene, view_shading, t.half, t.period_deg)
            if r is None:
                break
            # a view rendered where the object is not shows its walls from a slightly other side:
            # after a large correction the next pass renders it again at the corrected pose
            P = t.period_deg or 360.0
            moved = np.linalg.norm(r.centre_px - m.centre_px) > cfg.refine_again_px or \
                abs((r.angle_deg - m.angle_deg + 0.5 * P) % P - 0.5 * P) > cfg.refine_again_deg
            matches[name] = m = r
            if not moved:
                break
    return matches


def refined_names(cfg: GantryCellConfig, templates: dict[str, Template]) -> list[str]:
    """The objects the render-and-compare stage refines (their models built here, once)."""
    names = [n for n in templates if n in cfg.refine_objects] if cfg.refine == "render" else []
    prepare_views(cfg.scene, names)
    return names
