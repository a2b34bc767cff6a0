"""Pedestrian pairing rules."""

from __future__ import annotations

import numpy as np

from rsu.safety.pedestrian import (
    PEDESTRIAN_TTC_S,
    order_vehicle_first,
    pedestrian_pairs,
    pedestrian_vehicle_pairs,
)
from rsu.safety.state import RoadUsers


def test_pairing() -> None:
    u = RoadUsers(
        id=[1, 2, 3, 4],
        cls=["pedestrian", "car", "pedestrian", "bicycle"],
        xy=np.zeros((4, 2)),
        v=np.zeros((4, 2)),
        a=np.zeros((4, 2)),
        heading=np.zeros(4),
        length=[0.5, 4, 0.5, 1.8],
        width=[0.5, 1.8, 0.5, 0.6],
    )
    i, j = np.triu_indices(4, 1)
    assert pedestrian_vehicle_pairs(u, i, j).tolist() == [True, False, True, True, False, True]
    assert pedestrian_pairs(u, i, j).tolist() == [False, True, False, False, False, False]
    vi, pj = order_vehicle_first(u, np.array([0, 1]), np.array([1, 2]))
    assert vi.tolist() == [1, 1] and pj.tolist() == [0, 2]
    assert PEDESTRIAN_TTC_S == 3.0  # seed 004's envelope
