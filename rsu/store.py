"""Edge storage: a bounded ring buffer of published messages and snapshots, with
store-and-forward bookkeeping for the back-haul.

The seed keeps six hours of results on the unit. Here every message the unit publishes is
appended to an SQLite database (WAL mode, one writer) together with its JPEG snapshots;
rows stored longer than ``retention_s`` ago (by the unit's clock, not the frame ts) or
beyond ``max_bytes`` are evicted oldest first. The
back-haul reads :meth:`EdgeStore.pending` (not yet acknowledged, oldest first) and calls
:meth:`EdgeStore.ack` once the server confirmed a batch, so an unreachable server only
delays delivery. Evicting a message that was never acknowledged is counted
(``evicted_unsent``): with the defaults that takes hours of outage.

A full or read-only disk never stops the unit: the store evicts the oldest rows and
retries once, and if the write still fails it counts the message in ``write_errors`` and
carries on (the live Zenoh/UDP broadcast does not depend on the store).
"""

from __future__ import annotations

import logging
import math
import shutil
import sqlite3
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS messages (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    ts REAL NOT NULL,
    stored_at REAL NOT NULL,
    topic TEXT NOT NULL,
    payload BLOB NOT NULL,
    acked INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS messages_pending ON messages (acked, id);
CREATE INDEX IF NOT EXISTS messages_stored ON messages (stored_at);
CREATE TABLE IF NOT EXISTS snapshots (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    ts REAL NOT NULL,
    stored_at REAL NOT NULL,
    jpeg BLOB NOT NULL,
    acked INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS snapshots_ts ON snapshots (ts);
CREATE INDEX IF NOT EXISTS snapshots_stored ON snapshots (stored_at);
CREATE TABLE IF NOT EXISTS kv (key TEXT PRIMARY KEY, value BLOB NOT NULL);
"""


@dataclass(frozen=True)
class StoredMessage:
    """A message waiting for the back-haul: row id, frame ts, topic and encoded bytes."""

    id: int
    ts: float
    topic: str
    payload: bytes


@dataclass
class StoreStats:
    written: int = 0
    acked: int = 0
    evicted: int = 0
    evicted_unsent: int = 0
    write_errors: int = 0
    low_disk_evictions: int = 0


class EdgeStore:
    """The unit's ring buffer (thread-safe; one SQLite connection behind a lock).

    Args:
        path: database file (created with its parent folder).
        retention_s: keep rows at most this long (default six hours, as in the seed).
        max_bytes: bound on stored payload + snapshot bytes.
        clock: time source (injectable for tests).
        min_free_bytes: keep at least this much free on the store's file system: below
            it the oldest rows are evicted (SQLite needs room even to delete rows, so a
            disk that fills up completely would leave the store unable to free any).
        disk_free: returns the free bytes of the store's file system (default:
            ``shutil.disk_usage``; injectable for tests).
        disk_check_s: how often the free space is checked, s.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        retention_s: float = 6 * 3600.0,
        max_bytes: int = 2 * 1024**3,
        clock: Callable[[], float] = time.time,
        min_free_bytes: int = 64 * 1024**2,
        disk_free: Callable[[], int] | None = None,
        disk_check_s: float = 1.0,
    ) -> None:
        if retention_s <= 0 or max_bytes <= 0:
            raise ValueError("retention_s and max_bytes must be positive")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.retention_s = retention_s
        self.max_bytes = max_bytes
        self._clock = clock
        self.min_free_bytes = int(min_free_bytes)
        self._disk_free = disk_free or (lambda: shutil.disk_usage(self.path.parent).free)
        self._disk_check_s = disk_check_s
        self._last_disk_check = -math.inf
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.executescript(_SCHEMA)
        self.stats = StoreStats()
        self._bytes = self._count_bytes()

    def _count_bytes(self) -> int:
        a = self._db.execute("SELECT COALESCE(SUM(LENGTH(payload)), 0) FROM messages").fetchone()
        b = self._db.execute("SELECT COALESCE(SUM(LENGTH(jpeg)), 0) FROM snapshots").fetchone()
        return int(a[0]) + int(b[0])

    # --- writing ------------------------------------------------------------------------
    def _write(self, sql: str, args: tuple, size: int) -> bool:
        for attempt in range(3):
            try:
                self._db.execute(sql, args)
                self._bytes += size
                self.stats.written += 1
                return True
            except sqlite3.OperationalError as exc:  # disk full, read-only, locked
                log.debug("edge store write failed (%s), attempt %d", exc, attempt + 1)
                if attempt == 0:
                    # On a full disk the write-ahead log is usually what cannot grow: fold
                    # it into the database and cut it to zero, then try again.
                    self._checkpoint()
                elif attempt == 1:
                    self._evict(force_fraction=0.1)
                    self._checkpoint()
                last = exc
        self.stats.write_errors += 1
        if self.stats.write_errors in (1, 10, 100) or self.stats.write_errors % 1000 == 0:
            log.warning("edge store refused a write (%s); %d refused so far", last,
                        self.stats.write_errors)
        return False

    def _checkpoint(self) -> None:
        try:
            self._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        except sqlite3.OperationalError as exc:
            log.debug("edge store checkpoint failed: %s", exc)

    def put(self, topic: str, payload: bytes, ts: float) -> bool:
        """Append one encoded message; False when the disk refused it (counted)."""
        with self._lock:
            ok = self._write(
                "INSERT INTO messages (ts, stored_at, topic, payload) VALUES (?, ?, ?, ?)",
                (float(ts), self._clock(), topic, sqlite3.Binary(payload)),
                len(payload),
            )
            self._maybe_evict()
            return ok

    def put_snapshot(self, jpeg: bytes, ts: float) -> bool:
        """Store one JPEG snapshot taken at ``ts``."""
        with self._lock:
            ok = self._write(
                "INSERT INTO snapshots (ts, stored_at, jpeg) VALUES (?, ?, ?)",
                (float(ts), self._clock(), sqlite3.Binary(jpeg)),
                len(jpeg),
            )
            self._maybe_evict()
            return ok

    def set_value(self, key: str, value: bytes) -> None:
        """Persist a small value (e.g. the latest calibration) across restarts."""
        with self._lock:
            self._db.execute(
                "INSERT INTO kv (key, value) VALUES (?, ?) "
                "ON CONFLICT(key) DO UPDATE SET value = excluded.value",
                (key, sqlite3.Binary(value)),
            )

    def get_value(self, key: str) -> bytes | None:
        with self._lock:
            row = self._db.execute("SELECT value FROM kv WHERE key = ?", (key,)).fetchone()
        return bytes(row[0]) if row else None

    # --- eviction -----------------------------------------------------------------------
    def _disk_shortfall(self) -> int:
        """Bytes to free to get back to ``min_free_bytes`` free (0: enough room)."""
        now = time.monotonic()
        if now - self._last_disk_check < self._disk_check_s:
            return 0
        self._last_disk_check = now
        try:
            free = int(self._disk_free())
        except OSError:
            return 0
        return max(0, self.min_free_bytes - free)

    def _maybe_evict(self) -> None:
        short = self._disk_shortfall()
        if short:
            self.stats.low_disk_evictions += 1
            log.warning("edge store: disk nearly full, evicting %d bytes of the oldest rows",
                        short)
            self._evict(free_bytes=short)
            self._checkpoint()
        elif self._bytes > self.max_bytes:
            self._evict()
        else:
            cutoff = self._clock() - self.retention_s
            row = self._db.execute("SELECT MIN(stored_at) FROM messages").fetchone()
            if row[0] is not None and row[0] < cutoff:
                self._evict()

    def _evict(self, force_fraction: float = 0.0, free_bytes: int = 0) -> None:
        """Drop rows stored longer than retention, then oldest rows until under ``max_bytes``."""
        cutoff = self._clock() - self.retention_s
        try:
            for table in ("messages", "snapshots"):
                unsent = self._db.execute(
                    f"SELECT COUNT(*) FROM {table} WHERE stored_at < ? AND acked = 0", (cutoff,)
                ).fetchone()[0]
                cur = self._db.execute(f"DELETE FROM {table} WHERE stored_at < ?", (cutoff,))
                self.stats.evicted += cur.rowcount
                if table == "messages":
                    self.stats.evicted_unsent += unsent
            self._bytes = self._count_bytes()
            # Forced (the disk refused a write): get a fraction under the bound.
            target = self.max_bytes * (1.0 - force_fraction) if force_fraction else self.max_bytes
            if free_bytes:
                target = min(target, max(0, self._bytes - free_bytes))
            while self._bytes > target:
                # Oldest rows first, acknowledged or not: the bound is a promise to the disk.
                # Snapshots (large, least needed) go before messages; only as many rows as
                # it takes to get under the bound.
                snap = self._db.execute(
                    "SELECT id, LENGTH(jpeg), acked FROM snapshots ORDER BY id LIMIT 16"
                ).fetchall()
                rows = snap or self._db.execute(
                    "SELECT id, LENGTH(payload), acked FROM messages ORDER BY id LIMIT 256"
                ).fetchall()
                if not rows:
                    break
                table = "snapshots" if snap else "messages"
                need = self._bytes - target
                freed = n = unsent = 0
                last_id = rows[0][0]
                for rid, size, acked in rows:
                    freed += int(size)
                    n += 1
                    unsent += not acked
                    last_id = rid
                    if freed >= need:
                        break
                self._db.execute(f"DELETE FROM {table} WHERE id <= ?", (last_id,))
                self._bytes -= freed
                self.stats.evicted += n
                if table == "messages":
                    self.stats.evicted_unsent += unsent
        except sqlite3.OperationalError as exc:
            log.error("edge store eviction failed: %s", exc)

    # --- back-haul ----------------------------------------------------------------------
    def pending(self, limit: int = 500) -> list[StoredMessage]:
        """Oldest unacknowledged messages, at most ``limit``."""
        with self._lock:
            rows = self._db.execute(
                "SELECT id, ts, topic, payload FROM messages WHERE acked = 0 ORDER BY id LIMIT ?",
                (int(limit),),
            ).fetchall()
        return [StoredMessage(int(r[0]), float(r[1]), str(r[2]), bytes(r[3])) for r in rows]

    def pending_count(self) -> int:
        with self._lock:
            return int(
                self._db.execute("SELECT COUNT(*) FROM messages WHERE acked = 0").fetchone()[0]
            )

    def ack(self, ids: Sequence[int]) -> None:
        """Mark messages as delivered (the server confirmed them)."""
        if not ids:
            return
        with self._lock:
            self._db.executemany(
                "UPDATE messages SET acked = 1 WHERE id = ?", [(int(i),) for i in ids]
            )
            self.stats.acked += len(ids)

    def pending_snapshots(self, limit: int = 16) -> list[tuple[int, float, bytes]]:
        """Oldest snapshots not yet uploaded: (id, ts, jpeg)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT id, ts, jpeg FROM snapshots WHERE acked = 0 ORDER BY id LIMIT ?",
                (int(limit),),
            ).fetchall()
        return [(int(r[0]), float(r[1]), bytes(r[2])) for r in rows]

    def ack_snapshots(self, ids: Sequence[int]) -> None:
        """Mark snapshots as uploaded."""
        if not ids:
            return
        with self._lock:
            self._db.executemany(
                "UPDATE snapshots SET acked = 1 WHERE id = ?", [(int(i),) for i in ids]
            )

    def snapshots_between(self, start: float, end: float) -> list[tuple[float, bytes]]:
        with self._lock:
            rows = self._db.execute(
                "SELECT ts, jpeg FROM snapshots WHERE ts >= ? AND ts < ? ORDER BY ts",
                (start, end),
            ).fetchall()
        return [(float(r[0]), bytes(r[1])) for r in rows]

    @property
    def size_bytes(self) -> int:
        return self._bytes

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> EdgeStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
