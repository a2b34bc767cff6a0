"""Self-calibration of a fixed traffic camera from the vehicles that pass.

* :class:`SelfCalibrator` — running joint robust estimate (``update`` / ``refine`` /
  ``estimate``; see :mod:`calibration.selfcal.calibrator`).
* :class:`VehicleObservation` — one vehicle's 12 keypoints in one frame.
* :mod:`calibration.selfcal.baseline` — the source report's per-vehicle method (a full
  Tsai camera per vehicle, averaged), kept as the benchmark's baseline.
* :mod:`calibration.selfcal.synth` — synthetic traffic for tests and benchmarks.
"""

from __future__ import annotations

from calibration.selfcal.calibrator import SelfCalConfig, SelfCalEstimate, SelfCalibrator
from calibration.selfcal.observation import VehicleObservation, make_observation

__all__ = [
    "SelfCalConfig",
    "SelfCalEstimate",
    "SelfCalibrator",
    "VehicleObservation",
    "make_observation",
]
