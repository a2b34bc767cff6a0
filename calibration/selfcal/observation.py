"""One vehicle seen once: the 12 keypoints of a detection, with its track and class.

This is the unit the self-calibrator consumes (DESIGN.md, ``rsu calibrate vehicles``: one
JSONL line ``{"t", "track_id", "class", "keypoints": [[u, v, score] ×12]}``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError
from calibration.templates import NUM_KEYPOINTS

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class VehicleObservation:
    """Keypoints of one vehicle in one frame.

    Attributes:
        t: frame time, s.
        track_id: identity of the vehicle across frames.
        cls: vehicle class (a template name, e.g. "car").
        keypoints: (12, 3) ``[u, v, score]`` in distorted image pixels, contract order;
            ``score`` in [0, 1], 0 = not visible (its u, v are ignored).
    """

    t: float
    track_id: int
    cls: str
    keypoints: FloatArray

    def __post_init__(self) -> None:
        kp = np.array(self.keypoints, dtype=np.float64)
        if kp.shape != (NUM_KEYPOINTS, 3):
            raise CalibrationError(
                f"keypoints: expected shape ({NUM_KEYPOINTS}, 3), got {kp.shape}"
            )
        score = kp[:, 2]
        if not np.all(np.isfinite(score)) or np.any(score < 0) or np.any(score > 1):
            raise CalibrationError("keypoints: scores must be finite and in [0, 1]")
        if not np.all(np.isfinite(kp[score > 0, :2])):
            raise CalibrationError("keypoints: visible keypoints must have finite u, v")
        if not np.isfinite(self.t):
            raise CalibrationError(f"t: must be finite, got {self.t}")
        if not isinstance(self.cls, str) or not self.cls:
            raise CalibrationError(f"class: expected a non-empty string, got {self.cls!r}")
        kp.setflags(write=False)
        object.__setattr__(self, "keypoints", kp)
        object.__setattr__(self, "t", float(self.t))
        object.__setattr__(self, "track_id", int(self.track_id))

    @property
    def visible(self) -> NDArray[np.bool_]:
        """(12,) True where the keypoint was seen (score > 0)."""
        return self.keypoints[:, 2] > 0

    @property
    def uv(self) -> FloatArray:
        """(12, 2) pixel positions (meaningless where not visible)."""
        return self.keypoints[:, :2]

    def to_json(self) -> dict[str, Any]:
        """The contract's JSONL line as a dict."""
        kp = self.keypoints.copy()
        kp[~self.visible, :2] = 0.0
        return {
            "t": self.t,
            "track_id": self.track_id,
            "class": self.cls,
            "keypoints": [[float(u), float(v), float(s)] for u, v, s in kp],
        }

    @classmethod
    def from_json(cls, doc: Any) -> VehicleObservation:
        """Parse one JSONL line's object; errors name the missing or malformed field."""
        if not isinstance(doc, dict):
            raise CalibrationError(f"expected a JSON object, got {type(doc).__name__}")
        for key in ("t", "track_id", "class", "keypoints"):
            if key not in doc:
                raise CalibrationError(f"missing field {key!r}")
        try:
            t = float(doc["t"])
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"t: not a number: {doc['t']!r}") from exc
        tid = doc["track_id"]
        if isinstance(tid, bool) or not isinstance(tid, int):
            raise CalibrationError(f"track_id: expected an integer, got {tid!r}")
        try:
            kp = np.asarray(doc["keypoints"], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"keypoints: not numeric: {exc}") from exc
        return cls(t=t, track_id=tid, cls=doc["class"], keypoints=kp)


def make_observation(
    t: float, track_id: int, cls: str, uv: ArrayLike, score: ArrayLike
) -> VehicleObservation:
    """Build an observation from (12, 2) pixels and (12,) scores."""
    uv = np.asarray(uv, dtype=np.float64).reshape(NUM_KEYPOINTS, 2)
    score = np.asarray(score, dtype=np.float64).reshape(NUM_KEYPOINTS)
    uv = np.where(score[:, None] > 0, uv, 0.0)
    return VehicleObservation(t, track_id, cls, np.column_stack([uv, score]))
