"""Weight-free motion detector: background subtraction, morphology, blob boxes.

The default detector: it needs no model file, runs in a few milliseconds and finds
anything that moves. It cannot tell a car from a bus, so every blob is class
``"vehicle"``; its confidence is the blob's fill ratio (foreground pixels / box area),
which is high for solid vehicles and low for ragged noise.

The background model must see every frame in order; a new instance learns the scene for
``warmup_frames`` frames before it reports anything.
"""

from __future__ import annotations

import logging
from typing import Literal

import cv2
import numpy as np

from rsu.detect.base import check_frame
from rsu.detections import CLASS_IDS, Detections
from rsu.errors import ConfigError

log = logging.getLogger(__name__)


class MotionDetector:
    """Background subtraction (MOG2 or KNN) + opening/closing + connected components.

    Args:
        method: ``"mog2"`` or ``"knn"`` (OpenCV background subtractors).
        history: frames the background model remembers.
        var_threshold: MOG2 squared-Mahalanobis / KNN squared-distance foreground threshold.
        detect_shadows: mark shadows (then dropped) instead of calling them foreground.
        min_area_frac: smallest blob, as a fraction of the frame area.
        max_area_frac: larger blobs (a light change, a camera jump) are ignored.
        max_side: frames larger than this are processed at reduced size (boxes are
            returned in full-resolution pixels).
        warmup_frames: frames learnt before any detection is reported.
        close_frac: closing kernel size as a fraction of the working width; it joins a
            vehicle's windows and panels into one blob without merging neighbours.
        class_name: project class given to every blob.
    """

    name = "motion"

    def __init__(
        self,
        *,
        method: Literal["mog2", "knn"] = "mog2",
        history: int = 500,
        var_threshold: float | None = None,
        detect_shadows: bool = True,
        min_area_frac: float = 4e-4,
        max_area_frac: float = 0.3,
        max_side: int = 640,
        warmup_frames: int = 30,
        close_frac: float = 0.025,
        class_name: str = "vehicle",
    ) -> None:
        if method not in ("mog2", "knn"):
            raise ConfigError(f"motion method must be 'mog2' or 'knn', got {method!r}")
        if history < 1:
            raise ConfigError(f"history must be >= 1, got {history}")
        if not 0 < min_area_frac < max_area_frac <= 1:
            raise ConfigError(
                f"need 0 < min_area_frac < max_area_frac <= 1, got {min_area_frac}, {max_area_frac}"
            )
        if max_side < 64:
            raise ConfigError(f"max_side must be >= 64, got {max_side}")
        if warmup_frames < 0:
            raise ConfigError(f"warmup_frames must be >= 0, got {warmup_frames}")
        if class_name not in CLASS_IDS:
            raise ConfigError(f"unknown class_name {class_name!r}; valid: {', '.join(CLASS_IDS)}")
        self._class = CLASS_IDS[class_name]
        if method == "mog2":
            self._bg = cv2.createBackgroundSubtractorMOG2(
                history, 16.0 if var_threshold is None else var_threshold, detect_shadows
            )
        else:
            self._bg = cv2.createBackgroundSubtractorKNN(
                history, 400.0 if var_threshold is None else var_threshold, detect_shadows
            )
        self.min_area_frac = float(min_area_frac)
        self.max_area_frac = float(max_area_frac)
        self.max_side = int(max_side)
        self.warmup_frames = int(warmup_frames)
        if not 0 <= close_frac <= 0.2:
            raise ConfigError(f"close_frac must be in [0, 0.2], got {close_frac}")
        self.close_frac = float(close_frac)
        self.frames_seen = 0
        self._kernels: tuple[np.ndarray, np.ndarray] | None = None
        self._size: tuple[int, int] | None = None

    def foreground(self, frame: np.ndarray) -> np.ndarray:
        """Update the background model with ``frame``; cleaned (h, w) uint8 0/255 mask.

        The mask is at working resolution (``max_side``), shadows removed, speckle opened
        away and vehicle bodies closed into one blob.
        """
        check_frame(frame)
        h, w = frame.shape[:2]
        if self._size is None:
            self._size = (h, w)
        elif self._size != (h, w):
            raise ConfigError(
                f"frame size changed from {self._size} to {(h, w)}; create a new detector"
            )
        scale = min(1.0, self.max_side / max(h, w))
        small = (
            frame
            if scale == 1.0
            else cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        )
        raw = self._bg.apply(small)
        self.frames_seen += 1
        # 127 = shadow, 255 = foreground
        _, fg = cv2.threshold(raw, 200, 255, cv2.THRESH_BINARY)
        if self._kernels is None:
            # closing grows with resolution so the same vehicle gives the same blob
            k = max(3, round(small.shape[1] * self.close_frac) | 1)
            self._kernels = (
                cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)),
                cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)),
            )
        fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, self._kernels[0])
        return cv2.morphologyEx(fg, cv2.MORPH_CLOSE, self._kernels[1])

    def detect(self, frame: np.ndarray) -> Detections:
        """Boxes (full-resolution px) of the moving blobs in ``frame``."""
        fg = self.foreground(frame)
        if self.frames_seen <= self.warmup_frames:
            return Detections.empty()
        h, w = frame.shape[:2]
        sh, sw = fg.shape
        n, _, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
        stats = stats[1:]  # label 0 is the background
        area = stats[:, cv2.CC_STAT_AREA].astype(np.float64)
        keep = (area >= self.min_area_frac * sh * sw) & (area <= self.max_area_frac * sh * sw)
        if n > 1 and not keep.any() and area.max() > self.max_area_frac * sh * sw:
            log.debug(
                "motion: foreground blob over %.0f%% of the frame ignored", 100 * self.max_area_frac
            )
        st = stats[keep]
        if not len(st):
            return Detections.empty()
        x, y = st[:, cv2.CC_STAT_LEFT], st[:, cv2.CC_STAT_TOP]
        bw, bh = st[:, cv2.CC_STAT_WIDTH], st[:, cv2.CC_STAT_HEIGHT]
        xyxy = np.column_stack([x, y, x + bw, y + bh]).astype(np.float32)
        xyxy *= np.array([w / sw, h / sh, w / sw, h / sh], np.float32)
        fill = np.clip(area[keep] / (bw * bh), 0.0, 1.0)
        return Detections(xyxy, fill.astype(np.float32), np.full(len(st), self._class, np.int64))


def create(model: str | None, **options: object) -> MotionDetector:
    """Registry factory: ``motion`` takes no model."""
    if model is not None:
        raise ConfigError(f"the motion detector takes no model, got 'motion:{model}'")
    return MotionDetector(**options)  # type: ignore[arg-type]
