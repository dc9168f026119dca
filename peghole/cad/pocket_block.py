"""A near-symmetric part for the next-best view (issue #16): a 180 x 120 x 30 mm block with two
10 mm bores point-symmetric about its centre (one of them the task's hole ``h1``, 12 mm of
insertion) and a pocket 20 mm deep in its +x end face, under the top. From above the half turn
about z looks the same (the prior-free localization reports it ambiguous); from the side the
pocket tells. ``write`` puts it on disk as a user part (STL + YAML, peghole.cad.loader)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

#: x, y, z ranges of the pocket (part frame, m); the top face is z = 0
POCKET = ((0.07, 0.10), (-0.035, 0.035), (-0.022, -0.008))


def mesh() -> trimesh.Trimesh:
    """The block (module docstring), exact booleans (manifold3d)."""
    box = trimesh.creation.box((0.18, 0.12, 0.03))
    box.apply_translation([0.0, 0.0, -0.015])
    cuts = [trimesh.creation.cylinder(0.005, 0.05, sections=48) for _ in range(2)]
    cuts[0].apply_translation([0.05, 0.02, -0.015])
    cuts[1].apply_translation([-0.05, -0.02, -0.015])
    lo, hi = np.array(POCKET).T
    pocket = trimesh.creation.box(hi - lo)
    pocket.apply_translation((lo + hi) / 2)
    return trimesh.boolean.difference([box, *cuts, pocket], engine="manifold")


def write(folder: str | Path) -> Path:
    """The block as a user part in ``folder``: pocket_block.stl and pocket_block.yaml (returned),
    the one hole the cycle inserts into."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    mesh().export(folder / "pocket_block.stl")
    (folder / "pocket_block.yaml").write_text(
        "name: pocket_block\nmesh: pocket_block.stl\nunits: m\n"
        "holes:\n  - {name: h1, center: [0.05, 0.02, 0.0], axis: [0, 0, 1], diameter: 0.010, depth: 0.03, "
        "insert_depth: 0.012}\n")
    return folder / "pocket_block.yaml"
