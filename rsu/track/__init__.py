"""Tracking: image-space association (ByteTrack) and per-track ground-plane filters.

:func:`create_motion_filter` picks the per-track ground filter by name:
``"kalman-ca"`` (default), ``"kalman-cv"``, ``"kalman-imm"`` (the two mixed) or
``"seed003"`` (the seed-003 smoothing baseline); an unknown name raises
:class:`ConfigError` listing the valid ones.
"""

from __future__ import annotations

from typing import Any

from rsu.errors import ConfigError
from rsu.track.bytetrack import ByteTracker, Track, TrackState
from rsu.track.imm import GroundIMM
from rsu.track.kalman import GroundKalman, GroundState
from rsu.track.smoothing_baseline import SmoothingBaseline, refine_trajectory

MOTION_FILTERS = ("kalman-ca", "kalman-cv", "kalman-imm", "seed003")


def create_motion_filter(
    name: str = "kalman-ca", **options: Any
) -> GroundKalman | SmoothingBaseline:
    """A fresh ground-plane filter for one track; ``options`` go to its constructor."""
    if name == "kalman-ca":
        return GroundKalman("ca", **options)
    if name == "kalman-cv":
        return GroundKalman("cv", **options)
    if name == "kalman-imm":
        return GroundIMM(**options)
    if name == "seed003":
        return SmoothingBaseline(**options)
    raise ConfigError(f"unknown motion filter {name!r}; valid: {', '.join(MOTION_FILTERS)}")


__all__ = [
    "MOTION_FILTERS",
    "ByteTracker",
    "GroundIMM",
    "GroundKalman",
    "GroundState",
    "SmoothingBaseline",
    "Track",
    "TrackState",
    "create_motion_filter",
    "refine_trajectory",
]
