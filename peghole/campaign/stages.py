"""The stage each running trial of a campaign is at, for the campaign's progress line.

A worker's trial reports its stages (the cell's ``progress``) into one small file per trial,
``<folder>/<seed>.txt`` (written whole: temporary file, then rename), when the campaign set
``PEGHOLE_STAGE_DIR`` (the local workers inherit it); ``running`` reads them back. Nothing is
written when the variable is not set (a trial run on its own, Ray workers on other machines).
"""

from __future__ import annotations

import os
from pathlib import Path

ENV = "PEGHOLE_STAGE_DIR"


def reporter(seed: int):
    """The ``progress`` callable of the trial with ``seed``, or None when no campaign listens."""
    folder = os.environ.get(ENV)
    if not folder:
        return None
    path = Path(folder) / f"{seed}.txt"

    def report(stage: str) -> None:
        try:
            tmp = path.with_name(f".{path.name}.{os.getpid()}")
            tmp.write_text(stage, encoding="utf-8")
            os.replace(tmp, path)
        except OSError:  # progress is best effort: never fail a trial over it
            pass

    return report


def running(folder: Path) -> dict[int, str]:
    """seed -> the stage its trial last reported."""
    out = {}
    for p in sorted(Path(folder).glob("*.txt")):
        try:
            out[int(p.stem)] = p.read_text(encoding="utf-8").strip()
        except (OSError, ValueError):
            continue
    return out


def finished(folder: Path, seed: int) -> None:
    (Path(folder) / f"{seed}.txt").unlink(missing_ok=True)
