"""The trial registry: name -> (config model, trial function), an explicit dict.

A trial function is pure: ``run(config, seed) -> dict`` draws everything random from ``seed``
(placement, light, fabrication deviation, and in the full cycle grasp and friction) and returns
a JSON-ready dict::

    holes:     [hole_result(...), ...]   one per hole of the part, in the part's order
    draws:     {name: value}             what was drawn for this trial (shown in the report)
    detail:    {...}                     kind-specific extras (kept in the store)
    timings_s: {stage: seconds}          wall-clock times; ignored when comparing results

A hole that cannot be done (unreachable, not seen) is returned with ``success=False`` and its
``failure_reason``; the trial goes on with the next hole. A trial that cannot go on raises (a
``PegholeError`` for foreseen causes); the runner records it and the campaign goes on.

To add a trial kind (the assembly cycle), add one entry to ``TRIALS``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from peghole.config import LocalizeJob

LIGHTS = ("normal", "dim", "bright")


@dataclass(frozen=True)
class TrialKind:
    config_model: type[BaseModel] | Callable[[], type[BaseModel]]  # the class, or a function importing it
    run: Callable[[Any, int], dict]
    hole_names: Callable[[Any], list[str]]
    doc: str
    # What the seed decides that is known before the trial runs (shown for failed trials too).
    draws: Callable[[Any, int], dict] = lambda cfg, seed: {}

    @property
    def config(self) -> type[BaseModel]:
        m = self.config_model
        return m if isinstance(m, type) else m()


def _num(x: float | None, digits: int = 6) -> float | None:
    """A JSON-safe float (NaN and inf become None)."""
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), digits)


def hole_result(name: str, success: bool, *, localized: bool | None = None, inserted: bool | None = None,
                error_mm: float | None = None, plane_error_mm: float | None = None,
                axis_error_deg: float | None = None, search_s: float | None = None,
                failure_reason: str | None = None, **extra: Any) -> dict:
    """One hole's outcome. ``success`` is what the success rate counts (localized for the
    perception trial, inserted for the cycle); ``error_mm`` the 3D distance of the estimated hole
    centre from the true one, ``plane_error_mm`` its part in the plane of the hole neighbourhood
    (seed 000's position error, Table 2 / Fig. 11); ``search_s`` the duration of the search
    phase (None where there is none)."""
    return {"name": name, "success": bool(success), "localized": localized, "inserted": inserted,
            "error_mm": _num(error_mm), "plane_error_mm": _num(plane_error_mm),
            "axis_error_deg": _num(axis_error_deg), "search_s": _num(search_s),
            "failure_reason": failure_reason, **extra}


# --- localize: the perception job on a randomly placed, fabricated part under a random light ---

def draw_light(seed: int) -> str:
    """The light of trial ``seed``, uniform over normal/dim/bright, from a stream independent of
    the job's own ``default_rng(seed)`` (which places and fabricates the part)."""
    import numpy as np

    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0x119,)))
    return LIGHTS[int(rng.integers(len(LIGHTS)))]


def localize_trial(job: LocalizeJob, seed: int) -> dict:
    """Scan a part placed (offset, yaw) and fabricated (hole deviation) at random by ``seed``,
    under a light drawn from ``seed``, and localize its holes. ``camera.noise``, when given,
    overrides the light's noise preset (the drawn light is then only a label)."""
    import numpy as np

    from peghole.cad import load_workpiece
    from peghole.cell.localize_job import run_localize
    from peghole.sim.scan import nominal_pose

    t0 = time.perf_counter()
    job = job.model_copy(deep=True)
    job.seed = seed
    job.camera.light = draw_light(seed)
    report = run_localize(job)
    workpiece = load_workpiece(job.scene.workpiece)
    T_true = np.array(report["T_base_part_true"])
    T_nom = nominal_pose(workpiece, job.scene)
    holes = []
    for h in report["holes"]:
        cad_true = workpiece.hole(h["name"]).transformed(T_true)  # the CAD hole where the part lies
        truth, axis = np.array(h["truth_m"]), cad_true.axis
        d = np.array(h["estimate_m"]) - truth
        plane = d - (d @ axis) * axis
        holes.append(hole_result(
            h["name"], h["localized"], localized=h["localized"], error_mm=h["error_mm"] if h["localized"] else None,
            plane_error_mm=float(np.linalg.norm(plane)) * 1e3 if h["localized"] else None,
            axis_error_deg=h["axis_error_deg"], failure_reason=None if h["localized"] else (h["note"] or "not localized"),
            source=h["source"], cad_error_mm=_num(h["cad_error_mm"]), confidence=_num(h["confidence"]),
            fabrication_mm=_num(float(np.linalg.norm(truth - cad_true.center)) * 1e3), note=h["note"]))
    dxy = (T_true[:2, 3] - T_nom[:2, 3]) * 1e3
    dyaw = np.degrees(np.arctan2(T_true[1, 0], T_true[0, 0]) - np.arctan2(T_nom[1, 0], T_nom[0, 0]))
    return {
        "holes": holes,
        "draws": {"light": job.camera.light, "offset_mm": [_num(v, 2) for v in dxy],
                  "yaw_deg": _num((dyaw + 180.0) % 360.0 - 180.0, 2)},
        "detail": {"workpiece": report["workpiece"], "registration": report["registration"],
                   "views_used": report["views_used"], "T_base_part_true": report["T_base_part_true"],
                   "T_base_part_estimated": report["T_base_part_estimated"]},
        "timings_s": report["timings_s"] | {"trial": time.perf_counter() - t0},
    }


