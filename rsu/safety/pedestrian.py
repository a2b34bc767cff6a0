"""Pedestrian risk (seed 004): a vehicle–pedestrian pair whose TTC is at most 3.0 s.

Seed 004 warns when a pedestrian's walking path and approach speed relative to a vehicle bring
the time to collision to 3.0 s or less, giving the driver a 2–3 s head start. Here the TTC is
the same 2-D box TTC as between vehicles (the pedestrian is a small box), so a pedestrian
walking across a lane is caught before they step in front of the vehicle; only the pairing
rules and thresholds are specific to pedestrians.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from rsu.safety.state import RoadUsers

#: Seed 004's safety envelope.
PEDESTRIAN_TTC_S = 3.0


def pedestrian_vehicle_pairs(
    users: RoadUsers, i: npt.NDArray[np.int64], j: npt.NDArray[np.int64]
) -> npt.NDArray[np.bool_]:
    """(M,) bool, True where exactly one of the pair is a pedestrian (the other a vehicle)."""
    ped = users.is_pedestrian
    return ped[i] != ped[j]


def pedestrian_pairs(
    users: RoadUsers, i: npt.NDArray[np.int64], j: npt.NDArray[np.int64]
) -> npt.NDArray[np.bool_]:
    """(M,) bool, True where both are pedestrians (people do not get collision warnings
    against each other)."""
    ped = users.is_pedestrian
    return ped[i] & ped[j]


def order_vehicle_first(
    users: RoadUsers, i: npt.NDArray[np.int64], j: npt.NDArray[np.int64]
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Swap pairs so that the vehicle comes first and the pedestrian second."""
    swap = users.is_pedestrian[i] & ~users.is_pedestrian[j]
    return np.where(swap, j, i), np.where(swap, i, j)
