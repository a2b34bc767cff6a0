"""The edge service: a source, the pipeline, publishing, storage and back-haul wired up.

:class:`EdgeService` is what ``rsu run`` and ``rsu demo`` drive. It owns every resource
(use it as a context manager); :meth:`run` processes frames until the source ends (a file,
a finite simulation), ``max_frames`` is reached or :meth:`stop` is called.
"""

from __future__ import annotations

import functools
import itertools
import json
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from calibration.camera import Camera
from rsu.backhaul import HttpBackhaul
from rsu.config import RsuConfig
from rsu.errors import ConfigError, SourceError
from rsu.messages import CalibrationMessage, Message
from rsu.metrics import MetricsRegistry, MetricsServer
from rsu.pipeline import DetectedFrame, EdgePipeline, FrameResult
from rsu.sources import Frame, SourceEvent, VideoSource, open_source
from rsu.store import EdgeStore
from rsu.transports import (
    Publisher,
    PublishQueue,
    Signer,
    UdpPublisher,
    ZenohPublisher,
    zenoh_config,
)

log = logging.getLogger(__name__)

STATUS_EVERY_S = 5.0
#: frames whose latency the service keeps (for its p99; bounded for a months-long run)
LATENCY_SAMPLES = 10_000
_CAL_KEY = "calibration"


class DetectAhead:
    """Runs ``detect`` (preprocessing + detection) on the frames of ``frames`` in a worker
    thread, at most ``depth`` frames ahead of the consumer, which iterates the results in
    order. onnxruntime releases the GIL while it infers, so the detector's time overlaps
    the consumer's tracking, localisation and publishing.

    An exception in the worker (a source or detector failure) is raised to the consumer
    at the position it happened; :meth:`close` stops the worker and returns promptly
    unless it is inside the source (a camera reconnecting: closing the source ends that).
    ``limit`` frames at most are taken from the source, so a consumer that wants N frames
    never leaves the worker waiting on an (N+1)-th, as the in-line loop would not.
    """

    _END = object()

    def __init__(self, frames: Iterable[Frame], detect: Callable[[Frame], DetectedFrame],
                 *, depth: int = 1, stop: threading.Event | None = None,
                 limit: int | None = None) -> None:
        self._frames = frames
        self._limit = limit
        self._detect = detect
        self._q: queue.Queue[Any] = queue.Queue(maxsize=max(1, depth))
        self._stop = stop or threading.Event()
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="detect-ahead", daemon=True)
        self._thread.start()

    def _put(self, item: Any) -> bool:
        while not (self._closed.is_set() or self._stop.is_set()):
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            if self._limit is not None and self._limit <= 0:
                return
            for i, frame in enumerate(self._frames):
                if self._closed.is_set() or self._stop.is_set():
                    break
                if not self._put(self._detect(frame)):
                    break
                if self._limit is not None and i + 1 >= self._limit:
                    break
        except BaseException as exc:  # handed to the consumer, raised there
            self._put(exc)
        finally:
            self._put(self._END)

    def __iter__(self) -> Iterator[DetectedFrame]:
        while True:
            try:
                item = self._q.get(timeout=0.1)
            except queue.Empty:
                if not self._thread.is_alive() and self._q.empty():
                    return
                continue
            if item is self._END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self) -> None:
        self._closed.set()
        while True:  # unblock a worker waiting on a full queue
            try:
                self._q.get_nowait()
            except queue.Empty:
                break
        self._thread.join(5.0)


