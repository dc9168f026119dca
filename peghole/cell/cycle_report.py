"""The run folder of one cycle: metrics.json, the effective config, clouds and plots.

    metrics.json              holes (name, inserted, error_mm, axis_error_deg, search_s,
                              failure_reason, ...) and timings_s (robot and compute per phase)
    config.yaml               the effective CycleJob
    reconstruction.ply        the merged scan (base frame)
    cad_at_estimated_pose.ply the CAD's sampled surface at the registered pose
    reconstruction_error.png  the reconstruction coloured by distance to the CAD (seed Fig. 8)
    timeline.png              robot time per phase, the whole cycle
    <hole>/force_time.png, search_path.png, depth_time.png   contact force, Lissajous path, depth
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from peghole.cell import heap
from peghole.cell.cycle import CycleResult
from peghole.cell.report import close_look_line


def write_run_folder(result: CycleResult, folder: str | Path) -> list[Path]:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    # the cycle's garbage (its workcells) collected once; then each release looks at the figures alone
    with heap.new_objects_only():
        return _write(result, folder)


def _write(result: CycleResult, folder: Path) -> list[Path]:
    from peghole.config import write_config

    out = [folder / "metrics.json"]
    out[0].write_text(json.dumps(result.metrics(), indent=2))
    out.append(write_config(result.job, folder / "config.yaml"))
    out += _clouds(result, folder)
    out += plot_timeline(result, folder / "timeline.png")
    heap.release()  # matplotlib's figures are reference cycles: freed now, not at a full collection much later
    if result.job.record:
        from peghole.cell.insert_job import write_plots

        for h in result.holes:
            if h.traces:
                out += write_plots(h, folder / h.name)
                heap.release()  # this hole's three figures
    return out


def _clouds(result: CycleResult, folder: Path) -> list[Path]:
    loc = result.localization
    if loc is None:
        return []
    import open3d as o3d

    from peghole.perception.localize import cached_model_cloud

    pcd = loc.reconstruction.cloud
    o3d.io.write_point_cloud(str(folder / "reconstruction.ply"), pcd)
    spacing = result.job.perception.localize.model_spacing_m
    model = o3d.geometry.PointCloud(cached_model_cloud(result.workpiece, spacing)).transform(result.T_base_part_estimated)
    o3d.io.write_point_cloud(str(folder / "cad_at_estimated_pose.ply"), model)
    # seed Fig. 8: each reconstructed point's distance to the registered CAD's surface
    P = np.asarray(pcd.points)
    mesh = result.workpiece.mesh
    scene = o3d.t.geometry.RaycastingScene()
    V = (np.asarray(mesh.vertices) @ result.T_base_part_estimated[:3, :3].T + result.T_base_part_estimated[:3, 3])
    scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(P.astype(np.float32))).numpy() * 1e3
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5.5))
    sc = ax.scatter(P[:, 0], P[:, 1], c=np.clip(d, 0, 5), s=0.4, cmap="viridis")
    for h in result.holes:
        est = next((e for e in loc.holes if e.name == h.name), None)
        if est is not None:
            ax.plot(*est.hole.center[:2], "r+", ms=10)
            ax.annotate(h.name, est.hole.center[:2], fontsize=8, color="r")
    fig.colorbar(sc, ax=ax, label="distance to the CAD at the registered pose (mm, clipped at 5)")
    ax.set(xlabel="base x (m)", ylabel="base y (m)", aspect="equal",
           title=f"reconstruction vs CAD: median {np.median(d):.2f} mm, 95 % {np.percentile(d, 95):.2f} mm")
    fig.tight_layout()
    path = folder / "reconstruction_error.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return [folder / "reconstruction.ply", folder / "cad_at_estimated_pose.ply", path]


def plot_timeline(result: CycleResult, path: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phases = list(dict.fromkeys(r["phase"] for r in result.timeline))
    fig, ax = plt.subplots(figsize=(10, 0.35 * len(phases) + 1.2))
    for r in result.timeline:
        y = phases.index(r["phase"])
        ax.barh(y, r["t_end_s"] - r["t_start_s"], left=r["t_start_s"], color=f"C{y % 10}")
        if r["hole"] and r["t_end_s"] - r["t_start_s"] > 0.8:
            ax.text(r["t_start_s"], y, r["hole"], va="center", fontsize=7, color="w")
    ax.set_yticks(range(len(phases)), phases)
    ax.invert_yaxis()
    ax.set(xlabel="robot time (s)", title=f"cycle timeline: {result.robot_total_s:.1f} s of robot time")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def print_summary(result: CycleResult, console) -> None:
    """The per-hole table and the timeline (robot and compute time per phase)."""
    from rich.table import Table

    m = result.metrics()
    t = Table(title=f"{result.workpiece.name}, seed {result.job.seed}: {m['inserted']}/{m['holes_total']} inserted")
    shaped = any(h["yaw_error_deg"] is not None for h in m["holes"])  # a yaw column where a hole has a yaw
    # the true tip's distance from the true axis at the standoff: what the search had to make up
    for col in ("hole", "position error (mm)", "axis error (°)", *(("yaw error (°)",) if shaped else ()),
                "tip off axis (mm)", "search (s)", "inserted", "why not"):
        t.add_column(col)

    def f(x, d=2):
        return "—" if x is None else f"{x:.{d}f}"

    for h in m["holes"]:
        t.add_row(h["name"], f(h["error_mm"]), f(h["axis_error_deg"]), *((f(h["yaw_error_deg"]),) if shaped else ()),
                  f(h.get("arrival_mm")), f(h["search_s"]), "yes" if h["inserted"] else "no", h["failure_reason"] or "")
    console.print(t)
    line = close_look_line(m.get("close_look"))
    if line:
        console.print(line)
    tl = Table(title=f"timeline: robot {m['timings_s']['robot_total']:.1f} s, "
                     f"compute {m['timings_s']['compute'].get('total', 0.0):.1f} s wall")
    tl.add_column("robot phase")
    tl.add_column("s", justify="right")
    tl.add_column("compute stage")
    tl.add_column("s", justify="right")
    robot = list(m["timings_s"]["robot"].items())
    compute = [(k, v) for k, v in m["timings_s"]["compute"].items() if k != "total"]
    for i in range(max(len(robot), len(compute))):
        r = robot[i] if i < len(robot) else ("", None)
        c = compute[i] if i < len(compute) else ("", None)
        tl.add_row(r[0], "" if r[1] is None else f"{r[1]:.2f}", c[0], "" if c[1] is None else f"{c[1]:.2f}")
    console.print(tl)
