"""`peghole localize --cloud/--views`: a part found in a recorded scan, printed and written
(the command around ``cell.localize_file_job``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from peghole.cell.localize_file_job import FileLocalizeJob, run_localize_file, run_showing_warnings
from peghole.errors import SensorError


def localize_file_command(workpiece: str, cloud: Path | None, views: Path | None, units: str | None, roi: str | None,
                          intrinsics: Path | None, seed: int, config: Path | None, json_path: Path | None,
                          out: Path | None = None, force: bool = False) -> None:
    """The CLI side of `peghole localize --cloud/--views`: build the job, run it, print, --json;
    ``out`` (--save/--out): a run folder claimed before the work and written whole
    (cell.localize_file_job.write_localize_file)."""
    import json

    import typer
    from rich.console import Console
    from rich.table import Table

    from peghole.cell.run_folder import RunFolder, check_output_file
    from peghole.cli_common import fail
    from peghole.config import load_config
    from peghole.errors import PegholeError

    console = Console()
    folder = None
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
        check_output_file(json_path)
        folder = RunFolder(out, force).claim() if out is not None else None
        with console.status("finding the part in the scan"):
            report, shown = run_showing_warnings(run_localize_file, job, None,
                                                 None if folder is None else folder.staging)
        if folder is not None:
            folder.commit({"found": report["found"], "verdict": report["verdict"]})
    except PegholeError as e:
        if folder is not None:
            folder.abort()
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
    if folder is not None:
        console.print(f"wrote {out}/ (config.yaml, scan.ply, result.json"
                      + (", cad_at_estimated_pose.ply" if report["found"] or report["ambiguous"] else "")
                      + (", poses.yaml" if views is not None else "") + ")")
    if not report["found"]:
        raise typer.Exit(code=1)
