"""Pluggable detectors (one module each) behind :func:`create_detector`.

``create_detector("motion")`` (weight-free, the default), ``"fastestdet[:PATH]"``,
``"yolo:PATH"``; see :mod:`rsu.detect.base` for the registry and the ROI / motion-gate
wrappers.
"""

from __future__ import annotations

from rsu.detect.base import (
    Detector,
    MotionGated,
    RoiFiltered,
    available_detectors,
    create_detector,
    detector_takes_threads,
    parse_detector_spec,
    register_detector,
)

__all__ = [
    "Detector",
    "MotionGated",
    "RoiFiltered",
    "available_detectors",
    "create_detector",
    "detector_takes_threads",
    "parse_detector_spec",
    "register_detector",
]
