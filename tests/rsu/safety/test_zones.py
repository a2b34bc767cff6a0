"""Zones: point-in-polygon, priorities, validation."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.errors import ConfigError, InputError
from rsu.safety.zones import Zone, ZoneMap, points_in_polygon

# an L-shaped (concave) polygon: the unit square [0,2]² minus its top-right quarter
L_SHAPE = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], dtype=float)


def test_points_in_concave_polygon() -> None:
    pts = np.array([[0.5, 0.5], [1.5, 0.5], [0.5, 1.5], [1.5, 1.5], [3, 0.5], [-0.1, 1]])
    assert points_in_polygon(pts, L_SHAPE).tolist() == [True, True, True, False, False, False]
    # winding direction does not matter
    assert points_in_polygon(pts, L_SHAPE[::-1]).tolist() == [True, True, True, False, False, False]


def test_priority_wins_where_zones_overlap() -> None:
    # seed 002's layout generalised: an emergency region in front with two side regions
    # overlapping its edges; the emergency region has the highest priority
    emergency = Zone("emergency", [[-1.75, 0], [1.75, 0], [1.75, 50], [-1.75, 50]], priority=2)
    left = Zone("left", [[-5.5, 0], [-1.0, 0], [-1.0, 50], [-5.5, 50]], priority=1)
    right = Zone("right", [[1.0, 0], [5.5, 0], [5.5, 50], [1.0, 50]], priority=1)
    zm = ZoneMap([left, emergency, right])
    got = zm.assign(np.array([[0.0, 10], [-1.5, 10], [-3.0, 10], [1.5, 5], [4.0, 5], [9, 9]]))
    # indices into [left, emergency, right]; −1 outside
    assert got.tolist() == [1, 1, 0, 1, 2, -1]
    # equal priority: the first listed wins
    zm2 = ZoneMap([Zone("a", L_SHAPE), Zone("b", L_SHAPE)])
    assert zm2.assign([[0.5, 0.5]]).tolist() == [0]


def test_rectangle_zone() -> None:
    z = Zone.rectangle("lane", (10.0, 0.0), 20.0, 3.5, np.pi / 2, speed_limit_mps=13.9)
    # runs along +y from y = −10 to 10, x within 10 ± 1.75
    assert z.contains([[10.0, 9.0], [11.5, -9.0], [12.0, 0.0], [10.0, 11.0]]).tolist() == [
        True,
        True,
        False,
        False,
    ]
    assert z.direction_rad == pytest.approx(np.pi / 2) and z.speed_limit_mps == 13.9


def test_zone_validation() -> None:
    with pytest.raises(InputError, match=r"polygon must be \(K>=3, 2\), got \(2, 2\)"):
        Zone("z", [[0, 0], [1, 1]])
    with pytest.raises(InputError, match="zero area"):
        Zone("z", [[0, 0], [1, 1], [2, 2]])
    with pytest.raises(InputError, match="speed_limit_mps"):
        Zone("z", L_SHAPE, speed_limit_mps=0.0)
    with pytest.raises(ConfigError, match="duplicate zone names"):
        ZoneMap([Zone("z", L_SHAPE), Zone("z", L_SHAPE)])
