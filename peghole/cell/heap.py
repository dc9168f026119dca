"""Freed memory handed back at a phase boundary (issue #20: the peak resident memory of ``peghole run``).

glibc keeps the pages of freed small blocks in its heap (MuJoCo's model compiles, Open3D's clouds,
numpy's temporaries below the mmap threshold): the resident size only grows from phase to phase.
``release()`` collects the garbage cycles (matplotlib's figures, the workcells) and trims the heap.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import sys

_TRIM = None


def _malloc_trim():
    """glibc's ``malloc_trim`` (None elsewhere: musl, macOS)."""
    global _TRIM
    if _TRIM is None:
        _TRIM = False
        if sys.platform.startswith("linux"):
            try:
                _TRIM = ctypes.CDLL("libc.so.6").malloc_trim
            except (OSError, AttributeError):
                pass
    return _TRIM or None


def release(collect: bool = True) -> None:
    """Collect the garbage cycles (``collect``: ~0.1 s of CPU with the cycle's libraries loaded), then
    return the heap's free pages to the OS (~2 ms). Numbers are untouched: only memory nothing refers to
    any more is freed."""
    if collect:
        gc.collect()
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@contextlib.contextmanager
def new_objects_only():
    """A block whose ``release()`` calls look only at the objects made inside it: everything older is
    collected once on the way in and then set aside (``gc.freeze``), so that each collection inside costs
    milliseconds instead of ~0.1 s; on the way out it rejoins the oldest generation (``gc.unfreeze``).
    Where objects are already frozen (someone else's freeze) the block changes nothing."""
    release()
    if gc.get_freeze_count():
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()
