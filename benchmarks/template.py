"""Template matching and calibration of the gantry cell (issue 7): NCC vs plain cross-correlation
on the same images (position / angle error, misses, time per image, ratios); calibration error of
the seed's two models (point coordinates vs the grid / distortion model); peak memory.

    .venv/bin/python benchmarks/template.py [--images 20]

Images: the cell's ray-cast top views of random layouts (4 pegs + 4 holes, random yaws,
brightness gain 0.7-1.25, offset ±15, uneven light, noise), undistorted with the calibrated model;
pixel error against the true camera's ideal projection of each object's centre, angle error in
the image modulo the shape's symmetry (round left out). Both methods run the same coarse-to-fine
360° search (``perception.template``), only the score differs (TM_CCOEFF_NORMED vs TM_CCORR); the third row is
the cell's default, NCC then the render-and-compare refinement of the hex and keyed parts
(``cell/gantry_refine.py``).
Calibration: table-plane points over the whole workspace are projected by the true camera (with
its lens distortion) and mapped back by (a) the seed's "point coordinates" model, a homography
from the four outer corners of the board lying on the table, no distortion, and (b) the grid
model, the chessboard calibration with k1, k2, k3 and the principal point. The seed's figures:
matching 10 % (CC) vs 5 % (NCC) error; calibration ±4.5 mm vs ±2.5 mm. Whole-cell trials (insertion
rate): ``benchmarks/gantry.py``.
"""

from __future__ import annotations

import argparse
import resource
import time
import warnings

import cv2
import numpy as np

from peghole import spatial
from peghole.calibration.render import render_target
from peghole.cell.gantry_calibrate import calibrated_cell, calibration_board, pixels_to_plane, undistort
from peghole.cell.gantry_config import GantryCellConfig
from peghole.cell.gantry_vision import face_z, find_objects, learned_templates, refined_names
from peghole.perception.template import Match, MatchConfig, match_all
from peghole.sensors.optics import RenderConfig
from peghole.sensors.shaded import render_shaded
from peghole.sim.gantry import SYMMETRY, GantryScene, GantrySim


def _images(cfg: GantryCellConfig, n: int, top_cal) -> list:
    out = []
    cam = cfg.top.camera()
    for seed in range(n):
        rng = np.random.default_rng(1000 + seed)
        scene = GantryScene.random(cfg.scene, rng)
        sim = GantrySim(scene, settle_s=0.01)
        img = undistort(render_shaded(sim.geoms_for_render(), cam, cfg.shading, rng), top_cal)
        truth = {}
        for o in scene.pegs + scene.holes:
            z = face_z(o.name, cfg.scene)
            uv = cam.project_ideal(np.array([[o.xy[0], o.xy[1], z],
                                             [o.xy[0] + 0.005 * np.cos(o.yaw), o.xy[1] + 0.005 * np.sin(o.yaw), z]]))
            truth[o.name] = (uv[0], float(np.arctan2(*(uv[1] - uv[0])[::-1])), SYMMETRY[o.shape])
        out.append((img, truth))
    return out


