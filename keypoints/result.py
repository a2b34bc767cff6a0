"""The keypoint stage's output: one validated dataclass of parallel numpy arrays.

Modelled on supervision's ``Detections`` (and the project's ``rsu.detections``): one row
per vehicle, indexable by a boolean mask, an index array, a slice or an int, shapes
checked once in ``__post_init__`` with expected-vs-actual messages, arrays read-only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from keypoints.errors import LabelError
from keypoints.schema import NUM_KEYPOINTS, VEHICLE_CLASSES


@dataclass(frozen=True, eq=False)
class Keypoints:
    """The 12 keypoints of N vehicles in one frame.

    Attributes:
        xy: (N, 12, 2) float32 full-image pixels (pixel centres on integers), contract
            order (``keypoints.schema.KEYPOINT_NAMES``); occluded keypoints are the graph
            network's estimate.
        score: (N, 12) float32 in [0, 1], probability that the keypoint is visible
            (0 = not visible, as ``rsu calibrate vehicles`` reads it).
        visible: (N, 12) bool, the visibility decision (visible class most likely).
        class_id: (N,) int64 indices into ``VEHICLE_CLASSES`` (the same ids as the first
            six entries of ``rsu.detections.CLASS_NAMES``).
        class_score: (N,) float32 in [0, 1], probability of that class.
        box: (N, 4) float32 x1, y1, x2, y2 px, the boxes the crops were cut around.
    """

    xy: NDArray[np.float32]
    score: NDArray[np.float32]
    visible: NDArray[np.bool_]
    class_id: NDArray[np.int64]
    class_score: NDArray[np.float32]
    box: NDArray[np.float32]

    def __post_init__(self) -> None:
        xy = np.array(self.xy, dtype=np.float32)
        if xy.size == 0:
            xy = xy.reshape(0, NUM_KEYPOINTS, 2)
        if xy.ndim != 3 or xy.shape[1:] != (NUM_KEYPOINTS, 2):
            raise LabelError(
                f"Keypoints.xy must have shape (N, {NUM_KEYPOINTS}, 2), got {xy.shape}"
            )
        n = xy.shape[0]
        fields = {
            "score": (np.float32, (n, NUM_KEYPOINTS)),
            "visible": (np.bool_, (n, NUM_KEYPOINTS)),
            "class_id": (np.int64, (n,)),
            "class_score": (np.float32, (n,)),
            "box": (np.float32, (n, 4)),
        }
        arrays: dict[str, np.ndarray] = {"xy": xy}
        for name, (dtype, shape) in fields.items():
            arr = np.array(getattr(self, name), dtype=dtype)
            if arr.size == 0 and n == 0:
                arr = arr.reshape(shape)
            if arr.shape != shape:
                raise LabelError(
                    f"Keypoints.{name} must have shape {shape} to match xy, got {arr.shape}"
                )
            arrays[name] = arr
        for name in ("score", "class_score"):
            a = arrays[name]
            if np.any(~np.isfinite(a)) or np.any((a < 0) | (a > 1)):
                raise LabelError(f"Keypoints.{name} must lie in [0, 1]")
        cid = arrays["class_id"]
        if np.any((cid < 0) | (cid >= len(VEHICLE_CLASSES))):
            raise LabelError(
                f"Keypoints.class_id must lie in [0, {len(VEHICLE_CLASSES) - 1}] "
                f"(classes: {', '.join(VEHICLE_CLASSES)}), got {sorted(set(cid.tolist()))}"
            )
        for name, arr in arrays.items():
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)

    @classmethod
    def empty(cls) -> Keypoints:
        z = np.zeros
        return cls(
            z((0, NUM_KEYPOINTS, 2)),
            z((0, NUM_KEYPOINTS)),
            z((0, NUM_KEYPOINTS), bool),
            z(0, np.int64),
            z(0),
            z((0, 4)),
        )

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    def __getitem__(self, index: int | slice | ArrayLike) -> Keypoints:
        """Rows selected by a boolean mask (N,), an index array, a slice or one int."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        elif not isinstance(index, slice):
            index = np.asarray(index)
            if index.size == 0 and index.dtype != bool:
                index = index.astype(np.intp)
            if index.dtype == bool and index.shape != (len(self),):
                raise LabelError(f"boolean mask must have shape ({len(self)},), got {index.shape}")
        return Keypoints(
            self.xy[index],
            self.score[index],
            self.visible[index],
            self.class_id[index],
            self.class_score[index],
            self.box[index],
        )

    @property
    def class_name(self) -> NDArray[np.str_]:
        """(N,) class names from ``VEHICLE_CLASSES``."""
        return np.asarray(VEHICLE_CLASSES)[self.class_id] if len(self) else np.zeros(0, "<U6")

    def to_json(self) -> list[dict]:
        """The CLI contract: ``[{"box", "class", "keypoints": [[u, v, score] x12]}]``."""
        return [
            {
                "box": [float(v) for v in self.box[i]],
                "class": str(self.class_name[i]),
                "class_score": float(self.class_score[i]),
                "keypoints": [
                    [float(u), float(v), float(s)]
                    for (u, v), s in zip(self.xy[i], self.score[i], strict=True)
                ],
            }
            for i in range(len(self))
        ]
