"""Warnings of the calibration package: the result is usable, but a view or a pose looks wrong."""

from __future__ import annotations

import warnings


class CalibrationWarning(UserWarning):
    """A calibration finished, but some input (named in the message) looks bad."""


def warn(message: str) -> None:
    warnings.warn(message, CalibrationWarning, stacklevel=3)
