"""Frames from the real clips in ../shared/data (via the ``shared_data`` fixture)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest


def read_frames(
    path: Path, indices: set[int] | None = None, count: int | None = None
) -> dict[int, np.ndarray]:
    """Frames ``indices`` (or the first ``count``) of a video file, by index."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        pytest.fail(f"cannot open {path}")
    last = max(indices) if indices else (count or 0) - 1
    out: dict[int, np.ndarray] = {}
    i = 0
    while i <= last:
        ok, frame = cap.read()
        if not ok:
            break
        if indices is None or i in indices:
            out[i] = frame
        i += 1
    cap.release()
    return out


@pytest.fixture(scope="session")
def fastestdet_path(shared_data: Path) -> Path:
    path = shared_data / "models" / "FastestDet.onnx"
    if not path.is_file():
        pytest.skip(f"FastestDet model not found at {path}")
    return path


@pytest.fixture(scope="session")
def clip_frames(shared_data: Path) -> dict[str, dict[int, np.ndarray]]:
    """The first 400 frames of video02.avi and video03.avi."""
    return {
        name: read_frames(shared_data / "clips" / name, count=400)
        for name in ("video02.avi", "video03.avi")
    }
