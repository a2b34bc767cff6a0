"""Fault: the camera drops out, stalls, returns garbage, changes resolution.

A scripted fake capture (the ``capture_factory`` of :class:`rsu.sources.LiveSource`) plays
each fault; the source must report it through events, reconnect with exponential backoff
and never raise. The same source under the whole :class:`rsu.service.EdgeService` must
publish ``status`` messages and keep its (fixed) calibration across the outage."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from rsu.messages import StatusMessage
from rsu.sources import LiveSource, SourceEvent


def good(w: int = 64, h: int = 48, k: int = 0) -> np.ndarray:
    img = np.full((h, w, 3), 40, np.uint8)
    x = (5 * k) % (w - 10)
    img[h // 3 : h // 3 + 8, x : x + 10] = 255  # a moving blob
    return img


class Capture:
    """Plays a script of read() results; ``opened`` False models a camera that is away."""

    def __init__(self, reads: list, opened: bool = True) -> None:
        self.reads = list(reads)
        self.opened = opened
        self.released = False

    def isOpened(self) -> bool:
        return self.opened

    def read(self):
        if not self.reads:
            return False, None  # the stream stopped
        item = self.reads.pop(0)
        if isinstance(item, BaseException):
            raise item
        return item

    def get(self, prop: int) -> float:
        return 25.0

    def release(self) -> None:
        self.released = True


def factory(captures: list[Capture]):
    it: Iterator[Capture] = iter(captures)

    def make(_target):
        try:
            return next(it)
        except StopIteration:
            return Capture([], opened=False)

    return make


def script() -> list[Capture]:
    frames = [(True, good(k=k)) for k in range(5)]
    garbage = [
        (True, np.zeros((0, 0, 3), np.uint8)),  # empty
        (True, np.zeros((48, 64), np.uint8)),  # grey, wrong rank
        (True, good(128, 96)),  # the camera changed resolution
        (True, None),  # "ok" with no image: a dead stream
    ]
    return [
        Capture(frames),  # 5 frames, then the read fails
        Capture([], opened=False),  # camera away: 3 failed opens
        Capture([], opened=False),
        Capture([], opened=False),
        Capture([(True, good(k=9)), *garbage]),  # back, then garbage
        Capture([(True, good(k=k)) for k in range(10, 16)]),
    ]


def test_drop_garbage_and_resolution_change_are_reported_and_survived() -> None:
    events: list[SourceEvent] = []
    sleeps: list[float] = []
    src = LiveSource(
        "rtsp://user:secret@cam/stream",
        backoff_initial_s=0.5,
        backoff_max_s=1.5,
        on_event=events.append,
        capture_factory=factory(script()),
        sleep=sleeps.append,
    )
    got = []
    for frame in src:
        got.append(frame)
        if len(got) == 12:
            src.close()
    kinds = [e.kind for e in events]
    assert len(got) == 12  # 5 + 1 + 6 good frames, nothing garbage passed on
    assert all(f.image.shape == (48, 64, 3) for f in got)
    assert [f.index for f in got] == list(range(12))
    assert kinds.count("camera_down") == 2 and kinds.count("camera_up") == 3
    assert kinds.index("camera_down") < kinds.index("camera_up", 1)
    assert "bad_frame" in kinds
    assert any("resolution changed" in e.detail for e in events)
    assert src.stats.bad_frames == 3
    # exponential backoff while the camera was away, capped at backoff_max_s
    assert sleeps[:3] == [0.5, 1.0, 1.5]
    assert src.stats.reconnects >= 3
    assert all("secret" not in e.detail for e in events) and "secret" not in src.name


def test_a_capture_that_raises_is_a_fault_not_a_crash() -> None:
    events: list[SourceEvent] = []
    caps = [
        Capture([(True, good()), RuntimeError("driver crashed")]),
        Capture([(True, good(k=k)) for k in range(3)]),
    ]
    src = LiveSource(
        "rtsp://cam", on_event=events.append, capture_factory=factory(caps), sleep=lambda s: None
    )
    got = []
    for frame in src:
        got.append(frame)
        if len(got) == 4:
            src.close()
    assert len(got) == 4
    assert [e.kind for e in events].count("camera_down") == 1


def test_the_edge_service_publishes_status_and_keeps_its_calibration(tmp_path) -> None:
    from rsu.config import validate_config
    from rsu.service import EdgeService

    cfg = validate_config(
        {
            "rsu_id": "rsu-cam",
            "source": {"uri": "rtsp://cam"},
            "keypoints": {"enabled": False},
            "zenoh": {"enabled": False},
            "calibration": {
                "mode": "fixed",
                "fixed": {"f_px": 300.0, "height_m": 6.0, "tilt_deg": 20.0},
            },
            "storage": {"path": str(tmp_path / "edge.db")},
        }
    )
    got: list = []

    class Sink:
        def publish(self, message) -> None:
            got.append(message)

        def close(self) -> None:
            pass

    src = LiveSource(
        "rtsp://cam",
        backoff_initial_s=0.01,
        backoff_max_s=0.02,
        capture_factory=factory(script()),
        sleep=lambda s: None,
    )
    with EdgeService(cfg, source=src, extra_publishers=[Sink()]) as svc:
        frames = svc.run(max_frames=12)
        version = svc.pipeline.camera.version
        calibrated = svc.pipeline.camera.calibrated
        svc.queue.flush(5.0)
    assert frames == 12
    assert calibrated and version >= 1
    status = [m for m in got if isinstance(m, StatusMessage)]
    text = " ".join(m.model_dump_json() for m in status)
    assert "camera_down" in text and "camera_up" in text
    assert {e.kind for e in svc.events} >= {"camera_down", "camera_up", "bad_frame"}
