"""The cells, one registry (after dm_control's ``suite.load``): ``load(name) -> Cell``.

A cell is one kind of trial with the same shape as every other:

    config model (pydantic, strict)  ──  run(config, seed, progress) -> result
    result ──► record(result)   the campaign's record: holes (``hole_result``), draws, detail, timings_s
           ──► summary(result)  the JSON-ready report (``--json``)
           ──► show(result, console)             the terminal table
           ──► write(result, config, folder)     the run folder: config.yaml, the report, plots
           ──► success(result)                   did it do what was asked (the exit code)

``options`` are the command-line options the cell has, each the config field it sets and the
conversion from the option's unit; ``peghole run --cell X`` refuses any other option by name.
``peghole run``, ``peghole campaign --kind X`` and the benchmarks all go through ``load``.

The cells are listed explicitly in ``CELLS``; their modules are imported when a cell is loaded,
so that the command line stays fast.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from peghole.cell.report import json_number
from peghole.errors import ConfigError

Progress = Callable[[str], None]


@dataclass(frozen=True)
class Option:
    """A command-line option of a cell: the config field it sets (dotted path) and the conversion
    of the option's value to the field's SI unit."""

    field: str
    convert: Callable[[Any], Any] = lambda v: v
    help: str = ""


def plug_world(v: str) -> dict:
    """``--world`` of the plug cell: the camera's noise (``sensors.plug_sensor``): nominal the
    structured light, hard a D435 with its artifacts."""
    return {"noise": "d435", "world": "hard"} if v == "hard" else {"noise": "structured_light", "world": "nominal"}


def mm(v: float) -> float:
    return float(v) * 1e-3


def controller_skill(name: str) -> dict:
    """``--controller ours|seed``: the whole ``skill`` section of that controller
    (``peghole.control.seed_profile``; imported only when the option is given)."""
    from peghole.control.seed_profile import controller_skill_dict

    return controller_skill_dict(name)


def registration_perception(name: str) -> dict:
    """``--registration ours|seed``: the whole ``perception`` section of that localization
    (``peghole.perception.seed_profile``; imported only when the option is given)."""
    from peghole.perception.seed_profile import registration_perception_dict

    return registration_perception_dict(name)


_REGISTRATION_HELP = ("ours (the default perception settings) or seed (seed 000's Algorithm 1 as published: the "
                      "views in camera 1's frame, FPFH + RANSAC + ICP, holes from the CAD); it sets the whole "
                      "perception section, other options go on top")

_CONTROLLER_HELP = ("ours (the default skill settings) or seed (seed 000 as published: Table 1 gains, eq. 19, the "
                    "approach through the admittance); it sets the whole skill section, other options go on top")


@dataclass(frozen=True)
class Cell:
    name: str
    doc: str
    config_model: Callable[[], type[BaseModel]]
    run: Callable[[BaseModel, int, Progress | None], Any]
    record: Callable[[Any], dict]
    summary: Callable[[Any], dict]
    show: Callable[[Any, Any], None]
    write: Callable[[Any, BaseModel, Path], list[Path]]
    success: Callable[[Any], bool]
    hole_names: Callable[[BaseModel], list[str]]
    options: Mapping[str, Option] = field(default_factory=dict)
    draws: Callable[[BaseModel, int], dict] = lambda cfg, seed: {}
    default_folder: str = "runs/{cell}-{seed}"

    @property
    def config(self) -> type[BaseModel]:
        return self.config_model()

    def configure(self, base: BaseModel | None = None, options: Mapping[str, Any] | None = None,
                  sets: Mapping[str, Any] | None = None) -> BaseModel:
        """The cell's config: ``base`` (or the default) with the given command-line ``options``
        (names as in ``self.options``; any other is refused with its name) and ``sets`` (dotted
        field paths, e.g. ``{"skill.search.pattern": "lissajous"}``) applied, then validated
        like a file."""
        doc = (base or self.config()).model_dump()
        for name, value in (options or {}).items():
            if name not in self.options:
                have = ", ".join(sorted(self.options)) or "none"
                raise ConfigError(f"{name} is not an option of the {self.name} cell (its options: {have})")
            opt = self.options[name]
            _set_path(doc, opt.field, opt.convert(value), f"{name}")
        for path, value in (sets or {}).items():
            _set_path(doc, path, value, f"--set {path}")
        try:
            return self.config.model_validate(doc)
        except ValidationError as e:
            from peghole.config import validation_message

            raise ConfigError(f"{self.name} cell: {validation_message(e)}") from None


def _set_path(doc: dict, path: str, value: Any, what: str) -> None:
    keys = path.split(".")
    d = doc
    for k in keys[:-1]:
        if not isinstance(d, dict) or k not in d or not isinstance(d[k], dict):
            raise ConfigError(f"{what}: no config section {k!r} in {path!r}")
        d = d[k]
    if keys[-1] not in d:
        raise ConfigError(f"{what}: no config field {keys[-1]!r} in {path!r} (fields: {', '.join(d)})")
    d[keys[-1]] = value


def hole_result(name: str, success: bool, *, localized: bool | None = None, inserted: bool | None = None,
                error_mm: float | None = None, plane_error_mm: float | None = None,
                axis_error_deg: float | None = None, search_s: float | None = None,
                failure_reason: str | None = None, **extra: Any) -> dict:
    """One hole's outcome. ``success`` is what the success rate counts (localized for the
    perception trial, inserted for the insertion cells); ``error_mm`` the 3D distance of the
    estimated hole centre from the true one, ``plane_error_mm`` its part in the plane of the hole
    neighbourhood (the seed's position error); ``search_s`` the duration of the search phase (None
    where there is none)."""
    return {"name": name, "success": bool(success), "localized": localized, "inserted": inserted,
            "error_mm": json_number(error_mm), "plane_error_mm": json_number(plane_error_mm),
            "axis_error_deg": json_number(axis_error_deg), "search_s": json_number(search_s),
            "failure_reason": failure_reason, **extra}


def _lazy(target: str) -> Callable:
    """``module:function``, imported at the first call (the cells' modules are heavy)."""
    module, name = target.split(":")

    def call(*args, **kwargs):
        return getattr(importlib.import_module(module), name)(*args, **kwargs)

    call.__name__ = name
    call.__qualname__ = target
    return call


def _model(target: str) -> Callable[[], type[BaseModel]]:
    module, name = target.split(":")
    return lambda: getattr(importlib.import_module(module), name)


def draw_light(seed: int) -> str:
    """The light of trial ``seed``, uniform over normal/dim/bright, from a stream independent of
    the job's own ``default_rng(seed)`` (which places and fabricates the part)."""
    import numpy as np

    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0x119,)))
    return LIGHTS[int(rng.integers(len(LIGHTS)))]


