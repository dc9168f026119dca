"""The gantry cell's report: the table printed, the JSON written."""

from __future__ import annotations

import numpy as np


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


def jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(type(x))
