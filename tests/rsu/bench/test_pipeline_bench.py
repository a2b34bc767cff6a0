"""``rsu bench pipeline`` helpers (the benchmark itself runs in the slow suite / by hand)."""

from __future__ import annotations

import math

import pytest

from rsu.bench.pipeline import _overrides, _steady_fps
from rsu.errors import InputError


def test_set_overrides_parse_yaml_values_per_section() -> None:
    assert _overrides(["detector.ahead=false", "keypoints.max_per_frame=3",
                       "detector.threads=1"]) == {
        "detector": {"ahead": False, "threads": 1}, "keypoints": {"max_per_frame": 3}}
    for bad in ("detector", "ahead=false", ".x=1", "detector.=1"):
        with pytest.raises(InputError, match=r"SECTION\.KEY=VALUE"):
            _overrides([bad])


def test_steady_fps_counts_the_intervals_between_completions() -> None:
    assert _steady_fps([10.0, 10.5, 11.0, 11.5]) == pytest.approx(2.0)
    assert math.isnan(_steady_fps([1.0]))
