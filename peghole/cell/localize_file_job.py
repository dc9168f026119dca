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
from peghole.perception.scene_match import SceneMatchConfig, crop_roi, find_model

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


def run_localize_file(job: FileLocalizeJob, progress: Callable[[str], None] | None = None) -> dict:
    """Run the job; returns the report (JSON-ready)."""
    from peghole.perception.preprocess import View

    from scipy.spatial.transform import Rotation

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
    r = find_model(points, V, F, cfg, np.random.default_rng(job.seed), origin)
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
    return {
        "workpiece": name,
        "workpiece_note": note,
        "scan": source,
        "units": units,
        "seed": job.seed,
        "found": bool(r.found),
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


def localize_file_command(workpiece: str, cloud: Path | None, views: Path | None, units: str | None, roi: str | None,
                          intrinsics: Path | None, seed: int, config: Path | None, json_path: Path | None) -> None:
    """The CLI side of `peghole localize --cloud/--views`: build the job, run it, print, --json."""
    import json
    import warnings

    import typer
    from rich.console import Console
    from rich.table import Table

    from peghole.cli_common import fail
    from peghole.config import load_config
    from peghole.errors import PegholeError

    console = Console()
    try:
        job = load_config(config, FileLocalizeJob) if config else FileLocalizeJob(workpiece=workpiece)
        update = {"workpiece": workpiece, "cloud": cloud, "views": views, "seed": seed}
        if units is not None:
            if units not in ("mm", "m"):
                raise SensorError(f"--units must be mm or m, got {units!r}")
            update["units"] = units
        if intrinsics is not None:
            update["intrinsics"] = intrinsics
        if roi is not None:
            try:
                vals = tuple(float(x) for x in roi.split(","))
            except ValueError:
                vals = ()
            if len(vals) != 6:
                raise SensorError(f"--roi needs six numbers xmin,xmax,ymin,ymax,zmin,zmax; got {roi!r}")
            update["roi"] = vals
        job = job.model_copy(update=update)
        with console.status("finding the part in the scan"), warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                report = run_localize_file(job)
            finally:
                shown = show_warnings(caught)
    except PegholeError as e:
        fail(e)
    report["warnings"] = shown
    mm = lambda v: " ".join(f"{x * 1e3:8.1f}" for x in v)  # noqa: E731
    table = Table(title=f"{report['workpiece']} in {report['scan']} (seed {seed})")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    T = np.asarray(report["T_scan_part"])
    table.add_row("part origin (mm, scan frame)", mm(T[:3, 3]))
    table.add_row("part centre (mm, scan frame)", mm(report["part_centre_m"]))
    table.add_row("rotation vector (deg)", " ".join(f"{x:8.2f}" for x in report["rotvec_deg"]))
    sc = report["scene"]
    table.add_row("support", f"{report['support']:.3f} of {report['region_points']} region points within "
                             f"{sc['verify_mm']:.1f} mm")
    table.add_row("inlier RMS (mm)", f"{report['rmse_mm']:.2f}")
    table.add_row("overlap (visible side covered)", f"{report['overlap']:.3f}")
    table.add_row("free-space share", f"{report['free_space']:.3f}")
    table.add_row("consensus", f"{report['consensus']} of {report['finalists']} starts")
    ru = report["runner_up"]
    if ru:
        table.add_row("runner-up (another pose)", f"support {ru['support']:.2f}, overlap {ru['overlap']:.2f}, "
                                                  f"{ru['distance_mm']:.0f} mm / {ru['angle_deg']:.0f} deg away; "
                                                  f"score margin {ru['score_margin']:.2f}")
    table.add_row("scan", f"{sc.get('points_roi', 0)} points in the ROI, spacing {sc.get('spacing_mm', 0):.1f} mm, "
                          f"noise {sc.get('noise_mm', 0):.1f} mm")
    console.print(table)
    if report["holes"]:
        ht = Table(title="holes (scan frame)")
        for col in ("hole", "centre (mm)", "axis", "source", "conf.", "note"):
            ht.add_column(col)
        for h in report["holes"]:
            ht.add_row(h["name"], mm(h["center_m"]), " ".join(f"{a:6.3f}" for a in h["axis"]), h["source"],
                       f"{h['confidence']:.2f}", h["note"])
        console.print(ht)
    console.print("[bold green]found[/]" if report["found"] else f"[bold red]{report['verdict']}[/]")
    console.print("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in report["timings_s"].items() if not k.startswith("match_")))
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report, indent=2))
        console.print(f"wrote {json_path}")
    if not report["found"]:
        raise typer.Exit(code=1)