LIGHTS = ("normal", "dim", "bright")

_C = "peghole.cell.cells"  # the adaptors of each cell's job module to this interface

CELLS: dict[str, Cell] = {
    "arm": Cell(
        "arm", "the FR3 eye-in-hand cell: scan, localize, pick and insert every hole, home",
        _model("peghole.cell.cycle_config:CycleJob"), _lazy(f"{_C}:arm_run"), _lazy(f"{_C}:arm_record"),
        _lazy(f"{_C}:arm_summary"), _lazy(f"{_C}:arm_show"), _lazy(f"{_C}:arm_write"), _lazy(f"{_C}:arm_success"),
        _lazy(f"{_C}:arm_hole_names"),
        options={"--controller": Option("skill", controller_skill, _CONTROLLER_HELP),
                 "--registration": Option("perception", registration_perception, _REGISTRATION_HELP),
                 "--workpiece": Option("scene.workpiece"), "--resting-face": Option("scene.resting_face"),
                 "--clearance-mm": Option("workcell.clearance_m", mm),
                 "--light": Option("camera.light"), "--views": Option("scan.n_views"),
                 "--hand-eye": Option("hand_eye.mode"), "--calibration": Option("hand_eye.calibration_file", str),
                 "--placement": Option("scene.placement"), "--distractors": Option("scene.distractors"),
                 "--world": Option("world.profile", help="nominal or hard (issue #18: D435 artifacts, tilted table and "
                                                          "part, an uncalibrated arm, a sharp peg, friction 0.1-0.6, "
                                                          "0.1 mm clearance)")},
        draws=lambda cfg, seed: {"light": draw_light(seed)}, default_folder="runs/cycle-{seed}"),
    "insert": Cell(
        "insert", "one compliant insertion into one hole whose estimate is off by a given error",
        _model("peghole.cell.insert_job:InsertJob"), _lazy(f"{_C}:insert_run"), _lazy(f"{_C}:insert_record"),
        _lazy(f"{_C}:insert_summary"), _lazy(f"{_C}:insert_show"), _lazy(f"{_C}:insert_write"),
        lambda r: bool(r.success), lambda cfg: [cfg.hole or _lazy(f"{_C}:first_hole")(cfg.workpiece)],
        options={"--controller": Option("skill", controller_skill, _CONTROLLER_HELP),
                 "--workpiece": Option("workpiece"), "--hole": Option("hole"),
                 "--position-error-mm": Option("position_error_m", mm), "--axis-error-deg": Option("axis_error_deg"),
                 "--clearance-mm": Option("workcell.clearance_m", mm), "--pattern": Option("skill.search.pattern")}),
    "gantry": Cell(
        "gantry", "the 2D cell: calibrated top and side cameras, template matching, a gantry driven in pulses",
        _model("peghole.cell.gantry_config:GantryCellConfig"), _lazy(f"{_C}:gantry_run"),
        _lazy(f"{_C}:gantry_record"), _lazy(f"{_C}:gantry_summary"), _lazy(f"{_C}:gantry_show"),
        _lazy(f"{_C}:gantry_write"), lambda r: all(p["inserted"] for p in r["pegs"]),
        lambda cfg: [f"peg_{s}" for s in cfg.scene.shapes], options={"--renderer": Option("renderer")}),
    "plug": Cell(
        "plug", "the eye-to-hand plug cell: depth segmentation (attention U-net), 6D pose, insertion",
        _model("peghole.cell.plug_job:PlugJob"), _lazy(f"{_C}:plug_run"), _lazy(f"{_C}:plug_record"),
        lambda r: r, _lazy(f"{_C}:plug_show"), _lazy(f"{_C}:plug_write"),
        lambda r: bool(r.get("success", r.get("insertion") is None)), lambda cfg: ["bore"],
        options={"--segmenter": Option("segmenter"), "--clearance-mm": Option("workcell.clearance_m", mm),
                 "--registration": Option("pose.pipeline", help="ours or seed (seed 002 sec. 3.2 as published: SOR "
                                                                 "eq. 5, voxel grid, SAC-IA, point-to-point ICP)"),
                 "--world": Option("scene.sensor", plug_world, help="nominal: the cell's structured light; hard: a "
                                                                    "D435's noise and artifacts (issue #22)")}),
    "localize": Cell(
        "localize", "a simulated eye-in-hand scan of a randomly placed part, every hole localized",
        _model("peghole.config:LocalizeJob"), _lazy(f"{_C}:localize_run"), _lazy(f"{_C}:localize_record"),
        _lazy(f"{_C}:localize_summary"), _lazy(f"{_C}:localize_show"), _lazy(f"{_C}:localize_write"),
        _lazy(f"{_C}:localize_success"), _lazy(f"{_C}:localize_hole_names"),
        options={"--registration": Option("perception", registration_perception, _REGISTRATION_HELP),
                 "--workpiece": Option("scene.workpiece"), "--views": Option("scan.n_views"),
                 "--light": Option("camera.light"), "--max-offset-mm": Option("scene.max_offset_m", mm),
                 "--max-yaw-deg": Option("scene.max_yaw_deg"), "--fabrication-mm": Option("scene.fabrication_m", mm),
                 "--placement": Option("scene.placement"), "--distractors": Option("scene.distractors"),
                 "--faces": Option("scene.faces"), "--resting-face": Option("scene.resting_face"),
                 "--hand-eye-error-mm": Option("camera_pose.hand_eye.translation_m", mm),
                 "--hand-eye-error-deg": Option("camera_pose.hand_eye.rotation_deg"),
                 "--world": Option("world.profile", help="nominal or hard (issue #18: D435 artifacts, tilted table "
                                                          "and part)")},
        draws=lambda cfg, seed: {"light": draw_light(seed)}),
}


def names() -> list[str]:
    return list(CELLS)


def load(name: str) -> Cell:
    """The cell called ``name``; ConfigError listing the cells for any other name."""
    if name not in CELLS:
        raise ConfigError(f"unknown cell {name!r}; the cells: {', '.join(CELLS)}")
    return CELLS[name]


def run_trial(cell: Cell, config: BaseModel, seed: int, progress: Progress | None = None) -> dict:
    """One campaign trial: the cell run at ``seed`` and its record, with the trial's wall time."""
    t0 = time.perf_counter()
    record = cell.record(cell.run(config, seed, progress))
    record["timings_s"] = record.get("timings_s", {}) | {"trial": time.perf_counter() - t0}
    return record
