"""Video sources: files, RTSP/USB cameras with reconnect, and the built-in simulator.

Every source yields :class:`Frame` objects carrying a capture timestamp (UTC epoch seconds)
and reports camera state changes through an optional callback, so that the service can
publish a ``status`` message when the camera goes down and comes back.

URIs (DESIGN.md CLI contract): a video file path, ``rtsp://...`` (also ``http(s)://``
streams OpenCV understands), ``usb:N`` for a local camera, ``sim:<scenario>``.

A file source runs as fast as it can and ends at the end of the file. A live source never
ends by itself: when a read fails it closes the capture, reports ``camera_down`` and
reopens with exponential backoff (``backoff_initial_s`` doubling up to
``backoff_max_s``); frames whose size differs from the first frame's, or that are empty,
are dropped and counted (``bad_frames``) rather than passed on.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from rsu.errors import SourceError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Frame:
    """One captured image.

    Attributes:
        image: (H, W, 3) uint8 BGR.
        ts: capture time, UTC epoch seconds.
        index: frame number from the start of the source (0-based, counts delivered frames).
        truth: optional ground truth attached by the simulator source.
    """

    image: np.ndarray
    ts: float
    index: int
    truth: Any = None


@dataclass(frozen=True)
class SourceEvent:
    """A change of camera state: kind is 'camera_down', 'camera_up' or 'bad_frame'."""

    kind: str
    ts: float
    detail: str = ""


EventCallback = Callable[[SourceEvent], None]


class Capture(Protocol):
    """The part of ``cv2.VideoCapture`` the sources use (so tests can inject fakes)."""

    def isOpened(self) -> bool: ...
    def read(self) -> tuple[bool, np.ndarray | None]: ...
    def get(self, prop: int) -> float: ...
    def release(self) -> None: ...


def _open_cv_capture(target: str | int) -> Capture:
    import cv2

    return cv2.VideoCapture(target)


@dataclass
class SourceStats:
    """Counters of a source, exported as metrics."""

    frames: int = 0
    bad_frames: int = 0
    reconnects: int = 0
    #: frames captured but replaced by a newer one before the pipeline took them
    #: (``latest_only``): the explicit, counted way to stay real-time under load.
    stale_dropped: int = 0
    down_since: float | None = None


class VideoSource:
    """Base of all sources: iterate to get frames; ``close()`` to stop."""

    name: str = "source"

    def __init__(self, on_event: EventCallback | None = None) -> None:
        self.stats = SourceStats()
        self._on_event = on_event
        self._stop = threading.Event()

    def _emit(self, kind: str, detail: str = "") -> None:
        ev = SourceEvent(kind, time.time(), detail)
        log.log(logging.WARNING if kind != "camera_up" else logging.INFO,
                "%s: %s %s", self.name, kind, detail)
        if self._on_event is not None:
            self._on_event(ev)

    def close(self) -> None:
        self._stop.set()

    def __iter__(self) -> Iterator[Frame]:
        raise NotImplementedError

    def __enter__(self) -> VideoSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FileSource(VideoSource):
    """A video file, read as fast as possible; timestamps from the file's frame rate.

    ``start_ts`` is the capture time of the first frame (default: now), so that a recorded
    clip replays with consistent, evenly spaced timestamps. ``realtime`` paces the frames
    at the file's frame rate, as a live camera delivers them (replays, latency figures).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        start_ts: float | None = None,
        on_event: EventCallback | None = None,
        capture_factory: Callable[[str], Capture] = _open_cv_capture,
        realtime: bool = False,
    ) -> None:
        super().__init__(on_event)
        self.realtime = realtime
        self.path = Path(path)
        self.name = f"file:{self.path.name}"
        if not self.path.is_file():
            raise SourceError(f"video file not found: {self.path}")
        self._cap = capture_factory(str(self.path))
        if not self._cap.isOpened():
            raise SourceError(f"cannot open video file {self.path} (unsupported codec?)")
        import cv2

        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if 1.0 <= fps <= 1000.0 else 25.0
        self.start_ts = time.time() if start_ts is None else float(start_ts)

    def __iter__(self) -> Iterator[Frame]:
        shape: tuple[int, ...] | None = None
        index = 0
        t0 = time.monotonic()
        try:
            while not self._stop.is_set():
                if self.realtime and self._stop.wait(
                        max(0.0, t0 + index / self.fps - time.monotonic())):
                    return
                ok, img = self._cap.read()
                if not ok or img is None:
                    return
                if img.ndim != 3 or (shape is not None and img.shape != shape):
                    self.stats.bad_frames += 1
                    self._emit("bad_frame", f"unexpected frame shape {img.shape}")
                    continue
                shape = img.shape
                self.stats.frames += 1
                yield Frame(img, self.start_ts + index / self.fps, index)
                index += 1
        finally:
            self._cap.release()


