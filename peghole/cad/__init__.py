"""Workpieces: meshes with holes, user YAML loading, built-in parts, hole detection."""

from peghole.cad.workpiece import Hole, Workpiece

__all__ = ["Hole", "Workpiece", "load_workpiece"]


def load_workpiece(spec: str) -> Workpiece:
    """A built-in part by name (``panel``, ``plate``) or a user's part from a YAML file."""
    from peghole.cad import builtin

    if spec in builtin.BUILTIN:
        return builtin.BUILTIN[spec]()
    from peghole.cad.loader import load_yaml

    return load_yaml(spec)
