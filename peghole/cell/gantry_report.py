"""The gantry cell's report: the table printed, the JSON written."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from peghole.cell.gantry_config import GantryCellConfig
from peghole.cell.gantry_job import run_gantry
from peghole.errors import ConfigError


def format_report(rep: dict) -> str:
    lines = [f"gantry cell, seed {rep['seed']}: matching {1e3 * rep['match_time_s']:.0f} ms for "
             f"{sum(o['found'] for o in rep['objects'])}/{len(rep['objects'])} objects"]
    lines.append(f"{'object':12s} {'true x,y mm':>18s} {'found x,y mm':>18s} {'err mm':>7s} {'true °':>7s} "
                 f"{'found °':>7s} {'err °':>6s} {'inserted':>8s}")
    for o in rep["objects"]:
        if o["found"]:
            lines.append(f"{o['name']:12s} {o['true_xy_mm'][0]:8.2f},{o['true_xy_mm'][1]:8.2f} "
                         f"{o['detected_xy_mm'][0]:8.2f},{o['detected_xy_mm'][1]:8.2f} {o['position_error_mm']:7.3f} "
                         + (f"{o['true_angle_deg']:7.2f} {o['detected_angle_deg']:7.2f} {o['angle_error_deg']:6.2f} "
                            if o["angle_defined"] else f"{'-':>7s} {'-':>7s} {'-':>6s} ")  # a round part has no angle
                         + f"{str(o['inserted']):>8s}")
        else:
            lines.append(f"{o['name']:12s} NOT FOUND (best score {o['best_score']:.3f})")
    for p in rep["pegs"]:
        pulses = p["pulses"] or {}
        lines.append(f"peg {p['shape']:7s} inserted={p['inserted']} "
                     + " ".join(f"{k}:{v}" for k, v in pulses.items()) + (f"  {p['error']}" if p["error"] else ""))
    lines.append("pulses sent: " + ", ".join(f"{k} {v}" for k, v in rep["pulse_totals"].items()))
    return "\n".join(lines)


def gantry_command(seed: Annotated[int, typer.Option("--seed", help="trial seed")] = 0,
                   json_path: Annotated[Optional[Path], typer.Option("--json", help="write the report here")] = None,
                   renderer: str = "raycast") -> dict:
    """``peghole run --cell gantry [--seed N] [--json PATH] [--renderer raycast|mujoco]``: one
    trial, printed; with a path, writes ``objects`` (name, position_error_mm, angle_error_deg,
    inserted) and the rest."""
    echo = typer.echo
    if renderer not in ("raycast", "mujoco"):
        raise ConfigError(f"--renderer {renderer!r}: use raycast or mujoco")
    rep = run_gantry(GantryCellConfig(seed=seed, renderer=renderer))
    echo(format_report(rep))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(rep, indent=2, default=jsonable))
    return rep


def jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(type(x))