class LiveSource(VideoSource):
    """An RTSP stream or USB camera with reconnect and exponential backoff."""

    def __init__(
        self,
        target: str | int,
        *,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 30.0,
        on_event: EventCallback | None = None,
        capture_factory: Callable[[str | int], Capture] = _open_cv_capture,
        sleep: Callable[[float], None] | None = None,
        latest_only: bool = False,
    ) -> None:
        super().__init__(on_event)
        self.latest_only = latest_only
        if backoff_initial_s <= 0 or backoff_max_s < backoff_initial_s:
            raise SourceError(
                f"backoff: need 0 < initial ({backoff_initial_s}) <= max ({backoff_max_s})"
            )
        self.target = target
        self.name = f"usb:{target}" if isinstance(target, int) else _redact(str(target))
        self._factory = capture_factory
        self._initial = backoff_initial_s
        self._max = backoff_max_s
        self._sleep = sleep or (lambda s: self._stop.wait(s))

    def _connect(self) -> Capture | None:
        try:
            cap = self._factory(self.target)
            if cap.isOpened():
                return cap
            cap.release()
        except Exception as exc:  # cv2.error or a driver fault: the camera is down
            log.warning("%s: cannot open: %s", self.name, exc)
        return None

    def __iter__(self) -> Iterator[Frame]:
        if self.latest_only:
            yield from self._latest()
            return
        yield from self._frames()

    def _latest(self) -> Iterator[Frame]:
        """Capture on a thread at the camera's pace; hand out only the newest frame.

        A frame replaced before it was taken is counted in ``stats.stale_dropped`` so the
        consumer (the pipeline) never falls behind the camera and never hides it."""
        cond = threading.Condition()
        slot: list[Frame] = []
        done = threading.Event()

        def grab() -> None:
            try:
                for frame in self._frames():
                    with cond:
                        if slot:
                            slot.clear()
                            self.stats.stale_dropped += 1
                        slot.append(frame)
                        cond.notify()
            finally:
                done.set()
                with cond:
                    cond.notify()

        t = threading.Thread(target=grab, name=f"grab-{self.name}", daemon=True)
        t.start()
        index = 0
        try:
            while True:
                with cond:
                    while not slot and not done.is_set():
                        cond.wait(0.5)
                    if not slot:
                        return
                    frame = slot.pop()
                yield Frame(frame.image, frame.ts, index, frame.truth)
                index += 1
        finally:
            self._stop.set()
            t.join(5.0)

    def _frames(self) -> Iterator[Frame]:
        delay = self._initial
        cap: Capture | None = None
        shape: tuple[int, ...] | None = None
        index = 0
        up = False
        try:
            while not self._stop.is_set():
                if cap is None:
                    cap = self._connect()
                    if cap is None:
                        if up or self.stats.down_since is None:
                            self.stats.down_since = time.time()
                            self._emit("camera_down", "cannot open")
                            up = False
                        self._sleep(delay)
                        delay = min(delay * 2, self._max)
                        self.stats.reconnects += 1
                        continue
                try:
                    ok, img = cap.read()
                except Exception as exc:  # cv2.error / driver fault: treat as a lost stream
                    log.warning("%s: read raised %s", self.name, exc)
                    ok, img = False, None
                if not ok or img is None:
                    with contextlib.suppress(Exception):  # a broken capture may fail again
                        cap.release()
                    cap = None
                    if up:
                        self.stats.down_since = time.time()
                        self._emit("camera_down", "read failed")
                        up = False
                    continue
                if img.ndim != 3 or img.size == 0:
                    self.stats.bad_frames += 1
                    continue
                if shape is not None and img.shape != shape:
                    # A camera that changed resolution: keep the geometry we calibrated.
                    self.stats.bad_frames += 1
                    self._emit("bad_frame", f"resolution changed {shape} -> {img.shape}")
                    continue
                shape = img.shape
                if not up:
                    up = True
                    self.stats.down_since = None
                    delay = self._initial
                    self._emit("camera_up")
                self.stats.frames += 1
                yield Frame(img, time.time(), index)
                index += 1
        finally:
            if cap is not None:
                cap.release()


def _redact(uri: str) -> str:
    """Hide credentials in ``rtsp://user:pass@host`` for logs and status messages."""
    if "@" in uri and "://" in uri:
        scheme, rest = uri.split("://", 1)
        return f"{scheme}://***@{rest.split('@', 1)[1]}"
    return uri


def open_source(
    uri: str,
    *,
    on_event: EventCallback | None = None,
    start_ts: float | None = None,
    sim_seed: int = 0,
    sim_duration_s: float | None = None,
    live_options: dict[str, Any] | None = None,
) -> VideoSource:
    """Open a source from its URI (see the module docstring); errors name the URI.

    ``live_options`` go to :class:`LiveSource` for cameras (backoff_initial_s,
    backoff_max_s, latest_only).
    """
    live = dict(live_options or {})
    if not uri:
        raise SourceError("source URI is empty")
    if uri.startswith("sim:"):
        from rsu.sim_source import SimSource  # the simulator is only imported when used

        return SimSource(uri[4:], seed=sim_seed, duration_s=sim_duration_s,
                         start_ts=start_ts, on_event=on_event)
    if uri.startswith("usb:"):
        try:
            index = int(uri[4:])
        except ValueError as exc:
            raise SourceError(f"bad USB camera URI {uri!r}: expected usb:<index>") from exc
        return LiveSource(index, on_event=on_event, **live)
    if "://" in uri:
        return LiveSource(uri, on_event=on_event, **live)
    return FileSource(uri, start_ts=start_ts, on_event=on_event)
