"""``peghole cad inspect PART.step``: the typer sub-app (mounted by ``peghole.cli`` as ``cad``).

Reads a STEP/IGES part through OpenCascade, prints the holes found in its B-rep and writes the
workpiece YAML (plus the tessellated mesh as STL) that every ``--workpiece`` option reads, so the
holes can be checked and edited. Heavy modules are imported inside the command.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from peghole.cli_common import fail as _fail

cad_app = typer.Typer(add_completion=False, no_args_is_help=True,
                      help="CAD parts: STEP/IGES import with holes read from the B-rep; the seeded part zoo.")


@cad_app.callback()
def main() -> None:
    """CAD parts (STEP/IGES through OpenCascade, the ``cad`` extra)."""


def _approach(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.replace(" ", "").split(","))
    except ValueError:
        v = ()
    if len(v) != 3:
        raise typer.BadParameter(f"{text!r}: give three comma-separated numbers, e.g. 0,0,1")
    return v  # type: ignore[return-value]


def _z(x: float, eps: float) -> float:
    """``x`` with values that print as -0 shown as 0."""
    return 0.0 if abs(x) < eps else float(x)


_STAMP = "# written by peghole cad inspect; sha256 of the rest: "


def _digest(text: str) -> str:
    import hashlib

    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _check_not_edited(path: Path, force: bool) -> None:
    """Refuse to overwrite a workpiece YAML that a person edited (or that peghole did not write)."""
    from peghole.errors import ConfigError

    if force or not path.exists():
        return
    if path.is_dir():
        raise ConfigError(f"--out {path} is a folder; give the workpiece YAML's file name")
    first, _, rest = path.read_text().partition("\n")
    if not (first.startswith(_STAMP) and first[len(_STAMP):].strip() == _digest(rest)):
        raise ConfigError(f"{path} was edited since `peghole cad inspect` wrote it (or is not its file): "
                          "pass --force to overwrite it, or --out another file")


def default_yaml_path(part: Path) -> Path:
    """Where ``inspect`` writes the workpiece YAML by default: next to the part, ``<stem>.holes.yaml``."""
    return part.with_name(f"{part.stem}.holes.yaml")


@cad_app.command("inspect")
def inspect_command(
    part: Path = typer.Argument(..., help="STEP (.step/.stp) or IGES (.iges/.igs) file of the part"),
    min_diameter_mm: float = typer.Option(2.0, help="smallest hole diameter to report (mm)"),
    max_diameter_mm: float = typer.Option(50.0, help="largest hole diameter to report (mm)"),
    name: list[str] | None = typer.Option(None, "--name", help="keep only holes whose face, hole or solid "
                                          "name matches this glob (repeatable; case-insensitive)"),
    tolerance_mm: float = typer.Option(0.05, help="tessellation: largest distance of the mesh from the exact surface (mm)"),
    angular_tolerance_deg: float = typer.Option(10.0, help="tessellation: largest normal change per triangle (deg)"),
    approach: str = typer.Option("0,0,1", help="side the part is worked from, x,y,z (picks the entry of a through hole)"),
    out: Path | None = typer.Option(None, help="workpiece YAML to write (default: PART's folder, <stem>.holes.yaml); "
                                    "its mesh is written beside it as <yaml stem>.stl"),
    write: bool = typer.Option(True, "--write/--no-write", help="write the workpiece YAML and STL"),
    json_path: Path | None = typer.Option(None, "--json", help="also write the holes as JSON (mm, deg)"),
    force: bool = typer.Option(False, "--force", help="overwrite a workpiece YAML that was edited since peghole wrote it"),
) -> None:
    """Print the holes found in PART's B-rep and write the workpiece YAML the rest of peghole reads.
    A YAML edited by hand since `inspect` wrote it is kept unless --force."""
    from rich.console import Console
    from rich.table import Table

    from peghole.cad.loader import save_yaml
    from peghole.cad.step import read_step
    from peghole.errors import PegholeError

    console = Console()
    try:
        from peghole.cell.run_folder import check_output_file

        check_output_file(json_path)
        if write:
            _check_not_edited(out or default_yaml_path(part), force)
        info = read_step(part, min_diameter_mm * 1e-3, max_diameter_mm * 1e-3, name or None,
                         tolerance_mm * 1e-3, math.radians(angular_tolerance_deg), _approach(approach))
    except PegholeError as e:
        _fail(e)
        return
    wp = info.workpiece
    table = Table(title=f"{part}: {len(info.features)} hole(s) from the B-rep (unit: {', '.join(info.length_units)})")
    for col in ("hole", "centre x, y, z (mm)", "axis", "d or w x h (mm)", "depth (mm)", "kind", "chamfer", "faces"):
        table.add_column(col, justify="right" if col in ("d or w x h (mm)", "depth (mm)") else "left", overflow="fold")
    rows = []
    for f in info.features:
        h = f.hole
        chamfer = (f"{f.chamfer_m * 1e3:.3f} mm x {math.degrees(f.chamfer_angle_rad):.1f}°" if f.chamfer_m > 0 else "-")
        table.add_row(h.name, ", ".join(f"{_z(x * 1e3, 5e-5):.4f}" for x in h.center),
                      ", ".join(f"{_z(x, 5e-6):.5f}" for x in h.axis),
                      f"{h.diameter * 1e3:.4f}" if h.size is None else " x ".join(f"{x * 1e3:.4f}" for x in h.size),
                      f"{h.depth * 1e3:.4f}", ("through" if f.through else "blind") + ("" if h.size is None else
                                                                                   f", {h.shape}"),
                      chamfer, ", ".join(f.face_names) or str(f.n_faces))
        rows.append({"name": h.name, "center_mm": [x * 1e3 for x in h.center], "axis": h.axis.tolist(),
                     "diameter_mm": h.diameter * 1e3, "depth_mm": h.depth * 1e3, "through": f.through,
                     "shape": h.shape, "size_mm": None if h.size is None else [x * 1e3 for x in h.size],
                     "chamfer_mm": f.chamfer_m * 1e3, "chamfer_angle_deg": math.degrees(f.chamfer_angle_rad),
                     "entry_diameter_mm": f.entry_diameter_m * 1e3, "face_names": list(f.face_names),
                     "solid": f.solid})
    console.print(table)
    console.print(f"mesh: {len(wp.mesh.faces)} triangles at {info.tolerance_m * 1e3:g} mm / "
                  f"{math.degrees(info.angular_tolerance_rad):g}°, watertight: {wp.mesh.is_watertight}")
    for line in info.skipped:
        console.print(f"[yellow]left out:[/] {line}")
    if write:
        yaml_path = out or default_yaml_path(part)
        try:
            save_yaml(wp, yaml_path, units="mm")
        except (OSError, PegholeError) as e:
            _fail(e)
            return
        notes = [f"# Holes read from {part.name} by `peghole cad inspect` (B-rep; mesh tessellated at "
                 f"{info.tolerance_m * 1e3:g} mm). Edit freely; peghole reads this with --workpiece.",
                 "# " + "; ".join(f"{r['name']}: {'through' if r['through'] else 'blind'}"
                                  + (f", chamfer {r['chamfer_mm']:.3f} mm x {r['chamfer_angle_deg']:.1f} deg"
                                     if r["chamfer_mm"] > 0 else "") for r in rows)]
        body = "\n".join(notes) + "\n" + yaml_path.read_text()
        yaml_path.write_text(f"{_STAMP}{_digest(body)}\n" + body)
        console.print(f"wrote {yaml_path} (+ {yaml_path.with_suffix('.stl').name})")
    if json_path is not None:
        json_path.write_text(json.dumps({"file": str(part), "length_units": list(info.length_units),
                                         "tolerance_mm": info.tolerance_m * 1e3, "holes": rows,
                                         "skipped": info.skipped}, indent=2))


@cad_app.command("zoo")
def zoo_command(
    family: str = typer.Argument(..., help="plate, block, bracket, insert or panel"),
    seed: int = typer.Argument(..., min=0, help="the part's number: the part is a pure function of (family, seed)"),
    out: Path = typer.Option(Path("."), help="folder for <family>_<seed>.yaml, .stl (and .step with the cad extra)"),
    step: bool = typer.Option(True, "--step/--no-step", help="also write STEP (needs cadquery-ocp)"),
) -> None:
    """Write zoo part FAMILY SEED (peghole.cad.zoo) as a workpiece YAML + STL (+ STEP) and print
    its holes; `--workpiece zoo:FAMILY:SEED` uses the same part without files."""
    from rich.console import Console

    from peghole.cad import zoo
    from peghole.errors import PegholeError

    try:
        wp = zoo.part(family, seed)
        paths = zoo.export(family, seed, out, step=step)
    except (OSError, PegholeError) as e:
        _fail(e)
        return
    console = Console()
    ext = wp.mesh.extents * 1e3
    console.print(f"{wp.name}: {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm, {len(wp.holes)} hole(s)")
    for h in wp.holes:
        console.print(f"  {h.name}: d {h.diameter * 1e3:.1f} mm, {'through' if h.through else 'blind'} "
                      f"{h.depth * 1e3:.1f} mm, at ({h.center[0] * 1e3:.1f}, {h.center[1] * 1e3:.1f}) mm")
    console.print("wrote " + ", ".join(str(p) for p in paths.values()))
