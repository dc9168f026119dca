"""Workpieces: meshes with holes, user YAML loading, built-in parts, hole detection."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from peghole.cad.workpiece import Hole, Workpiece

__all__ = ["Hole", "Workpiece", "load_workpiece"]


def __getattr__(name: str):
    """Lazy re-exports: importing a ``peghole.cad`` submodule (the CLI) does not load trimesh."""
    if name in ("Hole", "Workpiece"):
        from peghole.cad import workpiece

        return getattr(workpiece, name)
    raise AttributeError(name)


CAD_SUFFIXES = (".step", ".stp", ".iges", ".igs")  # read through OpenCascade (the ``cad`` extra)


def load_workpiece(spec: str) -> Workpiece:
    """A built-in part by name (``panel``, ``plate``), a zoo part (``zoo:FAMILY:SEED``, see
    peghole.cad.zoo), a STEP/IGES file (holes read from the B-rep, see peghole.cad.step), or a
    user's part from a YAML file."""
    from peghole.cad import builtin

    if str(spec).startswith("zoo:"):
        from peghole.cad import zoo

        return zoo.part(*zoo.parse(str(spec)))
    if spec in builtin.BUILTIN:
        return builtin.BUILTIN[spec]()
    if str(spec).lower().endswith(CAD_SUFFIXES):
        from peghole.cad.step import load_step

        return load_step(spec)
    from peghole.cad.loader import load_yaml

    return load_yaml(spec)
