"""The one result schema of every cell and command (``--json PATH|-`` and ``report.json`` in a run
folder): the same names for the same things, whatever the cell.

    schema: "peghole.report/1"   cell, seed, success (did it do what was asked), peghole_version
    holes:  [{name, success, localized, inserted, error_mm, plane_error_mm, axis_error_deg,
              center_m, axis, search_s, failure_reason, extra: {...}}]
    timings_s: {stage: seconds}    draws: what the seed drew    detail: the cell's own report

Lengths are in the unit their name says (``_mm`` for errors a person reads, ``_m`` for poses and
positions), angles in degrees, floats rounded to 6 digits; NaN and inf are null.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA = "peghole.report/1"
_HOLE_KEYS = ("name", "success", "localized", "inserted", "error_mm", "plane_error_mm", "axis_error_deg",
              "center_m", "axis", "search_s", "failure_reason")


class HoleReport(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    success: bool = Field(description="what the cell's success rate counts: inserted, or localized")
    localized: bool | None = None
    inserted: bool | None = None
    error_mm: float | None = Field(None, description="estimated hole centre vs the true one, 3D (simulation)")
    plane_error_mm: float | None = Field(None, description="the part of error_mm in the hole's entry plane")
    axis_error_deg: float | None = None
    center_m: list[float] | None = Field(None, description="the estimated entry centre, base frame")
    axis: list[float] | None = Field(None, description="the estimated axis, unit, base frame")
    search_s: float | None = None
    failure_reason: str | None = None
    extra: dict[str, Any] = Field(default_factory=dict, description="what only this cell reports")


class Report(BaseModel):
    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    schema_id: Literal["peghole.report/1"] = Field(SCHEMA, alias="schema")
    peghole_version: str
    cell: str
    seed: int
    success: bool
    holes: list[HoleReport]
    timings_s: dict[str, float | None] = Field(default_factory=dict)
    draws: dict[str, Any] = Field(default_factory=dict)
    pose: dict[str, Any] | None = Field(None, description="the part's pose where the cell finds one: pose_found, "
                                                           "ambiguous, margin (to the best distinct pose)")
    detail: dict[str, Any] = Field(default_factory=dict)

    def to_json(self) -> dict:
        return self.model_dump(mode="json", by_alias=True)


def json_number(x: Any, digits: int = 6) -> float | None:
    """A JSON-safe float rounded to ``digits`` (None, NaN and inf become None) - the one rounding
    rule of every result peghole writes."""
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), digits)


def close_look_line(close: dict | None, first: str = "the first scan's") -> str | None:
    """One line on a close look (``perception.close_look``'s report), None when there is nothing to say."""
    close = close or {}
    if close.get("taken"):
        return (f"close look: {close['views']} views at {close['distance_m']:.2f} m, the holes measured there "
                f"(its pose {close['moved_mm']:.2f} mm / {close['turned_deg']:.2f}° from {first})")
    return f"no close look: {close['reason']}" if close.get("reason") else None


def _clean(x: Any) -> Any:
    """JSON-safe: numpy to Python, floats rounded to 6 digits, NaN/inf to None."""
    try:
        import numpy as np

        if isinstance(x, np.ndarray):
            x = x.tolist()
        elif isinstance(x, (np.floating, np.integer, np.bool_)):
            x = x.item()
    except ImportError:  # pragma: no cover
        pass
    if isinstance(x, float):
        return json_number(x)
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def build_report(cell, result, seed: int) -> Report:
    """The schema for one run of ``cell`` (a ``registry.Cell``) that gave ``result``."""
    from peghole import __version__

    rec = cell.record(result)
    holes = []
    for h in rec["holes"]:
        known = {k: h.get(k) for k in _HOLE_KEYS if k in h}
        extra = {k: v for k, v in h.items() if k not in _HOLE_KEYS}
        holes.append(HoleReport(**_clean(known), extra=_clean(extra)))
    timings = {k: (_clean(v) if isinstance(v, (int, float)) else None) for k, v in rec.get("timings_s", {}).items()
               if not isinstance(v, dict)}
    return Report(peghole_version=__version__, cell=cell.name, seed=int(seed), success=bool(cell.success(result)),
                  holes=holes, timings_s=timings, draws=_clean(rec.get("draws", {})), pose=_clean(rec.get("pose")),
                  detail=_clean(cell.summary(result)))
