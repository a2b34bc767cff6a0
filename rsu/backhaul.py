"""Back-haul: store-and-forward of the unit's messages to the back-office server.

Every published message is first in the edge store (:class:`rsu.store.EdgeStore`). This
worker sends the oldest unacknowledged ones to ``POST <url>/api/v1/ingest`` over a
keep-alive HTTP connection and marks them acknowledged when the server accepted them or
answered that it already has them (a duplicate — the server drops resends, so retrying is
idempotent). While the server is unreachable the worker waits ``retry_s`` and tries again;
nothing is lost until the store's own retention evicts it (counted there).

JPEG snapshots follow the messages to ``POST <url>/api/v1/images/<rsu_id>?ts=`` when
``rsu_id`` is given. A message the server rejects as invalid (HTTP 422) is acknowledged
too and counted in ``rejected``: resending it would never succeed and would block
everything behind it.
"""

from __future__ import annotations

import http.client
import json
import logging
import threading
import time
import urllib.parse
from dataclasses import dataclass

from rsu.errors import ConfigError
from rsu.store import EdgeStore, StoredMessage

log = logging.getLogger(__name__)


@dataclass
class BackhaulStats:
    sent: int = 0
    snapshots: int = 0
    duplicates: int = 0
    rejected: int = 0
    failures: int = 0
    connected: bool = False
    last_error: str = ""


class HttpBackhaul:
    """Drains an :class:`EdgeStore` to the server's HTTP ingest in a background thread.

    Args:
        store: the edge store.
        url: server base URL, ``http://host:port`` (https also works).
        token: bearer token of the server's ``auth.write_tokens``.
        batch: messages taken from the store per round.
        retry_s: wait after a failure, s.
        timeout_s: per-request timeout, s.
    """

    def __init__(
        self,
        store: EdgeStore,
        url: str,
        *,
        rsu_id: str | None = None,
        token: str | None = None,
        batch: int = 500,
        retry_s: float = 2.0,
        timeout_s: float = 5.0,
    ) -> None:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ConfigError(f"backhaul.url: expected http(s)://host:port, got {url!r}")
        self.store = store
        self._parts = parts
        self._path = parts.path.rstrip("/") + "/api/v1/ingest"
        self._images_path = (
            parts.path.rstrip("/") + f"/api/v1/images/{rsu_id}" if rsu_id else None
        )
        self._headers = {"Content-Type": "application/json", "Connection": "keep-alive"}
        if token:
            self._headers["Authorization"] = f"Bearer {token}"
        self.batch = batch
        self.retry_s = retry_s
        self.timeout_s = timeout_s
        self.stats = BackhaulStats()
        self._conn: http.client.HTTPConnection | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._run, name="backhaul", daemon=True)

    def start(self) -> HttpBackhaul:
        self._thread.start()
        return self

    def notify(self) -> None:
        """New messages are in the store: send soon."""
        self._wake.set()

    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            cls = (http.client.HTTPSConnection if self._parts.scheme == "https"
                   else http.client.HTTPConnection)
            self._conn = cls(self._parts.hostname, self._parts.port, timeout=self.timeout_s)
        return self._conn

    def _send(self, msg: StoredMessage) -> str:
        """POST one message; returns 'ok', 'duplicate' or 'rejected'; raises on no answer."""
        conn = self._connection()
        headers = dict(self._headers)
        if not msg.payload.lstrip()[:1] == b"{":
            headers["Content-Type"] = "application/octet-stream"
        conn.request("POST", self._path, body=msg.payload, headers=headers)
        resp = conn.getresponse()
        body = resp.read()
        if resp.status == 200:
            try:
                verdict = json.loads(body).get("verdict")
            except (ValueError, AttributeError):
                verdict = None
            return "duplicate" if verdict == "duplicate" else "ok"
        if resp.status == 422:
            log.warning("server rejected message %d: %s", msg.id, body[:200])
            return "rejected"
        raise OSError(f"server answered HTTP {resp.status}: {body[:200]!r}")

    def _send_snapshot(self, ts: float, jpeg: bytes) -> str:
        conn = self._connection()
        headers = dict(self._headers)
        headers["Content-Type"] = "image/jpeg"
        conn.request("POST", f"{self._images_path}?ts={ts:.6f}", body=jpeg, headers=headers)
        resp = conn.getresponse()
        body = resp.read()
        if resp.status == 200:
            return "ok"
        if resp.status in (413, 422):
            log.warning("server rejected snapshot at %.3f: %s", ts, body[:200])
            return "rejected"
        raise OSError(f"server answered HTTP {resp.status}: {body[:200]!r}")

    def send_snapshots(self) -> int:
        """Upload pending JPEG snapshots; returns how many were acknowledged."""
        done: list[int] = []
        try:
            for sid, ts, jpeg in self.store.pending_snapshots():
                if self._send_snapshot(ts, jpeg) == "rejected":
                    self.stats.rejected += 1
                else:
                    self.stats.snapshots += 1
                done.append(sid)
        finally:
            self.store.ack_snapshots(done)
        return len(done)

    def send_pending(self) -> int:
        """One round: send up to ``batch`` pending messages; returns how many were acked."""
        pending = self.store.pending(self.batch)
        acked: list[int] = []
        try:
            for msg in pending:
                verdict = self._send(msg)
                acked.append(msg.id)
                if verdict == "duplicate":
                    self.stats.duplicates += 1
                elif verdict == "rejected":
                    self.stats.rejected += 1
                else:
                    self.stats.sent += 1
            self.stats.connected = True
        except (OSError, http.client.HTTPException) as exc:
            self.stats.failures += 1
            self.stats.connected = False
            self.stats.last_error = str(exc)
            log.info("back-haul to %s failed (%s); retrying in %.1f s",
                     self._parts.netloc, exc, self.retry_s)
            if self._conn is not None:
                self._conn.close()
                self._conn = None
            raise
        finally:
            self.store.ack(acked)
        if self._images_path is not None and len(acked) < self.batch:
            # Messages first (they are what the archive is made of), then snapshots.
            while self.send_snapshots() and not self._stop.is_set():
                if self.store.pending_count():
                    break
        return len(acked)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                n = self.send_pending()
            except (OSError, http.client.HTTPException):
                self._stop.wait(self.retry_s)
                continue
            if n < self.batch:
                self._wake.wait(0.5)
                self._wake.clear()

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until the store has no pending messages or snapshots (True) or ``timeout``
        passes (False)."""
        end = time.monotonic() + timeout

        def idle() -> bool:
            if self.store.pending_count():
                return False
            return self._images_path is None or not self.store.pending_snapshots(1)

        while time.monotonic() < end:
            if idle():
                return True
            self._wake.set()
            time.sleep(0.05)
        return idle()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(self.timeout_s + 1.0)
        # The worker owns the connection while it runs; close it only once it stopped.
        if not self._thread.is_alive() and self._conn is not None:
            self._conn.close()
            self._conn = None
