"""Sources: file timestamps, reconnect with backoff, bad frames dropped and counted."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rsu.errors import SourceError
from rsu.sources import FileSource, LiveSource, open_source


class FakeCapture:
    """A camera script: each entry is a frame, None (read fails) or 'closed' (open fails)."""

    def __init__(self, script):
        self.script = script

    def isOpened(self):
        return bool(self.script) and not (isinstance(self.script[0], str))

    def read(self):
        if not self.script:
            return False, None
        item = self.script.pop(0)
        return (item is not None), item

    def get(self, prop):
        return 25.0

    def release(self):
        if self.script and isinstance(self.script[0], str):
            self.script.pop(0)


def img(w=32, h=24, value=0):
    return np.full((h, w, 3), value, np.uint8)


def test_live_source_reconnects_with_backoff_and_reports() -> None:
    # open fails twice, then 3 frames, a read failure, then 2 frames (one of another size).
    script = ["closed", "closed", img(), img(), img(), None, img(), img(64, 48)]
    events, sleeps = [], []
    fake = FakeCapture(script)
    src = LiveSource("rtsp://user:secret@10.0.0.1/stream", on_event=events.append,
                     capture_factory=lambda t: fake, sleep=sleeps.append,
                     backoff_initial_s=0.5, backoff_max_s=1.5)
    frames = []
    for f in src:
        frames.append(f)
        if len(frames) == 4:
            src.close()
    kinds = [e.kind for e in events]
    assert kinds[:2] == ["camera_down", "camera_up"]
    assert "camera_down" in kinds[2:]
    assert sleeps[:2] == [0.5, 1.0]  # exponential backoff
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert src.stats.reconnects >= 2
    assert "secret" not in src.name


def test_resolution_change_is_dropped_and_counted() -> None:
    fake = FakeCapture([img(), img(64, 48), img(), None])
    src = LiveSource(0, capture_factory=lambda t: fake, sleep=lambda s: src.close())
    frames = list(src)
    assert len(frames) == 2 and src.stats.bad_frames == 1


def test_backoff_capped() -> None:
    sleeps = []
    fake = FakeCapture(["closed"] * 6)

    def sleep(s):
        sleeps.append(s)
        if len(sleeps) == 5:
            src.close()

    src = LiveSource(1, capture_factory=lambda t: fake, sleep=sleep,
                     backoff_initial_s=1.0, backoff_max_s=4.0)
    assert list(src) == []
    assert sleeps == [1.0, 2.0, 4.0, 4.0, 4.0]


def _clip(tmp_path, n: int):
    """A 20 fps MJPG clip of ``n`` 32×24 frames of rising grey."""
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (32, 24))
    for i in range(n):
        w.write(img(value=i * 20))
    w.release()
    return path


def test_file_source_timestamps(tmp_path) -> None:
    path = _clip(tmp_path, 5)
    frames = list(FileSource(path, start_ts=1000.0))
    assert len(frames) == 5
    np.testing.assert_allclose([f.ts for f in frames], 1000.0 + np.arange(5) / 20.0)


def test_realtime_file_source_delivers_at_the_file_rate(tmp_path) -> None:
    import time

    path = _clip(tmp_path, 11)
    t0 = time.monotonic()
    arrivals = [time.monotonic() - t0 for _ in FileSource(path, realtime=True)]
    assert len(arrivals) == 11
    # frame k arrives at k / 20 s (to within scheduling jitter), never early
    late = np.array(arrivals) - np.arange(11) / 20.0
    assert late.min() >= -1e-3 and np.median(late) < 0.05, late
    t0 = time.monotonic()
    assert len(list(FileSource(path))) == 11
    assert time.monotonic() - t0 < 0.25  # unpaced: as fast as it decodes


def test_bad_uris_are_named(tmp_path) -> None:
    with pytest.raises(SourceError, match="not found"):
        open_source(str(tmp_path / "missing.mp4"))
    with pytest.raises(SourceError, match="usb"):
        open_source("usb:front")
    with pytest.raises(SourceError, match="empty"):
        open_source("")
    with pytest.raises(SourceError, match="backoff"):
        LiveSource(0, backoff_initial_s=2.0, backoff_max_s=1.0)
