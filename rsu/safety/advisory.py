"""Advisory speed for a closing rear-end pair (seed 002's safe speed).

Seed 002 keeps the relative speed to the vehicle ahead at zero: the "speed limit" it advises
is the follower speed that makes the closing speed vanish. On the ground plane that is the
leader's velocity projected on the follower's direction of travel, floored at 0 (a leader
moving away backwards cannot be matched by reversing).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from rsu.safety.state import RoadUsers

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def _direction(users: RoadUsers, idx: IntArray) -> FloatArray:
    theta = users.travel_direction()[idx]
    return np.stack([np.cos(theta), np.sin(theta)], axis=1)


def rear_end_roles(users: RoadUsers, i: IntArray, j: IntArray) -> tuple[IntArray, IntArray]:
    """(follower, leader) indices of each pair: the leader is ahead along the mean direction
    of travel of the two."""
    d = _direction(users, i) + _direction(users, j)
    ahead_j = np.einsum("md,md->m", users.xy[j] - users.xy[i], d) >= 0.0
    return np.where(ahead_j, i, j), np.where(ahead_j, j, i)


def closing_speed(users: RoadUsers, follower: IntArray, leader: IntArray) -> FloatArray:
    """(M,) m/s, how fast the follower gains on the leader along the follower's direction."""
    u = _direction(users, follower)
    return np.einsum("md,md->m", users.v[follower] - users.v[leader], u)


def advisory_speed(users: RoadUsers, follower: IntArray, leader: IntArray) -> FloatArray:
    """(M,) m/s, the follower speed that brings the closing speed to zero (≥ 0)."""
    u = _direction(users, follower)
    return np.maximum(np.einsum("md,md->m", users.v[leader], u), 0.0)
