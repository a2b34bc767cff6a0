"""The 12-keypoint contract (DESIGN.md): names, order, flip pairs, planes and skeleton.

The names come from :mod:`calibration.templates` (the single source of the contract order);
this module adds what the image model needs on top of them: which indices swap under a
horizontal image flip, the three planes of the source report and the drawing skeleton.
"""

from __future__ import annotations

from calibration.templates import KEYPOINT_NAMES as _NAMES
from calibration.templates import VEHICLE_CLASSES as _CLASSES
from keypoints.errors import LabelError

#: The 12 keypoint names in contract order (index i of every (12, ...) array).
KEYPOINT_NAMES: tuple[str, ...] = tuple(_NAMES)
#: Vehicle classes the class head predicts, in class-id order.
VEHICLE_CLASSES: tuple[str, ...] = tuple(_CLASSES)
NUM_KEYPOINTS: int = len(KEYPOINT_NAMES)
NUM_CLASSES: int = len(VEHICLE_CLASSES)

#: Visibility codes used in labels (COCO convention).
VIS_OUTSIDE: int = 0  # outside the crop / truncated
VIS_OCCLUDED: int = 1  # inside the crop, hidden by the vehicle itself or another one
VIS_VISIBLE: int = 2

#: Left/right index pairs: a horizontal image flip mirrors the vehicle, so its left
#: keypoints become its right ones.
FLIP_PAIRS: tuple[tuple[int, int], ...] = ((0, 1), (2, 3), (4, 5), (6, 7), (8, 9), (10, 11))

#: The three planes of the source report (four keypoints each): wheels, lights, roof.
PLANES: dict[str, tuple[int, int, int, int]] = {
    "wheels": (0, 1, 2, 3),
    "lights": (4, 5, 6, 7),
    "roof": (8, 9, 10, 11),
}

#: Edges for drawing and for the graph network's prior adjacency: a rectangle in each
#: plane plus the vertical edges joining corresponding corners of adjacent planes.
SKELETON: tuple[tuple[int, int], ...] = (
    (0, 1), (2, 3), (0, 2), (1, 3),
    (4, 5), (6, 7), (4, 6), (5, 7),
    (8, 9), (10, 11), (8, 10), (9, 11),
    (0, 4), (1, 5), (2, 6), (3, 7),
    (4, 8), (5, 9), (6, 10), (7, 11),
)  # fmt: skip


def flip_permutation() -> tuple[int, ...]:
    """Index map ``perm`` with ``flipped[i] = original[perm[i]]`` under a horizontal flip."""
    perm = list(range(NUM_KEYPOINTS))
    for a, b in FLIP_PAIRS:
        perm[a], perm[b] = b, a
    return tuple(perm)


def class_id(name: str) -> int:
    """Index of vehicle class ``name``; the error lists every valid name."""
    try:
        return VEHICLE_CLASSES.index(name)
    except ValueError:
        raise LabelError(
            f"unknown vehicle class {name!r}; expected one of {', '.join(VEHICLE_CLASSES)}"
        ) from None
