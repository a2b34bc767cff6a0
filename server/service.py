"""Wiring of the back office: archive writer, live state, pipeline, receivers, HTTP app.

:class:`BackOffice` owns every resource; use it as a context manager (or call
:meth:`BackOffice.start` / :meth:`BackOffice.stop`). :meth:`serve_http` blocks serving the
REST API (the CLI); :meth:`start_http` runs it on a background thread (tests, ``rsu
demo``, the benchmark) and returns the bound port.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from server.archive import ArchiveWriter, archived_keys, list_rsus, read_calibrations
from server.config import ServerConfig
from server.ingest.pipeline import Pipeline
from server.ingest.udp import UdpReceiver
from server.ingest.zenoh_sub import ZenohSubscriber
from server.state import LiveState

log = logging.getLogger(__name__)


class BackOffice:
    """The whole server process. ``clock``: wall clock, injectable for tests."""

    def __init__(self, config: ServerConfig, *, clock: Callable[[], float] = time.time) -> None:
        self.config = config
        self.clock = clock
        self.started_at = clock()
        a = config.archive
        self.writer = ArchiveWriter(
            a.path,
            clock=clock,
            flush_interval_s=a.flush_interval_s,
            close_grace_s=a.close_grace_s,
            idle_close_s=a.idle_close_s,
            gzip_closed=a.gzip_closed,
            retention_days=a.retention_days,
            max_disk_bytes=a.max_disk_bytes,
        )
        self.state = LiveState(clock)
        for rsu_id in list_rsus(self.writer.root):
            self.state.known(rsu_id)
            self.state.load_calibration(rsu_id, read_calibrations(self.writer.root, rsu_id))
        self.pipeline = Pipeline(
            self.writer,
            self.state,
            keys=config.auth.keys_bytes(),
            require_signed=config.auth.signed_required,
            replay_window_s=config.auth.replay_window_s,
            sequence_window=config.auth.sequence_window,
            max_message_bytes=config.limits.max_message_bytes,
            max_future_s=config.limits.max_future_s,
            clock=clock,
        )
        # A restart after a crash: resends of messages the last process archived but could
        # not acknowledge are recognised as duplicates (edge retention is hours).
        self.pipeline.seed_archived(archived_keys(self.writer.root, time.time() - 6 * 3600.0))
        self.udp: UdpReceiver | None = None
        self.zenoh: ZenohSubscriber | None = None
        self._stop = threading.Event()
        self._ticker: threading.Thread | None = None
        self._http: Any = None
        self._http_thread: threading.Thread | None = None
        self.http_port: int | None = None
        from server.app import create_app

        self.app = create_app(self)

    # ---- lifecycle ------------------------------------------------------------------

    def start(self) -> BackOffice:
        """Start the receivers and the archive ticker (idempotent)."""
        if self._ticker is not None:
            return self
        c = self.config
        if c.udp.enabled:
            self.udp = UdpReceiver(
                self.pipeline,
                c.udp.host,
                c.udp.port,
                rcvbuf_bytes=c.udp.rcvbuf_bytes,
                reassembly_timeout_s=c.udp.reassembly_timeout_s,
                max_pending=c.udp.max_pending_messages,
            ).start()
        if c.zenoh.enabled:
            self.zenoh = ZenohSubscriber(
                self.pipeline,
                mode=c.zenoh.mode,
                listen=c.zenoh.listen,
                connect=c.zenoh.connect,
                key_expr=c.zenoh.key_expr,
                multicast_scouting=c.zenoh.multicast_scouting,
                tls=c.zenoh.tls or None,
            ).start()
        self._ticker = threading.Thread(target=self._tick_loop, name="archive-tick", daemon=True)
        self._ticker.start()
        return self

    def _tick_loop(self) -> None:
        while not self._stop.wait(0.25):
            try:
                self.writer.tick()
            except OSError as exc:
                log.error("archive tick failed: %s", exc)

    def stop(self) -> None:
        self._stop.set()
        if self._http is not None:
            self._http.should_exit = True
        if self._http_thread is not None:
            self._http_thread.join(timeout=10.0)
        if self.udp is not None:
            self.udp.stop()
        if self.zenoh is not None:
            self.zenoh.stop()
        if self._ticker is not None:
            self._ticker.join(timeout=5.0)
        self.writer.close()

    def __enter__(self) -> BackOffice:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---- HTTP -----------------------------------------------------------------------

    def _uvicorn(self) -> tuple[Any, socket.socket]:
        import uvicorn

        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        # Accepted connections inherit this: without it h11 writes the head and the body of
        # a response separately and Nagle + delayed ACK add ~40 ms to every request.
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.bind((self.config.http.host, self.config.http.port))
        self.http_port = sock.getsockname()[1]
        config = uvicorn.Config(
            self.app, log_level="warning", access_log=False, lifespan="off", loop="asyncio"
        )
        return uvicorn.Server(config), sock

    def serve_http(self) -> None:
        """Serve the REST API until interrupted (blocks)."""
        self._http, sock = self._uvicorn()
        log.info("HTTP on %s:%d", self.config.http.host, self.http_port)
        self._http.run(sockets=[sock])

    def start_http(self, timeout_s: float = 10.0) -> int:
        """Serve the REST API on a background thread; returns the bound port."""
        self._http, sock = self._uvicorn()
        self._http.install_signal_handlers = lambda: None  # not the main thread
        self._http_thread = threading.Thread(
            target=self._http.run, kwargs={"sockets": [sock]}, name="http", daemon=True
        )
        self._http_thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._http.started:
            if time.monotonic() > deadline or not self._http_thread.is_alive():
                raise RuntimeError("HTTP server did not start")
            time.sleep(0.01)
        assert self.http_port is not None
        return self.http_port