def read_key(path: str) -> bytes:
    """An HMAC key file: hex text (64+ hex digits) or raw bytes; at least 16 bytes."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"security.key_file: cannot read {p}: {exc}") from None
    text = raw.strip()
    try:
        key = bytes.fromhex(text.decode()) if text else b""
    except (UnicodeDecodeError, ValueError):
        key = raw
    if len(key) < 16:
        raise ConfigError(f"security.key_file: {p} holds {len(key)} bytes; need at least 16")
    return key


class OutputWriter:
    """``--out DIR``: objects.jsonl, warnings.jsonl and the latest calibration.json."""

    def __init__(self, out: str | Path) -> None:
        self.dir = Path(out)
        self.dir.mkdir(parents=True, exist_ok=True)
        self._files: dict[str, TextIO] = {
            "objects": (self.dir / "objects.jsonl").open("a"),
            "warnings": (self.dir / "warnings.jsonl").open("a"),
        }

    def write(self, msg: Message) -> None:
        f = self._files.get(msg.type)
        if f is not None:
            f.write(msg.model_dump_json(by_alias=True, exclude_none=True) + "\n")
        elif msg.type == "calibration":
            tmp = self.dir / "calibration.json.tmp"
            tmp.write_text(msg.model_dump_json(by_alias=True, indent=2))
            tmp.replace(self.dir / "calibration.json")

    def close(self) -> None:
        for f in self._files.values():
            f.close()


def _persisted_camera(store: EdgeStore) -> tuple[Camera, int, dict[str, Any]] | None:
    raw = store.get_value(_CAL_KEY)
    if raw is None:
        return None
    try:
        doc = json.loads(raw)
        cam = Camera.from_dict(doc["camera"])
        return cam, int(doc["calib_version"]), dict(doc.get("info", {}))
    except (ValueError, KeyError, TypeError) as exc:
        log.warning("ignoring unreadable persisted calibration: %s", exc)
        return None


class EdgeService:
    """Everything ``rsu run`` does, as an object.

    Args:
        config: validated configuration.
        source: an open source (built from ``config.source`` when None).
        out: ``--out DIR`` (optional).
        detector, keypoints: passed to :class:`EdgePipeline` (tests inject their own).
        extra_publishers: more publishers (tests, the demo's in-process receiver).
        on_result: called with every :class:`FrameResult` (the demo scores them).
    """

    def __init__(
        self,
        config: RsuConfig,
        *,
        source: VideoSource | None = None,
        out: str | Path | None = None,
        detector: Any = None,
        keypoints: Any = None,
        extra_publishers: list[Publisher] | None = None,
        on_result: Callable[[FrameResult], None] | None = None,
        annotate: str | Path | None = None,
    ) -> None:
        self.config = config
        self.events: list[SourceEvent] = []
        self._event_lock = threading.Lock()
        c = config
        self.source = source or open_source(
            c.source.uri, on_event=self._on_source_event, sim_seed=c.source.sim_seed,
            live_options={"backoff_initial_s": c.source.backoff_initial_s,
                          "backoff_max_s": c.source.backoff_max_s,
                          "latest_only": c.source.latest_only},
        )
        if source is not None and getattr(source, "_on_event", None) is None:
            source._on_event = self._on_source_event
        self._detector = detector
        self._keypoints = keypoints
        self.on_result = on_result
        self.out = OutputWriter(out) if out else None
        store_path = Path(c.storage.path)
        if out and c.storage.path == "rsu-data/edge.db":
            store_path = Path(out) / "edge.db"
        self.store = EdgeStore(store_path, retention_s=c.storage.retention_h * 3600,
                               max_bytes=int(c.storage.max_mb * 1024 * 1024))
        key = read_key(c.security.key_file) if c.security.key_file else None
        self.signer = Signer(fmt=c.message_format, key=key, key_id=c.security.key_id or c.rsu_id)
        pubs: list[Publisher] = list(extra_publishers or [])
        if c.udp.targets:
            pubs.append(UdpPublisher([(t.host, t.port) for t in c.udp.targets],
                                     signer=self.signer, mtu=c.udp.mtu,
                                     multicast_ttl=c.udp.multicast_ttl))
        self.zenoh: ZenohPublisher | None = None
        if c.zenoh.enabled:
            zc = zenoh_config(c.zenoh.mode, c.zenoh.connect, c.zenoh.listen,
                              c.zenoh.multicast_scouting, c.zenoh.config_file)
            self.zenoh = ZenohPublisher(c.rsu_id, zc, signer=self.signer, latest=self._latest)
            pubs.append(self.zenoh)
        self.queue = PublishQueue(pubs)
        self.backhaul = (
            HttpBackhaul(self.store, c.backhaul.url, rsu_id=c.rsu_id, token=c.backhaul.token,
                         batch=c.backhaul.batch, retry_s=c.backhaul.retry_s).start()
            if c.backhaul.url else None
        )
        self.pipeline: EdgePipeline | None = None
        self._latest_objects = None
        self._latest_warnings = None
        self._stop = threading.Event()
        self._annotate_path = annotate
        self._annotator: Any = None
        self.frames = 0
        # Per frame, the newest LATENCY_SAMPLES: capture → the frame's last message handed to
        # every publisher, ms, and the same less the frame's inference (detector +
        # keypoints). Written by the publish worker, read by the metrics thread.
        self._latency_lock = threading.Lock()
        self.latency_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self.beyond_inference_ms: deque[float] = deque(maxlen=LATENCY_SAMPLES)
        self.metrics = MetricsRegistry()
        self.metrics_server: MetricsServer | None = None
        if c.metrics.port is not None:
            self.metrics_server = MetricsServer(self.metrics, c.metrics.host, c.metrics.port)
        self._wall0 = time.monotonic()
        self._register_metrics()

    # --- wiring -------------------------------------------------------------------------
    def _latest(self) -> tuple[Any, Any]:
        return self._latest_objects, self._latest_warnings

    def _on_source_event(self, ev: SourceEvent) -> None:
        with self._event_lock:
            self.events.append(ev)
        if self.pipeline is not None and ev.kind in ("camera_down", "camera_up"):
            self._publish(self.pipeline.status_message(ev.ts, camera=ev.kind, detail=ev.detail))

    def _on_camera(self, msg: CalibrationMessage) -> None:
        cam, version = self.pipeline.camera.get() if self.pipeline else (None, 0)
        if cam is None:
            return
        doc = {"camera": cam.to_dict(), "calib_version": version,
               "info": dict(self.pipeline.camera.info)}
        self.store.set_value(_CAL_KEY, json.dumps(doc).encode())

    def _register_metrics(self) -> None:
        m = self.metrics
        m.gauge("frames_total", "Frames processed.", lambda: self.frames)
        m.gauge("fps", "Frames per second since start.",
                lambda: self.frames / max(time.monotonic() - self._wall0, 1e-9))
        m.gauge("stage_ms", "Smoothed per-stage processing time, ms.",
                lambda: dict(self.pipeline.stage_ms) if self.pipeline else {}, label="stage")
        m.gauge("tracks", "Tracks alive.", lambda: len(self.pipeline.tracks) if self.pipeline
                else 0)
        m.gauge("calibrated", "1 when a camera is known.",
                lambda: float(bool(self.pipeline and self.pipeline.camera.calibrated)))
        m.gauge("calib_version", "Current camera version.",
                lambda: self.pipeline.camera.version if self.pipeline else 0)
        m.gauge("publish_queue_depth", "Messages waiting for the publishers.",
                lambda: self.queue.depth)
        m.gauge("publish_dropped_total", "Messages dropped by a full publish queue.",
                lambda: self.queue.stats.dropped)
        m.gauge("store_pending", "Messages not yet acknowledged by the server.",
                self.store.pending_count)
        m.gauge("store_write_errors_total", "Edge store writes that failed.",
                lambda: self.store.stats.write_errors)
        m.gauge("source_bad_frames_total", "Frames dropped as unusable.",
                lambda: self.source.stats.bad_frames)
        m.gauge("source_stale_dropped_total",
                "Live frames skipped because the pipeline was busy (latest_only).",
                lambda: getattr(self.source.stats, "stale_dropped", 0))

        def health() -> tuple[bool, dict[str, object]]:
            down = self.source.stats.down_since is not None
            return (not down, {"camera_down": down, "frames": self.frames,
                               "calibrated": bool(self.pipeline and
                                                  self.pipeline.camera.calibrated)})

        m.health = health

    def _publish(self, msg: Message, on_sent: Callable[[float], None] | None = None) -> None:
        self.queue.put(msg, on_sent)
        # Stored as sent (signed when a key is set) so the back-haul forwards it verbatim.
        self.store.put(msg.type, self.signer.payload(msg), msg.ts)
        if self.out is not None:
            self.out.write(msg)
        if self.backhaul is not None:
            self.backhaul.notify()

    # --- running ------------------------------------------------------------------------
    def _make_pipeline(self, first: Frame) -> EdgePipeline:
        h, w = first.image.shape[:2]
        return EdgePipeline(
            self.config, image_size=(w, h), detector=self._detector, keypoints=self._keypoints,
            initial_camera=_persisted_camera(self.store), on_camera=self._on_camera,
            # a file or the simulator read as fast as it goes (cameras have no such flag)
            replay=getattr(self.source, "realtime", None) is False,
        )

    def stop(self) -> None:
        self._stop.set()
        self.source.close()

    def run(self, max_frames: int | None = None) -> int:
        """Process frames; returns the number processed."""
        next_status = 0.0
        next_snapshot = 0.0
        snap_every = self.config.storage.snapshot_every_s
        frames = iter(self.source)
        if self.pipeline is None:
            first = next(frames, None)
            if first is None or self._stop.is_set():
                return self._end_of_input()
            self.pipeline = self._make_pipeline(first)
            cal = self.pipeline.calibration_message(first.ts)
            if cal is not None:
                self._publish(cal)
            frames = itertools.chain([first], frames)
        pipe = self.pipeline
        limit = None if max_frames is None else max_frames - self.frames
        ahead = DetectAhead(frames, pipe.detect_frame, stop=self._stop, limit=limit) \
            if self.config.detector.ahead else None
        detected = ahead if ahead is not None else (pipe.detect_frame(f) for f in frames)
        try:
            self._loop(detected, max_frames, next_status, next_snapshot, snap_every)
        finally:
            if ahead is not None:
                ahead.close()
        return self._end_of_input()

    def _end_of_input(self) -> int:
        if self.frames == 0:
            raise SourceError(f"{self.source.name}: no frames could be read")
        self.finish()
        return self.frames

    def _loop(self, detected: Iterable[DetectedFrame], max_frames: int | None,
              next_status: float, next_snapshot: float, snap_every: float) -> None:
        assert self.pipeline is not None
        for det in detected:
            frame = det.frame
            if self._stop.is_set():
                break
            result = self.pipeline.process_detected(det)
            infer = result.timings_ms.get("detect", 0.0) + result.timings_ms.get("keypoints", 0.0)
            last = result.messages[-1] if result.messages else None
            for msg in result.messages:
                if msg.type == "objects":
                    self._latest_objects = msg
                elif msg.type == "warnings":
                    self._latest_warnings = msg
                # The frame's latency ends when its last message (the warnings, else the
                # objects) has left through every publisher.
                self._publish(msg, functools.partial(self._record_latency, det.t_start, infer)
                              if msg is last else None)
            if frame.ts >= next_status:
                self._publish(self.pipeline.status_message(frame.ts, camera="up"))
                next_status = frame.ts + STATUS_EVERY_S
            if snap_every > 0 and frame.ts >= next_snapshot:
                import cv2

                ok, jpg = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, 80])
                if ok:
                    self.store.put_snapshot(jpg.tobytes(), frame.ts)
                next_snapshot = frame.ts + snap_every
            if self._annotate_path is not None:
                self._annotate(result)
            if self.on_result is not None:
                self.on_result(result)
            self.frames += 1
            if max_frames is not None and self.frames >= max_frames:
                break

    def finish(self) -> None:
        """End of input: let the self-calibrator catch up and publish the last camera."""
        p = self.pipeline
        if p is None:
            return
        if p.selfcal is not None:
            before = p.camera.version
            p.selfcal.drain()
            if p.camera.version != before:
                with p._pending_lock:
                    pending, p._pending = p._pending, []
                for msg in pending:
                    self._publish(msg)
        cal = p.calibration_message(time.time())
        if cal is not None and self.out is not None:
            self.out.write(cal)

    def _annotate(self, result: FrameResult) -> None:
        from rsu.annotate import Annotator

        if self._annotator is None:
            h, w = result.frame.image.shape[:2]
            self._annotator = Annotator(self._annotate_path, (w, h),
                                        fps=getattr(self.source, "fps", 25.0))
        self._annotator.write(result)

    def close(self) -> None:
        self.queue.close()
        if self.backhaul is not None:
            self.backhaul.flush(5.0)
            self.backhaul.close()
        if self.pipeline is not None:
            self.pipeline.close()
        if self._annotator is not None:
            self._annotator.close()
        if self.metrics_server is not None:
            self.metrics_server.close()
        if self.out is not None:
            self.out.close()
        self.store.close()

    def __enter__(self) -> EdgeService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _record_latency(self, t_start: float, infer_ms: float, t_sent: float) -> None:
        total = (t_sent - t_start) * 1e3
        with self._latency_lock:
            self.latency_ms.append(total)
            self.beyond_inference_ms.append(total - infer_ms)

    def latency_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """(frame → publish ms, the same beyond inference ms) of the newest frames."""
        with self._latency_lock:
            return np.array(self.latency_ms), np.array(self.beyond_inference_ms)

    def latency_p99_ms(self) -> float:
        lat, _ = self.latency_samples()
        return float(np.percentile(lat, 99)) if len(lat) else math.nan
