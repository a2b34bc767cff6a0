"""Errors of the calibration package."""

from __future__ import annotations


class CalibrationError(ValueError):
    """Input that cannot be calibrated (too few points, degenerate geometry, NaN, ...).

    The message says which input is at fault and why.
    """
