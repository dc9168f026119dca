"""`peghole reconstruct --views DIR`: the thin command over peghole.cell.reconstruct_job."""

from __future__ import annotations

from pathlib import Path

import typer


def reconstruct_command(
    views: Path = typer.Option(..., "--views", help="a folder with poses.yaml (units, views: cloud + T_base_cam in "
                                                    "metres per view) and the view files"),
    out: Path | None = typer.Option(None, "--out", help="folder for merged.ply, the refined poses.yaml, "
                                                        "residuals.json, top_view.png, config.yaml "
                                                        "(default runs/reconstruct-<views folder>)"),
    json_path: Path | None = typer.Option(None, "--json", help="also write the residuals and refined poses as JSON"),
    units: str | None = typer.Option(None, help="units of the view files: mm or m (default: poses.yaml)"),
    config: Path | None = typer.Option(None, help="YAML config (ReconstructJob: reconstruct, budget); "
                                                  "CLI options override it"),
) -> None:
    """Align recorded views (multiway ICP + pose graph) and write the merged cloud, the refined
    camera poses, per-view residuals and a picture."""
    import json

    from rich.console import Console
    from rich.table import Table

    from peghole.cell.localize_file_job import run_showing_warnings
    from peghole.cell.reconstruct_job import (ReconstructJob, check_out_folder, report, run_reconstruct,
                                              write_reconstruction)
    from peghole.cli_common import fail
    from peghole.config import load_config
    from peghole.errors import ConfigError, PegholeError, SensorError

    console = Console()
    try:
        if units is not None and units not in ("mm", "m"):
            raise SensorError(f"--units must be mm or m, got {units!r}")
        if not views.is_dir():
            raise SensorError(f"--views {views}: not a folder; give the folder that holds poses.yaml")
        job = load_config(config, ReconstructJob) if config else ReconstructJob(views=views)
        job = job.model_copy(update={"views": views} | ({"units": units} if units else {}))
        out = out or Path("runs") / f"reconstruct-{views.resolve().name}"
        if json_path is not None and json_path.is_dir():
            raise ConfigError(f"--json {json_path} is a folder; give a file name")
        check_out_folder(out)  # before the work
        with console.status("aligning the views"):
            result, shown = run_showing_warnings(run_reconstruct, job)
        files = write_reconstruction(result, job, out)
    except PegholeError as e:
        fail(e)
    table = Table(title=f"{views}: {len(result.T_base_cam)} views aligned")
    for col in ("view", "points", "pose change (mm)", "(deg)", "pairs", "residual (mm)", "worst disagreement (mm)", "(deg)"):
        table.add_column(col, justify="right")
    for v in result.per_view:
        table.add_row(str(v["view"]), str(v["points"]), f"{v['pose_change_mm']:.2f}", f"{v['pose_change_deg']:.3f}",
                      str(v["pairs"]), f"{v['residual_mm']:.2f}", f"{v['worst_disagreement_mm']:.2f}",
                      f"{v['worst_disagreement_deg']:.3f}")
    console.print(table)
    t = result.timings_s
    console.print(f"merged {len(result.points)} points at {result.merge_voxel_m * 1e3:.1f} mm; time: load "
                  f"{t['load']:.2f} s, alignment {t['reconstruct']:.2f} s")
    for f in files:
        console.print(f"wrote {f}")
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report(result, job) | {"warnings": shown}, indent=2))
        console.print(f"wrote {json_path}")
