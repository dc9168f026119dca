"""`peghole localize --cloud/--views`: find a part in a user's recorded scan and localize its holes.

The scan (one file, or several views with camera poses that go through the multiway
reconstruction first) is matched to the part's CAD with peghole.perception.scene_match; when
the part has holes they are transferred with the found pose and, where depth images are there,
measured directly (peghole.perception.holes). The report is JSON-ready.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.config import HoleMeasureConfig, ReconstructConfig
from peghole.errors import SensorError
from peghole.perception.cloud_io import MESH_SUFFIXES, Scan, load_mesh_file, read_scan, read_views
from peghole.perception.scan_guard import ScanBudget, guard_scan
from peghole.perception.scene_match import SceneMatchConfig, crop_roi
from peghole.perception.scene_regions import find_model_anywhere

Roi = tuple[float, float, float, float, float, float]


class FileLocalizeJob(BaseModel):
    model_config = ConfigDict(extra="forbid")

    workpiece: str = Field("panel", description="built-in part, part YAML, STEP/IGES, or a bare mesh (pose only)")
    cloud: Path | None = Field(None, description="one scan file (PLY, PCD, XYZ, NPY, or a depth image with intrinsics)")
    views: Path | None = Field(None, description="a folder with poses.yaml and the view files")
    units: Literal["mm", "m"] | None = Field(None, description="what the scan files hold (views: default from poses.yaml, else m)")
    intrinsics: Path | None = None
    roi: Roi | None = Field(None, description="xmin, xmax, ymin, ymax, zmin, zmax in the scan's units")
    seed: int = 0
    match: SceneMatchConfig = SceneMatchConfig()
    reconstruct: ReconstructConfig = ReconstructConfig(voxel_m=0.008, normal_radius_m=0.025,
                                                       icp_max_corr_m=(0.03, 0.012), merge_voxel_m=0.003,
                                                       icp_max_points=20_000)
    holes: HoleMeasureConfig = HoleMeasureConfig()
    budget: ScanBudget = Field(ScanBudget(), description="point cap, stray points, grid budget: bounded memory")


def load_target(spec: str) -> tuple[str, np.ndarray, np.ndarray, object | None, str]:
    """(name, vertices m, faces, Workpiece or None, note). A bare mesh file has no holes."""
    p = Path(spec)
    if p.suffix.lower() in MESH_SUFFIXES and p.is_file():
        V, F, note = load_mesh_file(p)
        return p.stem, V, F, None, f"bare mesh ({note}): pose only, no holes"
    from peghole.cad import load_workpiece

    w = load_workpiece(spec)
    return w.name, np.asarray(w.mesh.vertices, float), np.asarray(w.mesh.faces), w, f"{len(w.holes)} holes"


def _merge_views(scans: list[Scan], cfg: ReconstructConfig) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
    """Multiway reconstruction of views (camera-frame points + T_base_cam): merged base-frame
    points, refined camera poses, mean camera centre."""
    import open3d as o3d

    from peghole.perception.reconstruct import reconstruct

    clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s.points)) for s in scans]
    rec = reconstruct(clouds, [s.T_base_cam for s in scans], cfg)
    return np.asarray(rec.cloud.points), rec.T_base_cam, np.mean([T[:3, 3] for T in rec.T_base_cam], axis=0)


def localize_holes(workpiece, T_scan_part: np.ndarray, points: np.ndarray, depth_views: list, T_cams: list,
                   cfg: HoleMeasureConfig) -> list:
    """Each hole transferred with the found pose; measured on its rim where depth images are
    there (perception.holes.measure_hole), flagged not_covered where the scan has no points
    around it (the same rules as perception.pipeline)."""
    from peghole.perception import holes as holes_mod
    from peghole.perception.localize import transfer_holes

    out = []
    for h in transfer_holes(workpiece.holes, T_scan_part):
        near = np.linalg.norm(points - h.center, axis=1) < 0.5 * h.diameter + 0.012
        if near.sum() < 20:
            out.append(holes_mod.HoleEstimate(h.name, h, "not_covered", 0.0, 0, float("nan"),
                                              "the scan has no points around this hole"))
        elif depth_views and cfg.enabled:
            out.append(holes_mod.measure_hole(depth_views, T_cams, h, cfg))
        else:
            out.append(holes_mod.HoleEstimate(h.name, h, "cad", 0.5, 0, float("nan"),
                                              "transferred with the found pose (a point cloud has no depth image "
                                              "for the rim fit)"))
    return out


def run_localize_file(job: FileLocalizeJob, progress: Callable[[str], None] | None = None,
                      save: Path | None = None) -> dict:
    """Run the job; returns the report (JSON-ready). ``save``: a folder to write the run's files
    into (``write_localize_file``)."""
    from scipy.spatial.transform import Rotation

    from peghole.sensors.camera import View

    say = progress or (lambda s: None)
    if (job.cloud is None) == (job.views is None):
        raise SensorError("give exactly one of --cloud SCAN or --views DIR")
    t = {}
    t0 = time.perf_counter()
    say("load")
    name, V, F, workpiece, note = load_target(job.workpiece)
    depth_views, T_cams = [], []
    if job.cloud is not None:
        units = job.units or "m"
        scan = read_scan(job.cloud, units, job.intrinsics, budget=job.budget)
        points, origin, source = scan.points, scan.origin, str(job.cloud)
        if scan.depth is not None:
            depth_views, T_cams = [View(scan.depth, scan.K, scan.T_base_cam)], [scan.T_base_cam]
        t["load"] = time.perf_counter() - t0
    else:
        scans, units = read_views(job.views, job.units, job.budget)
        t["load"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        say("reconstruct")
        points, T_cams, origin = _merge_views(scans, job.reconstruct)
        T_cams_all = list(T_cams)
        depth_views = [View(s.depth, s.K, T) for s, T in zip(scans, T_cams) if s.depth is not None]
        T_cams = [T for s, T in zip(scans, T_cams) if s.depth is not None]
        source = f"{job.views} ({len(scans)} views)"
        t["reconstruct"] = time.perf_counter() - t1
    cfg = job.match
    if job.roi is not None:
        from peghole.perception.cloud_io import UNIT_SCALE

        cfg = cfg.model_copy(update={"roi_m": tuple(float(x) * UNIT_SCALE[units] for x in job.roi)})
    # Bounded memory and a sanity check against the part's size before matching (issues #19, #24).
    extent = float(np.linalg.norm(V.max(0) - V.min(0)))
    points = guard_scan(crop_roi(points, cfg.roi_m), source, job.budget, extent, units)
    say("match")
    t1 = time.perf_counter()
    r = find_model_anywhere(points, V, F, cfg, job.seed, origin)
    t["match"] = time.perf_counter() - t1
    holes = []
    if r.found and workpiece is not None:
        say("holes")
        t1 = time.perf_counter()
        holes = localize_holes(workpiece, r.T_scene_model, points, depth_views, T_cams, job.holes)
        t["holes"] = time.perf_counter() - t1
    t["total"] = time.perf_counter() - t0
    R = r.T_scene_model[:3, :3]
    centre = spatial.apply(r.T_scene_model, (0.5 * (V.min(0) + V.max(0)))[None])[0]
    report = {
        "workpiece": name,
        "workpiece_note": note,
        "scan": source,
        "units": units,
        "seed": job.seed,
        "found": bool(r.found),
        "ambiguous": bool(r.ambiguous),
        "margin": None if r.runner_up is None else r.runner_up["score_margin"],
        "verdict": r.verdict,
        "T_scan_part": r.T_scene_model.tolist(),
        "part_centre_m": centre.tolist(),
        "rotvec_deg": Rotation.from_matrix(R).as_rotvec(degrees=True).tolist(),
        "support": r.support,
        "rmse_mm": r.rmse * 1e3,
        "overlap": r.overlap,
        "free_space": r.free_space,
        "consensus": r.consensus,
        "finalists": r.finalists,
        "region_points": r.region_points,
        "runner_up": r.runner_up,
        "scene": r.scene,
        "candidates": r.candidates,
        "holes": [{"name": h.name, "center_m": h.hole.center.tolist(), "axis": h.hole.axis.tolist(),
                   "diameter_mm": h.hole.diameter * 1e3, "source": h.source, "confidence": h.confidence,
                   "views": h.n_views, "note": h.note} for h in holes],
        "timings_s": t | {f"match_{k}": v for k, v in r.timings_s.items()},
    } | ({} if job.views is None else {"T_base_cam_refined": [np.asarray(T).tolist() for T in T_cams_all]})
    if save is not None:
        write_localize_file(save, job, report, points, (V, F), scans if job.views is not None else None)
    return report


def write_localize_file(out: Path, job: FileLocalizeJob, report: dict, points: np.ndarray, mesh: tuple,
                        scans: list[Scan] | None) -> list[Path]:
    """A file-mode run's folder: the effective config, the scan as matched (``scan.ply``, the scan's
    frame and units), the CAD mesh at the found pose (``cad_at_estimated_pose.ply``, same frame;
    when found or ambiguous: the best of the rival poses), ``result.json`` (the report) and, for --views, the refined camera poses as a
    ``poses.yaml`` that `--views` reads back (its clouds named relative to this folder)."""
    import json
    import os

    import open3d as o3d
    import yaml

    from peghole.config import write_config
    from peghole.perception.cloud_io import UNIT_SCALE

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    k = 1.0 / UNIT_SCALE[report["units"]]  # metres back to the scan's own units
    files = [write_config(job, out / "config.yaml"), out / "scan.ply", out / "result.json"]
    o3d.io.write_point_cloud(str(files[1]), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points * k)))
    if report["found"] or report["ambiguous"]:  # the best pose, to look at
        V, F = mesh
        T = np.asarray(report["T_scan_part"])
        cad = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(spatial.apply(T, V) * k),
                                        o3d.utility.Vector3iVector(np.asarray(F, np.int32)))
        o3d.io.write_triangle_mesh(str(out / "cad_at_estimated_pose.ply"), cad)
        files.append(out / "cad_at_estimated_pose.ply")
    if scans is not None:
        spec = yaml.safe_load((Path(job.views) / "poses.yaml").read_text())
        rel = lambda f: os.path.relpath(Path(f).resolve(), out.resolve())  # noqa: E731
        doc = {"units": report["units"]} | ({"intrinsics": rel(Path(job.views) / spec["intrinsics"])}
                                            if spec.get("intrinsics") else {})
        doc |= {"views": [{"cloud": rel(s.source), "T_base_cam": T}
                          for s, T in zip(scans, report["T_base_cam_refined"])]}
        (out / "poses.yaml").write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
        files.append(out / "poses.yaml")
    files[2].write_text(json.dumps(report, indent=2))
    return files


def show_warnings(caught) -> list[str]:
    """Print the scan and transform warnings of a run as one yellow line each (stderr); return them."""
    from rich.console import Console

    from peghole.perception.scan_guard import ScanWarning
    from peghole.spatial import TransformWarning

    lines = [str(w.message) for w in caught if issubclass(w.category, (ScanWarning, TransformWarning))]
    err = Console(stderr=True)
    for line in lines:
        err.print(f"[yellow]warning:[/] {line}", highlight=False, soft_wrap=True)
    return lines


def run_showing_warnings(fn, *args):
    """(fn(*args), the warning lines shown): the scan and transform warnings it raises printed one
    line each as they are collected, also when it fails."""
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            result = fn(*args)
        finally:
            lines = show_warnings(caught)
    return result, lines
