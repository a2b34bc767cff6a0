"""The one validated ingest pipeline behind UDP, Zenoh and HTTP.

``handle_payload(payload, transport)`` does, in order: size check, HMAC verification (when
keys are configured), decoding + schema validation (:mod:`rsu.messages`), the ts-in-future
check, sequence tracking per ``(rsu_id, type)`` (duplicates dropped so resends are
idempotent; for signed messages over UDP/Zenoh also the replay window on ts and sequence;
HTTP ingest, which needs a write token, accepts old store-and-forward data), then archive +
live state. Any failure is
counted by reason and returned as an :class:`Outcome`; nothing a sender does can raise out
of it, so a receiver loop never dies on bad input.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from rsu.messages import (
    CalibrationMessage,
    ImageMessage,
    Message,
    MessageError,
    ObjectsMessage,
    SequenceTracker,
    WarningsMessage,
    decode,
    is_signed,
    verify,
)
from server.archive import ArchiveError, ArchiveWriter
from server.state import LiveState

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Outcome:
    """Result of one payload: ``accepted`` or not, with the reason/verdict label."""

    accepted: bool
    reason: str  # "new", "out_of_order", "restart", "stale" | "duplicate" | rejection reason
    message: Message | None = None
    detail: str = ""


class Pipeline:
    """Validates, de-duplicates and stores messages; thread-safe (one lock).

    ``clock`` is the wall clock (UTC epoch seconds) for the future-ts and replay checks.
    """

    def __init__(
        self,
        writer: ArchiveWriter,
        state: LiveState,
        *,
        keys: Mapping[str, bytes] | None = None,
        require_signed: bool | None = None,
        replay_window_s: float = 300.0,
        sequence_window: int = 4096,
        max_message_bytes: int = 16 * 1024 * 1024,
        max_future_s: float = 60.0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.writer = writer
        self.state = state
        self.keys = dict(keys or {})
        self.require_signed = bool(self.keys) if require_signed is None else require_signed
        self.replay_window_s = replay_window_s
        self.max_message_bytes = max_message_bytes
        self.max_future_s = max_future_s
        self.clock = clock
        self.tracker = SequenceTracker(sequence_window)
        self.accepted: Counter[str] = Counter()  # by message type
        self.records: Counter[str] = Counter()  # objects / warnings rows
        self.rejected: Counter[str] = Counter()  # by reason
        self.by_transport: Counter[str] = Counter()
        self.duplicates = 0
        #: (seq, ts ms) of messages archived by an earlier process, per (rsu_id, type):
        #: resends of those after a restart are duplicates too (see seed_archived).
        self._archived: dict[tuple[str, str], set[tuple[int, int]]] = {}
        self._lock = threading.Lock()

    def seed_archived(self, keys: dict[tuple[str, str], set[tuple[int, int]]]) -> None:
        """Remember messages already in the archive (from :func:`archived_keys`)."""
        with self._lock:
            for stream, seen in keys.items():
                self._archived.setdefault(stream, set()).update(seen)

    def reject(self, reason: str, detail: str = "") -> Outcome:
        """Count a rejection decided outside (e.g. a bad chunk in the UDP receiver)."""
        with self._lock:
            self.rejected[reason] += 1
        return Outcome(False, reason, detail=detail)

    def handle_payload(
        self, payload: bytes, transport: str = "udp", *, key: str | None = None
    ) -> Outcome:
        """Process one whole payload. ``key``: the Zenoh key it arrived on, if any."""
        try:
            return self._handle(payload, transport, key)
        except Exception as exc:  # the receiver must survive any single message
            log.exception("unexpected error while ingesting a %s message", transport)
            return self.reject("internal_error", repr(exc))

    def _handle(self, payload: bytes, transport: str, key: str | None) -> Outcome:
        if len(payload) > self.max_message_bytes:
            return self.reject("oversized", f"{len(payload)} bytes")
        signer = None
        if is_signed(payload):
            if not self.keys:
                return self.reject("unknown_key", "signed message but no keys configured")
            try:
                signer, payload = verify(payload, self.keys)
            except MessageError as exc:
                return self.reject(exc.reason, str(exc))
        elif self.require_signed:
            return self.reject("unsigned", "this server requires HMAC-signed messages")
        try:
            msg = decode(payload)
        except MessageError as exc:
            return self.reject(exc.reason, str(exc))
        if signer is not None and signer != msg.rsu_id:
            return self.reject("key_mismatch", f"signed by {signer!r}, rsu_id {msg.rsu_id!r}")
        if key is not None and key != f"rsu/{msg.rsu_id}/{msg.type}":
            return self.reject("key_mismatch", f"zenoh key {key!r} does not match the message")
        now = self.clock()
        if msg.ts > now + self.max_future_s:
            return self.reject("future_ts", f"ts {msg.ts} is {msg.ts - now:.0f} s ahead")
        # Replay protection for signed messages on the open transports. HTTP ingest needs a
        # write token, so its bearer may resend old (store-and-forward) data: there only
        # exact duplicates are dropped.
        strict = signer is not None and transport != "http"
        if strict and abs(now - msg.ts) > self.replay_window_s:
            return self.reject("replay_window", f"ts {msg.ts} outside the replay window")
        with self._lock:
            if self.writer.failing is not None and isinstance(
                msg, ObjectsMessage | WarningsMessage | CalibrationMessage | ImageMessage
            ):
                # Refused before it is counted as seen: the sender keeps it and resends.
                self.rejected["archive_error"] += 1
                return Outcome(False, "archive_error", msg, self.writer.failing)
            verdict = self.tracker.observe((msg.rsu_id, msg.type), msg.seq, msg.ts)
            archived = self._archived.get((msg.rsu_id, msg.type))
            if archived and verdict != "duplicate":
                k = (msg.seq, round(round(msg.ts, 3) * 1000))
                if k in archived:
                    archived.discard(k)  # the tracker knows it from now on
                    verdict = "duplicate"
            if verdict == "duplicate":
                self.duplicates += 1
                if strict:
                    self.rejected["replay"] += 1
                return Outcome(False, "duplicate", msg)
            if verdict == "stale" and strict:
                self.rejected["replay"] += 1
                return Outcome(False, "replay", msg)
            try:
                n = self._store(msg)
            except ArchiveError as exc:
                log.error("%s", exc)
                self.tracker.forget((msg.rsu_id, msg.type), msg.seq, msg.ts)
                self.rejected["archive_error"] += 1
                return Outcome(False, "archive_error", msg, str(exc))
            self.accepted[msg.type] += 1
            self.by_transport[transport] += 1
        self.state.update(msg, n)
        return Outcome(True, verdict, msg)

    def _store(self, msg: Message) -> int:
        if isinstance(msg, ObjectsMessage):
            n = self.writer.write_objects(msg)
            self.records["objects"] += n
            return n
        if isinstance(msg, WarningsMessage):
            n = self.writer.write_warnings(msg)
            self.records["warnings"] += n
            return n
        if isinstance(msg, CalibrationMessage):
            self.writer.write_calibration(msg)
        elif isinstance(msg, ImageMessage):
            self.writer.write_image(msg.rsu_id, msg.ts, msg.jpeg)
        return 0

    def counters(self) -> dict[str, object]:
        """Snapshot of the counters (JSON-able)."""
        with self._lock:
            streams = {
                f"{rid}/{typ}": {
                    "received": s.received,
                    "gaps": s.gaps,
                    "duplicates": s.duplicates,
                    "out_of_order": s.out_of_order,
                    "restarts": s.restarts,
                    "stale": s.stale,
                    "highest_seq": s.highest,
                }
                for (rid, typ), s in self.tracker.streams()
            }
            return {
                "accepted": dict(self.accepted),
                "records": dict(self.records),
                "rejected": dict(self.rejected),
                "by_transport": dict(self.by_transport),
                "duplicates": self.duplicates,
                "streams": streams,
            }
