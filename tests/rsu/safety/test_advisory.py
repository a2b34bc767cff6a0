"""Seed 002's advisory speed: the follower speed that zeroes the closing speed."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.safety.advisory import advisory_speed, closing_speed, rear_end_roles
from rsu.safety.state import RoadUsers


def pair(x_leader: float, v_follow: tuple, v_lead: tuple) -> RoadUsers:
    return RoadUsers(
        id=[7, 8],
        cls=["car", "bus"],
        xy=[[0.0, 0.0], [x_leader, 0.5]],
        v=[v_follow, v_lead],
        a=np.zeros((2, 2)),
        heading=[0.0, 0.0],
        length=[4.5, 12.0],
        width=[1.8, 2.5],
    )


def test_follower_leader_and_advisory() -> None:
    # follower at 20 m/s, leader 30 m ahead at 12 m/s: closing 8 m/s, advise 12 m/s
    u = pair(30.0, (20.0, 0.0), (12.0, 0.0))
    f, ld = rear_end_roles(u, np.array([1]), np.array([0]))  # pair order does not matter
    assert (f[0], ld[0]) == (0, 1)
    assert closing_speed(u, f, ld)[0] == pytest.approx(8.0)
    assert advisory_speed(u, f, ld)[0] == pytest.approx(12.0)


def test_advisory_projects_leader_on_follower_direction() -> None:
    # leader drifting sideways at 1 m/s while doing 10 m/s along the lane: only its speed
    # along the follower's direction counts → 10 m/s
    u = pair(20.0, (15.0, 0.0), (10.0, 1.0))
    f, ld = rear_end_roles(u, np.array([0]), np.array([1]))
    assert advisory_speed(u, f, ld)[0] == pytest.approx(10.0)
    # a leader reversing towards the follower cannot be matched: advise 0 (stop)
    u = pair(20.0, (5.0, 0.0), (-2.0, 0.0))
    f, ld = rear_end_roles(u, np.array([0]), np.array([1]))
    assert advisory_speed(u, f, ld)[0] == 0.0
    assert closing_speed(u, f, ld)[0] == pytest.approx(7.0)
