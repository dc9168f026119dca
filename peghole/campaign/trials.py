"""The trial kinds of a campaign: every cell of ``peghole.cell.registry`` and ``probe``.

A trial is pure: ``run(config, seed) -> dict`` draws everything random from ``seed``
(placement, light, fabrication deviation, and in the arm cell grasp and friction) and returns a
JSON-ready record::

    holes:     [hole_result(...), ...]   one per hole of the part, in the part's order
    draws:     {name: value}             what was drawn for this trial (shown in the report)
    detail:    {...}                     kind-specific extras (kept in the store)
    timings_s: {stage: seconds}          wall-clock times; ignored when comparing results

A hole that cannot be done (unreachable, not seen) is returned with ``success=False`` and its
``failure_reason``; the trial goes on with the next hole. A trial that cannot go on raises (a
``PegholeError`` for foreseen causes); the runner records it and the campaign goes on.

A campaign's arm and localize trials draw the light from the seed (``draw_light``); the arm
cell's trials keep no per-period traces. A new kind is a new cell in the registry.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from peghole.cell.registry import LIGHTS, CELLS, draw_light, hole_result, run_trial  # noqa: F401  (re-exported)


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


def _cell_kind(name: str) -> TrialKind:
    cell = CELLS[name]

    def run(cfg, seed: int) -> dict:
        if name in ("arm", "localize"):  # a campaign draws the light of every trial
            cfg = cfg.model_copy(deep=True)
            cfg.camera.light = draw_light(seed)
        if name == "arm":
            cfg.record = False
        from peghole.campaign.stages import reporter

        return run_trial(cell, cfg, seed, reporter(seed))  # the campaign's progress line shows the stage

    return TrialKind(cell.config_model, run, cell.hole_names, cell.doc, cell.draws)


TRIALS: dict[str, TrialKind] = {name: _cell_kind(name) for name in CELLS} | {
    "probe": TrialKind(ProbeConfig, probe_trial, lambda cfg: list(cfg.holes),
                       "synthetic outcomes and chosen faults, to test the campaign machinery",
                       lambda cfg, seed: {"light": LIGHTS[seed % 3]}),
}