def localize_hole_names(job: LocalizeJob) -> list[str]:
    from peghole.cad import load_workpiece

    return [h.name for h in load_workpiece(job.scene.workpiece).holes]


# --- probe: a synthetic trial that exercises the campaign machinery (not a measurement) ---

class ProbeConfig(BaseModel):
    """Synthetic outcomes drawn from the seed, and faults on chosen seeds: to test the runner,
    the store and the report, or to check a Ray cluster in seconds."""

    model_config = ConfigDict(extra="forbid")

    holes: list[str] = Field(default_factory=lambda: ["h1", "h2", "h3"], min_length=1)
    duration_s: float = Field(0.0, ge=0, description="sleep this long")
    allocate_mb: int = Field(0, ge=0, description="touch this much memory")
    success_rate: float = Field(0.94, ge=0, le=1)
    unreachable: list[str] = Field(default_factory=list, description="holes reported unreachable and skipped")
    raise_seeds: list[int] = Field(default_factory=list, description="raise a PegholeError")
    exit_seeds: list[int] = Field(default_factory=list, description="the worker process calls os._exit(3)")
    segfault_seeds: list[int] = Field(default_factory=list, description="the worker process dies of SIGSEGV")
    hang_seeds: list[int] = Field(default_factory=list, description="sleep for an hour (trial timeout)")


def probe_trial(cfg: ProbeConfig, seed: int) -> dict:
    import os

    import numpy as np

    from peghole.errors import PegholeError

    t0 = time.perf_counter()
    if seed in cfg.exit_seeds:
        os._exit(3)
    if seed in cfg.segfault_seeds:
        import ctypes

        ctypes.string_at(0)  # reads address 0: SIGSEGV
    if seed in cfg.raise_seeds:
        raise PegholeError(f"probe: failure on seed {seed} as configured")
    if seed in cfg.hang_seeds:
        time.sleep(3600)
    if cfg.allocate_mb:
        block = np.ones(cfg.allocate_mb * 2**20 // 8)
        block.sum()
        del block
    time.sleep(cfg.duration_s)
    rng = np.random.default_rng(seed)
    holes = []
    for name in cfg.holes:
        err, search, ok = abs(rng.normal(4.0, 1.5)), rng.normal(5.0, 0.25), bool(rng.uniform() < cfg.success_rate)
        if name in cfg.unreachable:
            holes.append(hole_result(name, False, failure_reason="unreachable (probe): skipped"))
        else:
            holes.append(hole_result(name, ok, localized=True, inserted=ok, error_mm=err, plane_error_mm=err,
                                     search_s=search, failure_reason=None if ok else "search timed out (probe)"))
    return {"holes": holes, "draws": {"light": LIGHTS[seed % 3]}, "detail": {},
            "timings_s": {"trial": time.perf_counter() - t0}}


# --- cycle: the whole assembly cycle (peghole run) ---

def cycle_trial(job, seed: int) -> dict:
    """One full cycle (scan, localize, pick and insert every hole, home) with placement,
    fabrication, hand-eye error direction, grasp, friction and the light drawn from ``seed``."""
    from peghole.cell.cycle import run_cycle

    t0 = time.perf_counter()
    job = job.model_copy(deep=True)
    job.seed = seed
    job.camera.light = draw_light(seed)
    job.record = False
    m = run_cycle(job).metrics()
    holes = [hole_result(h["name"], h["inserted"], localized=h["localized"], inserted=h["inserted"],
                         error_mm=h["error_mm"], plane_error_mm=h["plane_error_mm"],
                         axis_error_deg=h["axis_error_deg"], search_s=h["search_s"],
                         failure_reason=h["failure_reason"], source=h["source"], depth_mm=h["depth_mm"],
                         peak_force_n=h["peak_force_n"], grasp_offset_mm=h["grasp_offset_mm"])
             for h in m["holes"]]
    t = m["timings_s"]
    return {"holes": holes, "draws": m["draws"],
            "detail": {"robot_s": t["robot"], "robot_total_s": t["robot_total"],
                       "robot_to_first_peg_s": t["robot_to_first_peg"]},
            "timings_s": t["compute"] | {"trial": time.perf_counter() - t0}}


def _cycle_config():
    from peghole.cell.cycle_config import CycleJob

    return CycleJob


def cycle_hole_names(job) -> list[str]:
    from peghole.cad import load_workpiece

    return [h.name for h in load_workpiece(job.workpiece).holes]


TRIALS: dict[str, TrialKind] = {
    "localize": TrialKind(LocalizeJob, localize_trial, localize_hole_names,
                          "simulated scan + hole localization of a randomly placed part (peghole localize)",
                          lambda job, seed: {"light": draw_light(seed)}),
    "cycle": TrialKind(_cycle_config, cycle_trial, cycle_hole_names,
                       "the whole assembly cycle: scan, localize, pick and insert every hole (peghole run)",
                       lambda job, seed: {"light": draw_light(seed)}),
    "probe": TrialKind(ProbeConfig, probe_trial, lambda cfg: list(cfg.holes),
                       "synthetic outcomes and chosen faults, to test the campaign machinery",
                       lambda cfg, seed: {"light": LIGHTS[seed % 3]}),
}