def matching(n_images: int) -> None:
    cfg = GantryCellConfig()
    key = cfg.model_dump_json()
    top_cal, _, _ = calibrated_cell(key)
    tmpl = learned_templates(key)
    data = _images(cfg, n_images, top_cal)
    res = {}
    refined = refined_names(cfg, tmpl)
    for method in ("ncc", "cc", "ncc + render"):
        mc = MatchConfig(method=method.split()[0])
        for t in tmpl.values():
            t.warm(mc)
        match_all(data[0][0], list(tmpl.values()), mc)  # warm the lazily cached rotations

        def find(img):
            if method == "ncc + render":  # the cell's default: hex and keyed parts refined
                return find_objects(img, tmpl, top_cal, cfg, refined)
            return match_all(img, list(tmpl.values()), mc)
        r = {"px": [], "deg": [], "wrong": 0, "t": [], "cpu": []}
        for img, truth in data:
            t0, c0 = time.perf_counter(), time.process_time()
            out = find(img)
            r["t"].append(time.perf_counter() - t0)
            r["cpu"].append(time.process_time() - c0)
            for name, (uv, d, sym) in truth.items():
                m = out[name]
                if not isinstance(m, Match) or np.linalg.norm(m.centre_px - uv) > 3.0:
                    r["wrong"] += 1
                    continue
                r["px"].append(float(np.linalg.norm(m.centre_px - uv)))
                if sym:
                    p = 2 * np.pi / sym
                    e = (m.direction_img(tmpl[name]) - d + 0.5 * p) % p - 0.5 * p
                    r["deg"].append(abs(np.degrees(e)))
        res[method] = r
    n = n_images * len(tmpl)
    print(f"\n## Template matching, {n_images} top images x {len(tmpl)} objects (640x480, full 360° search)")
    print("| method | wrong or missed | px mean | px p95 | px max | angle mean ° | angle p95 ° | angle max ° | "
          "ms/image median (wall) | ms/image median (CPU) |")
    print("|---|---|---|---|---|---|---|---|---|---|")

    def q(a, f):
        return f(np.array(a)) if len(a) else float("nan")

    for m, r in res.items():
        print(f"| {m} | {r['wrong']}/{n} ({100 * r['wrong'] / n:.1f} %) | {q(r['px'], np.mean):.3f} | "
              f"{q(r['px'], lambda a: np.percentile(a, 95)):.3f} | {q(r['px'], np.max):.3f} | {q(r['deg'], np.mean):.3f} | "
              f"{q(r['deg'], lambda a: np.percentile(a, 95)):.3f} | {q(r['deg'], np.max):.3f} | "
              f"{1e3 * np.median(r['t']):.1f} | {1e3 * np.median(r['cpu']):.1f} |")
    a, b, c = res["cc"], res["ncc"], res["ncc + render"]
    print(f"\nratios cc / ncc: wrong {a['wrong']} / {b['wrong']}, px mean {q(a['px'], np.mean) / q(b['px'], np.mean):.2f}, "
          f"angle mean {q(a['deg'], np.mean) / q(b['deg'], np.mean):.2f}, time {np.median(a['t']) / np.median(b['t']):.2f}")
    print(f"ratios ncc / ncc + render: px mean {q(b['px'], np.mean) / q(c['px'], np.mean):.2f}, angle p95 "
          f"{q(b['deg'], lambda x: np.percentile(x, 95)) / q(c['deg'], lambda x: np.percentile(x, 95)):.2f}, "
          f"time {np.median(b['t']) / np.median(c['t']):.2f}")
    mm_px = (cfg.top.eye_m[2] - cfg.scene.peg_length_m) / top_cal.K.fx * 1e3
    print(f"(1 px ≈ {mm_px:.3f} mm on a peg's top face; targets ≤ 0.3 px, ≤ 0.3°, ≤ 50 ms)")


def calibration() -> None:
    cfg = GantryCellConfig()
    top_cal, side_cal, info = calibrated_cell(cfg.model_dump_json())
    cam = cfg.top.camera()
    board = calibration_board()
    size = np.array([(board.cols + 1) * board.square_m, (board.rows + 1) * board.square_m])
    T_wb = spatial.transform_from(np.diag([1.0, -1.0, -1.0]), [0.2 - 0.5 * size[0], 0.16 + 0.5 * size[1], 0.0])
    rng = np.random.default_rng(7)
    img = render_target(board.texture(6000.0), spatial.invert(cam.T_world_cam) @ T_wb, cam.K, cam.dist, RenderConfig(), rng)
    det = board.detect(img)
    obj_w = spatial.apply(T_wb, det.object_points)
    corners = [int(np.argmin(det.object_points[:, 0] * sx + det.object_points[:, 1] * sy))
               for sx, sy in ((1, 1), (-1, 1), (1, -1), (-1, -1))]
    H, _ = cv2.findHomography(det.image_points[corners], obj_w[corners, :2])
    x0, x1, y0, y1 = cfg.scene.workspace_m
    gx, gy = np.meshgrid(np.linspace(x0, x1, 15), np.linspace(y0, y1, 11))
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    uv = cam.project(pts)
    e_point = np.linalg.norm(cv2.perspectiveTransform(uv.reshape(-1, 1, 2), H).reshape(-1, 2) - pts[:, :2], axis=1)
    e_grid = np.linalg.norm(pixels_to_plane(top_cal, uv, spatial.transform_from(None, [0, 0, 0.0])) - pts, axis=1)
    print(f"\n## Calibration, top camera: {len(pts)} table points over the workspace "
          f"({1e3 * (x1 - x0):.0f} x {1e3 * (y1 - y0):.0f} mm)")
    print("| model | mean mm | p95 mm | max mm |")
    print("|---|---|---|---|")
    for name, e in (("point coordinates (homography, 4 board corners, no distortion)", e_point),
                    ("grid model (chessboard, k1 k2 k3 + principal point)", e_grid)):
        print(f"| {name} | {1e3 * e.mean():.3f} | {1e3 * np.percentile(e, 95):.3f} | {1e3 * e.max():.3f} |")
    print(f"ratio point / grid (mean): {e_point.mean() / e_grid.mean():.1f}")
    print("\n| camera | reprojection RMS px | board points, mean mm | max mm |")
    print("|---|---|---|---|")
    for c in ("top", "side"):
        print(f"| {c} | {info[c]['rms_px']:.3f} | {info[c]['plane_error_mm_mean']:.3f} | {info[c]['plane_error_mm_max']:.3f} |")


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--images", type=int, default=20)
    a = ap.parse_args()
    warnings.simplefilter("ignore")
    cv2.setNumThreads(1)
    matching(a.images)
    calibration()
    print(f"\npeak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
