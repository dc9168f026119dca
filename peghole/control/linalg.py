"""Tiny dense solves for the 1 kHz loop.

``solve(A, b)`` is ``np.linalg.solve`` for one float64 system: the same LAPACK ``gesv`` gufunc
that numpy calls (so the same bits), without the wrapper's per-call type and shape handling
(~6 µs against ~1.6 µs for a 6 × 6 system). A singular or non-finite system goes back through
``np.linalg.solve``, which raises ``LinAlgError`` or propagates the NaN exactly as before.
"""

from __future__ import annotations

import math

import numpy as np

try:  # numpy's own kernel; private, so fall back to the public call where it is missing
    from numpy.linalg import _umath_linalg

    _SOLVE1 = _umath_linalg.solve1
except (ImportError, AttributeError):  # pragma: no cover - another numpy layout
    _SOLVE1 = None


def solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with A x = b for float64 A (n, n) and b (n,); bit-identical to ``np.linalg.solve``."""
    if _SOLVE1 is None or A.dtype != np.float64 or b.dtype != np.float64 or b.ndim != 1:
        return np.linalg.solve(A, b)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore", under="ignore"):
        x = _SOLVE1(A, b, signature="dd->d")
    if not math.isfinite(float(x @ x)):
        return np.linalg.solve(A, b)  # the public path: LinAlgError for a singular A, as before
    return x
