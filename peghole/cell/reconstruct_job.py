"""`peghole reconstruct --views DIR`: the multiway result of a user's recorded views (issue #24).

``run_reconstruct`` reads a views folder (poses.yaml + view files, peghole.perception.cloud_io),
aligns the views (peghole.perception.reconstruct: voxel budgets, pairwise ICP in parallel,
pose graph weighted by each pair's measured information) and returns the refined camera poses,
the merged cloud and the residuals; ``write_reconstruction`` writes them into a folder:

    merged.ply        the merged cloud, base frame, in the views' units
    poses.yaml        the refined poses, in the input's format (its view files referenced
                      relative to the folder, so the folder is itself a --views folder)
    residuals.json    per view (pose change, its pairs' residuals) and per pair
    top_view.png      the merged cloud from above, coloured by view
    config.yaml       the effective configuration
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from peghole import spatial
from peghole.config import ReconstructConfig
from peghole.perception.scan_guard import ScanBudget


class ReconstructJob(BaseModel):
    model_config = ConfigDict(extra="forbid")

    views: Path = Field(..., description="a folder with poses.yaml and the view files")
    units: Literal["mm", "m"] | None = Field(None, description="what the view files hold (default: poses.yaml)")
    # Recorded data of unknown scale and pose accuracy: every point, checked against the input
    # poses (an alignment that moves a pair of views or a view by more than 3 x the stated
    # accuracy is redone on each view's nearer half: far, noisy points made ICP slide, as on the
    # simulated Kinect room, 82-171 mm from 5 mm input; peghole.perception.reconstruct), a fine
    # voxel coarsened per view to the budget of 10k points, wide-to-fine ICP passes, loop closures
    # up to 6 views apart started from the chained odometry, each pair weighted by its measured
    # information, the input poses trusted to 5 mm / 1 deg (benchmarks/recorded.py measures this
    # default on a simulated Kinect room and workcell).
    reconstruct: ReconstructConfig = ReconstructConfig(
        voxel_m=0.005, normal_radius_m=0.015, icp_max_corr_m=(0.1, 0.04, 0.015), icp_max_points=10_000,
        loop_closure_gap=6, loop_closure_init="odometry", edge_weight="measured",
        robot_sigma_m=0.005, robot_sigma_deg=1.0, merge_voxel_m=0.003, consistency_sigmas=3.0)
    budget: ScanBudget = ScanBudget()


@dataclass
class ReconstructResult:
    views: Path
    units: str
    sources: list[str]  # the view files, as poses.yaml names them
    intrinsics: str | None
    T_base_cam_input: list[np.ndarray]
    T_base_cam: list[np.ndarray]  # refined
    points: np.ndarray  # (N, 3) merged cloud, base frame, metres
    labels: np.ndarray  # (N,) the view each merged point came from
    merge_voxel_m: float
    view_points: list[int]
    pairs: list[dict]  # per pair: fitness, residual, disagreement after the optimisation
    per_view: list[dict] = field(default_factory=list)
    timings_s: dict = field(default_factory=dict)
    depth_quantile: float | None = None  # the share of each view's depth the kept alignment registered (None: all)


def _per_view(n: int, T_in: list[np.ndarray], T_out: list[np.ndarray], pairs: list[dict], counts: list[int]) -> list[dict]:
    out = []
    for i in range(n):
        mine = [p for p in pairs if i in (p["source"], p["target"])]
        dt, dr = spatial.pose_error(T_in[i], T_out[i])
        out.append({"view": i, "points": counts[i], "pose_change_mm": dt * 1e3, "pose_change_deg": float(np.degrees(dr)),
                    "pairs": len(mine),
                    "residual_mm": float(np.sqrt(np.mean([p["rmse_mm"] ** 2 for p in mine]))) if mine else float("nan"),
                    "worst_disagreement_mm": max((p["disagreement_mm"] for p in mine), default=float("nan")),
                    "worst_disagreement_deg": max((p["disagreement_deg"] for p in mine), default=float("nan"))})
    return out


def run_reconstruct(job: ReconstructJob, progress: Callable[[str], None] | None = None) -> ReconstructResult:
    """Read, align, merge (no files written)."""
    import open3d as o3d
    import yaml

    from peghole.perception.cloud_io import read_views
    from peghole.perception.reconstruct import edge_residuals, reconstruct

    say = progress or (lambda s: None)
    t, t0 = {}, time.perf_counter()
    say("load")
    scans, units = read_views(job.views, job.units, job.budget)
    spec = yaml.safe_load((Path(job.views) / "poses.yaml").read_text())
    t["load"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("reconstruct")
    clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s.points)) for s in scans]
    T_in = [s.T_base_cam for s in scans]
    rec = reconstruct(clouds, T_in, job.reconstruct)
    t["reconstruct"] = time.perf_counter() - t0
    t |= {f"reconstruct_{k}": v for k, v in rec.timings_s.items()}
    P, labels = np.asarray(rec.cloud.points), rec.labels
    pairs = edge_residuals(rec, T_in)
    counts = [len(s.points) for s in scans]
    return ReconstructResult(Path(job.views), units, [v["cloud"] for v in spec["views"]], spec.get("intrinsics"),
                             T_in, rec.T_base_cam, P, labels, rec.merge_voxel_m, counts, pairs,
                             _per_view(len(scans), T_in, rec.T_base_cam, pairs, counts), t, rec.depth_quantile)


def report(result: ReconstructResult, job: ReconstructJob) -> dict:
    """The JSON-ready summary (the residuals and poses; the cloud stays in the PLY)."""
    return {"views": str(result.views), "units": result.units, "n_views": len(result.T_base_cam),
            "merged_points": int(len(result.points)), "merge_voxel_mm": result.merge_voxel_m * 1e3,
            "per_view": result.per_view, "pairs": result.pairs, "registered_depth_quantile": result.depth_quantile,
            "T_base_cam_refined": [np.asarray(T).tolist() for T in result.T_base_cam],
            "timings_s": result.timings_s, "config": job.model_dump(mode="json")}


def check_out_folder(out: Path) -> None:
    """Refuse an output folder that cannot be written, before the work (issue #19)."""
    from peghole.errors import ConfigError

    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; give a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--out {out}: cannot create the folder ({e.strerror})") from None
    if not os.access(out, os.W_OK):
        raise ConfigError(f"--out {out}: the folder is not writable")


def write_top_view(result: ReconstructResult, path: Path, max_points: int = 200_000) -> Path:
    """The merged cloud from above (x right, y up, metres), coloured by the view it came from."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    P, lab = result.points, result.labels
    if len(P) > max_points:
        keep = np.random.default_rng(0).choice(len(P), max_points, replace=False)
        P, lab = P[keep], lab[keep]
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    sc = ax.scatter(P[:, 0], P[:, 1], c=lab, s=0.3, cmap="turbo", vmin=0, vmax=max(1, len(result.T_base_cam) - 1),
                    linewidths=0)
    C = np.array([T[:3, 3] for T in result.T_base_cam])
    ax.plot(C[:, 0], C[:, 1], "k.-", lw=0.8, ms=4, label="refined camera centres")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=8)
    fig.colorbar(sc, ax=ax, shrink=0.7, label="view")
    ax.set_title(f"{result.views.name}: {len(result.points)} points merged at {result.merge_voxel_m * 1e3:.1f} mm")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_reconstruction(result: ReconstructResult, job: ReconstructJob, out: Path) -> list[Path]:
    """The files of the module docstring; returns their paths."""
    import json

    import open3d as o3d
    import yaml

    from peghole.config import write_config
    from peghole.perception.cloud_io import UNIT_SCALE

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    k = 1.0 / UNIT_SCALE[result.units]
    ply = out / "merged.ply"
    o3d.io.write_point_cloud(str(ply), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(result.points * k)))
    rel = lambda name: os.path.relpath((result.views / name).resolve(), out.resolve())  # noqa: E731
    doc = {"units": result.units}
    if result.intrinsics:
        doc["intrinsics"] = rel(result.intrinsics)
    doc["views"] = [{"cloud": rel(c), "T_base_cam": np.asarray(T, float).tolist()}
                    for c, T in zip(result.sources, result.T_base_cam)]
    poses = out / "poses.yaml"
    poses.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None))
    res = out / "residuals.json"
    res.write_text(json.dumps(report(result, job), indent=2))
    return [ply, poses, res, write_top_view(result, out / "top_view.png"), write_config(job, out / "config.yaml")]
