"""Square crops around vehicle boxes (numpy + OpenCV; shared by training and inference).

One crop convention for training, evaluation and run time, so the network always sees a
vehicle framed the same way whatever framed it upstream: a square of side
``(1 + 2 * margin) * max(w, h)`` centred on the box, resampled to ``size`` x ``size``.
Pixel coordinates have pixel centres on integers (OpenCV convention) everywhere.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

from keypoints.errors import LabelError

#: Context around the box on every side, as a fraction of the box's longer side.
DEFAULT_MARGIN: float = 0.1


def crop_transform(box: npt.ArrayLike, size: int, margin: float = DEFAULT_MARGIN) -> np.ndarray:
    """Affine (2, 3) matrix mapping image px to crop px for ``box`` = (x1, y1, x2, y2) px.

    The box's centre maps to the crop centre; scale = size / ((1 + 2 margin) max(w, h)).
    """
    b = np.asarray(box, dtype=np.float64).reshape(-1)
    if b.shape != (4,) or not np.all(np.isfinite(b)):
        raise LabelError(f"box must be 4 finite numbers x1 y1 x2 y2, got {b.tolist()}")
    w, h = b[2] - b[0], b[3] - b[1]
    if w <= 0 or h <= 0:
        raise LabelError(f"box {b.tolist()} has non-positive width or height")
    side = (1.0 + 2.0 * margin) * max(w, h)
    s = size / side
    # boxes and keypoints share one continuous frame (pixel centres on integers), the
    # frame cv2.warpAffine works in, so the box centre maps to the crop's centre pixel
    cx, cy = (b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0
    tx = (size - 1) / 2.0 - s * cx
    ty = (size - 1) / 2.0 - s * cy
    return np.array([[s, 0.0, tx], [0.0, s, ty]])


def crop_image(
    image: np.ndarray,
    box: npt.ArrayLike,
    size: int,
    margin: float = DEFAULT_MARGIN,
    matrix: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Crop ``image`` (H, W, 3) uint8 around ``box``; returns (crop (size, size, 3), A (2, 3)).

    ``matrix`` overrides the box-derived transform (augmentation passes a jittered one).
    Areas outside the image repeat its border pixels, as a detector box at the frame edge
    would see.
    """
    if image.ndim != 3 or image.shape[2] != 3:
        raise LabelError(f"image must be (H, W, 3) BGR, got shape {image.shape}")
    a = crop_transform(box, size, margin) if matrix is None else matrix
    crop = cv2.warpAffine(
        image, a, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return crop, a


def apply_affine(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """(N, 2) px -> (N, 2) px under the (2, 3) affine ``matrix``."""
    p = np.asarray(points, dtype=np.float64)
    return p @ matrix[:, :2].T + matrix[:, 2]


def invert_affine(matrix: np.ndarray) -> np.ndarray:
    return cv2.invertAffineTransform(np.asarray(matrix, dtype=np.float64))
