"""SSAM conflict types from the angle between travel directions."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.errors import InputError
from rsu.safety.conflict import angle_difference, conflict_type


def test_angle_difference_wraps() -> None:
    got = angle_difference(np.radians([350.0, 10, 0, 90]), np.radians([10.0, 350, 180, -90]))
    np.testing.assert_allclose(np.degrees(got), [20.0, 20, 180, 180])


def test_ssam_thresholds() -> None:
    a = np.zeros(7)
    b = np.radians([0.0, 29.9, 30.1, 60.0, 84.9, 85.1, 180.0])
    got = conflict_type(a, b).tolist()
    assert got == [
        "rear_end",
        "rear_end",
        "lane_change",
        "lane_change",
        "lane_change",
        "crossing",
        "crossing",
    ]
    # across the ±180° seam: 170° and −170° are 20° apart → rear-end
    assert conflict_type([np.radians(170)], [np.radians(-170)]).tolist() == ["rear_end"]
    # thresholds are arguments
    assert conflict_type([0.0], [np.radians(40)], rear_end_max_deg=45).tolist() == ["rear_end"]
    with pytest.raises(InputError, match="conflict thresholds"):
        conflict_type([0.0], [0.0], rear_end_max_deg=90, crossing_min_deg=80)
