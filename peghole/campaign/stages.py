"""The stage each running trial of a campaign is at, for the campaign's progress line.

A worker's trial reports its stages (the cell's ``progress``) into one small file per trial,
``<folder>/<seed>.txt``, one line per stage reached so far (written whole: temporary file, then
rename), when the campaign set ``PEGHOLE_STAGE_DIR`` (the local workers inherit it). ``running``
reads each running trial's current stage back, ``history`` all its stages (so that a watcher that
polls misses none of a fast trial's). Nothing is written when the variable is not set (a trial
run on its own, Ray workers on other machines).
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
    seen: list[str] = []

    def report(stage: str) -> None:
        seen.append(" ".join(stage.split()))  # one line a stage
        try:
            tmp = path.with_name(f".{path.name}.{os.getpid()}")
            tmp.write_text("\n".join(seen), encoding="utf-8")
            os.replace(tmp, path)
        except OSError:  # progress is best effort: never fail a trial over it
            pass

    return report


def history(folder: Path, seed: int | None = None) -> dict[int, list[str]]:
    """seed -> every stage its trial reported so far, in order (only ``seed``'s when given)."""
    out = {}
    for p in sorted(Path(folder).glob("*.txt" if seed is None else f"{seed}.txt")):
        try:
            lines = p.read_text(encoding="utf-8").splitlines()
            out[int(p.stem)] = [line for line in lines if line.strip()]
        except (OSError, ValueError):
            continue
    return {k: v for k, v in out.items() if v}


def running(folder: Path) -> dict[int, str]:
    """seed -> the stage its trial last reported."""
    return {k: v[-1] for k, v in history(folder).items()}


def finished(folder: Path, seed: int) -> None:
    (Path(folder) / f"{seed}.txt").unlink(missing_ok=True)
