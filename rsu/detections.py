"""The detector → tracker boundary: one validated dataclass of parallel numpy arrays.

Modelled on supervision's ``Detections``: every field is an array with one row per
detection, the whole object is indexable by a boolean mask, an index array or a slice
(``d[d.confidence > 0.5]``), and shapes are checked once in ``__post_init__`` with
expected-vs-actual messages. Class ids index the fixed project class list
:data:`CLASS_NAMES`, so every detector and every downstream stage agrees on them.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rsu.errors import InputError

#: Project road-user classes, in class-id order. The first six are the vehicle template
#: classes of ``calibration.templates``; "vehicle" is for detectors (motion) that cannot
#: tell vehicle kinds apart.
CLASS_NAMES: tuple[str, ...] = (
    "car",
    "suv",
    "van",
    "pickup",
    "bus",
    "truck",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "vehicle",
)
CLASS_IDS: dict[str, int] = {name: i for i, name in enumerate(CLASS_NAMES)}
#: Sentinel ``tracker_id`` of a detection that no track claimed.
NO_TRACK = -1


def class_id(name: str) -> int:
    """Project class id of ``name``; :class:`InputError` listing every valid name otherwise."""
    try:
        return CLASS_IDS[name]
    except KeyError:
        raise InputError(
            f"unknown class {name!r}; valid classes: {', '.join(CLASS_NAMES)}"
        ) from None


class Detection(NamedTuple):
    """One row of :class:`Detections` (a read-only view for per-object code)."""

    xyxy: NDArray[np.float32]  # (4,) px
    confidence: float
    class_id: int
    class_name: str
    tracker_id: int | None


@dataclass(frozen=True, eq=False)
class Detections:
    """Boxes found in one frame.

    Attributes:
        xyxy: (N, 4) float32, ``x1, y1, x2, y2`` in pixels of the frame, ``x2 >= x1``,
            ``y2 >= y1``.
        confidence: (N,) float32 in [0, 1].
        class_id: (N,) int64, indices into :data:`CLASS_NAMES`.
        tracker_id: optional (N,) int64 track ids (``NO_TRACK`` = -1 for unclaimed rows).

    Arrays are converted (copied when their dtype differs) and made read-only, so a
    ``Detections`` never changes after construction and stages can share it safely.
    """

    xyxy: NDArray[np.float32]
    confidence: NDArray[np.float32]
    class_id: NDArray[np.int64]
    tracker_id: NDArray[np.int64] | None = None

    def __post_init__(self) -> None:
        xyxy = _as_array(self.xyxy, np.float32, "xyxy")
        if xyxy.size == 0:
            xyxy = xyxy.reshape(0, 4)
        if xyxy.ndim != 2 or xyxy.shape[1] != 4:
            raise InputError(f"Detections.xyxy must have shape (N, 4), got {xyxy.shape}")
        n = xyxy.shape[0]
        conf = _as_array(self.confidence, np.float32, "confidence").reshape(-1)
        cls = _as_array(self.class_id, np.int64, "class_id").reshape(-1)
        for name, arr in (("confidence", conf), ("class_id", cls)):
            if arr.shape != (n,):
                raise InputError(
                    f"Detections.{name} must have shape ({n},) to match xyxy, got {arr.shape}"
                )
        if not np.all(np.isfinite(xyxy)):
            raise InputError("Detections.xyxy contains NaN or infinite coordinates")
        if np.any(xyxy[:, 2] < xyxy[:, 0]) or np.any(xyxy[:, 3] < xyxy[:, 1]):
            bad = int(np.flatnonzero((xyxy[:, 2] < xyxy[:, 0]) | (xyxy[:, 3] < xyxy[:, 1]))[0])
            raise InputError(
                f"Detections.xyxy row {bad} has x2 < x1 or y2 < y1: {xyxy[bad].tolist()}"
            )
        if np.any(~np.isfinite(conf)) or np.any((conf < 0) | (conf > 1)):
            raise InputError("Detections.confidence must lie in [0, 1]")
        if np.any((cls < 0) | (cls >= len(CLASS_NAMES))):
            raise InputError(
                f"Detections.class_id must lie in [0, {len(CLASS_NAMES) - 1}] "
                f"(classes: {', '.join(CLASS_NAMES)}), got {sorted(set(cls.tolist()))}"
            )
        tid = None
        if self.tracker_id is not None:
            tid = _as_array(self.tracker_id, np.int64, "tracker_id").reshape(-1)
            if tid.shape != (n,):
                raise InputError(
                    f"Detections.tracker_id must have shape ({n},) to match xyxy, got {tid.shape}"
                )
        for name, arr in (
            ("xyxy", xyxy),
            ("confidence", conf),
            ("class_id", cls),
            ("tracker_id", tid),
        ):
            if arr is not None:
                arr.flags.writeable = False
            object.__setattr__(self, name, arr)

    # construction -------------------------------------------------------------------
    @classmethod
    def empty(cls) -> Detections:
        """No detections (N = 0)."""
        return cls(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int64))

    @classmethod
    def from_names(
        cls,
        xyxy: ArrayLike,
        confidence: ArrayLike,
        class_names: Sequence[str],
        tracker_id: ArrayLike | None = None,
    ) -> Detections:
        """Build from class names instead of ids (unknown names raise :class:`InputError`)."""
        ids = np.array([class_id(n) for n in class_names], np.int64)
        return cls(
            np.asarray(xyxy, np.float32).reshape(-1, 4),
            np.asarray(confidence),
            ids,
            None if tracker_id is None else np.asarray(tracker_id),
        )

    @staticmethod
    def concatenate(parts: Sequence[Detections]) -> Detections:
        """Rows of all ``parts`` in order; tracker ids kept only if every part has them."""
        if not parts:
            return Detections.empty()
        has_tid = all(p.tracker_id is not None for p in parts)
        return Detections(
            np.concatenate([p.xyxy for p in parts]),
            np.concatenate([p.confidence for p in parts]),
            np.concatenate([p.class_id for p in parts]),
            np.concatenate([p.tracker_id for p in parts]) if has_tid else None,  # type: ignore[misc]
        )

    def with_tracker_id(self, tracker_id: ArrayLike) -> Detections:
        """A copy carrying ``tracker_id`` (N,)."""
        return Detections(self.xyxy, self.confidence, self.class_id, np.asarray(tracker_id))

    # access ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.xyxy.shape[0])

    def __getitem__(self, index: int | slice | ArrayLike) -> Detections:
        """Rows selected by a boolean mask (N,), an index array, a slice or one int."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        elif not isinstance(index, slice):
            index = np.asarray(index)
            if index.size == 0 and index.dtype != bool:
                index = index.astype(np.intp)
            if index.dtype == bool and index.shape != (len(self),):
                raise InputError(f"boolean mask must have shape ({len(self)},), got {index.shape}")
        return Detections(
            self.xyxy[index],
            self.confidence[index],
            self.class_id[index],
            None if self.tracker_id is None else self.tracker_id[index],
        )

    def __iter__(self) -> Iterator[Detection]:
        """One :class:`Detection` per row (the per-object, ``Tracks``-friendly view)."""
        names = self.class_name
        for i in range(len(self)):
            yield Detection(
                self.xyxy[i],
                float(self.confidence[i]),
                int(self.class_id[i]),
                str(names[i]),
                None if self.tracker_id is None else int(self.tracker_id[i]),
            )

    @property
    def class_name(self) -> NDArray[np.str_]:
        """(N,) class names from :data:`CLASS_NAMES`."""
        return np.asarray(CLASS_NAMES)[self.class_id] if len(self) else np.zeros(0, "<U10")

    @property
    def area(self) -> NDArray[np.float32]:
        """(N,) box areas, px²."""
        return (self.xyxy[:, 2] - self.xyxy[:, 0]) * (self.xyxy[:, 3] - self.xyxy[:, 1])

    @property
    def center(self) -> NDArray[np.float32]:
        """(N, 2) box centres, px."""
        return np.stack(
            [(self.xyxy[:, 0] + self.xyxy[:, 2]) / 2, (self.xyxy[:, 1] + self.xyxy[:, 3]) / 2],
            axis=1,
        )

    @property
    def bottom_center(self) -> NDArray[np.float32]:
        """(N, 2) mid-points of the boxes' bottom edges, px (the ground-contact fallback)."""
        return np.stack([(self.xyxy[:, 0] + self.xyxy[:, 2]) / 2, self.xyxy[:, 3]], axis=1)

    def tracked(self) -> Detections:
        """Only the rows a track claimed (``tracker_id`` set and not ``NO_TRACK``)."""
        if self.tracker_id is None:
            return self[np.zeros(len(self), bool)]
        return self[self.tracker_id != NO_TRACK]

    def by_tracker_id(self) -> dict[int, Detection]:
        """Mapping track id → row, for the per-track stages (keypoints, localisation)."""
        return {d.tracker_id: d for d in self if d.tracker_id is not None and d.tracker_id >= 0}

    # geometry -------------------------------------------------------------------------
    def transformed(self, transform: ArrayLike) -> Detections:
        """Boxes mapped by the 2×3 affine ``transform`` (px → px), e.g. stabilisation.

        Each box becomes the axis-aligned bounding box of its four mapped corners; with the
        small rotations of pole sway this enlarges a box by well under a pixel.
        """
        a = np.asarray(transform, np.float64)
        if a.shape != (2, 3):
            raise InputError(f"transform must have shape (2, 3), got {a.shape}")
        if not len(self):
            return self
        x1, y1, x2, y2 = (self.xyxy[:, i].astype(np.float64) for i in range(4))
        corners = np.stack(
            [
                np.stack([x1, y1], 1),
                np.stack([x2, y1], 1),
                np.stack([x1, y2], 1),
                np.stack([x2, y2], 1),
            ],
            axis=1,
        )  # (N, 4, 2)
        mapped = corners @ a[:, :2].T + a[:, 2]
        xyxy = np.concatenate([mapped.min(axis=1), mapped.max(axis=1)], axis=1)
        return Detections(xyxy.astype(np.float32), self.confidence, self.class_id, self.tracker_id)

    def clipped(self, width: int, height: int) -> Detections:
        """Boxes clipped to the image ``[0, width] × [0, height]`` px."""
        xyxy = self.xyxy.copy()
        xyxy[:, [0, 2]] = np.clip(xyxy[:, [0, 2]], 0, width)
        xyxy[:, [1, 3]] = np.clip(xyxy[:, [1, 3]], 0, height)
        return Detections(xyxy, self.confidence, self.class_id, self.tracker_id)


def box_intersection(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Pairwise intersection areas of boxes ``a`` (N, 4) and ``b`` (M, 4), xyxy px →
    (N, M) px²."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    tl = np.maximum(a[:, None, :2], b[None, :, :2])
    br = np.minimum(a[:, None, 2:], b[None, :, 2:])
    return np.prod(np.clip(br - tl, 0, None), axis=2)


def box_iou(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Pairwise IoU of boxes ``a`` (N, 4) and ``b`` (M, 4), xyxy px → (N, M) in [0, 1]."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    inter = box_intersection(a, b)
    area_a = np.prod(a[:, 2:] - a[:, :2], axis=1)
    area_b = np.prod(b[:, 2:] - b[:, :2], axis=1)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)


def _as_array(value: ArrayLike, dtype: type, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise InputError(f"Detections.{name} is not array-like: {exc}") from None
    if arr.dtype != dtype:
        if dtype is np.int64 and arr.size and not np.issubdtype(arr.dtype, np.integer):
            if not np.all(np.equal(np.mod(arr, 1), 0)):
                raise InputError(f"Detections.{name} must hold integers, got {arr.dtype}")
        arr = arr.astype(dtype)
    else:
        arr = arr.copy() if arr.flags.writeable else arr
    return arr
