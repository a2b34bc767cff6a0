"""Conflict type from the angle between two road users' directions of travel (FHWA SSAM).

The Surrogate Safety Assessment Model classifies a conflict by the absolute difference of
the two travel directions: below 30° it is a rear-end conflict, above 85° a crossing
conflict, and in between a lane change. (SSAM files head-on paths, near 180°, under
crossing; the thresholds are arguments here.)
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from rsu.errors import InputError

REAR_END = "rear_end"
LANE_CHANGE = "lane_change"
CROSSING = "crossing"
CONFLICT_TYPES: tuple[str, ...] = (REAR_END, LANE_CHANGE, CROSSING)


def angle_difference(a: npt.ArrayLike, b: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Absolute difference of two directions, rad in [0, π], elementwise."""
    d = np.mod(np.asarray(b, dtype=np.float64) - np.asarray(a, dtype=np.float64), 2 * np.pi)
    return np.minimum(d, 2 * np.pi - d)


def conflict_type(
    direction_i: npt.ArrayLike,
    direction_j: npt.ArrayLike,
    *,
    rear_end_max_deg: float = 30.0,
    crossing_min_deg: float = 85.0,
) -> npt.NDArray[np.str_]:
    """SSAM conflict type of each pair.

    Args:
        direction_i, direction_j: (M,) rad, directions of travel of the two users.
        rear_end_max_deg: differences below this are rear-end conflicts.
        crossing_min_deg: differences above this are crossing conflicts.

    Returns:
        (M,) str, one of :data:`CONFLICT_TYPES`.
    """
    if not 0.0 <= rear_end_max_deg <= crossing_min_deg <= 180.0:
        raise InputError(
            "conflict thresholds: need 0 ≤ rear_end_max_deg ≤ crossing_min_deg ≤ 180, got "
            f"{rear_end_max_deg} and {crossing_min_deg}"
        )
    diff = np.degrees(angle_difference(direction_i, direction_j))
    out = np.full(diff.shape, LANE_CHANGE, dtype="<U11")
    out[diff < rear_end_max_deg] = REAR_END
    out[diff > crossing_min_deg] = CROSSING
    return out
