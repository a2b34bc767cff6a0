"""In-memory live state: what the dashboard and ``GET /rsus`` show without touching disk.

Per RSU: first/last seen (wall clock), the newest objects message, recent warnings, the
latest calibration and status, and message/record rates over a sliding window.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from rsu.messages import (
    CalibrationMessage,
    Message,
    ObjectsMessage,
    StatusMessage,
    WarningsMessage,
)

RATE_WINDOW_S = 60.0


@dataclass
class RsuLive:
    rsu_id: str
    first_seen: float | None = None
    last_seen: float | None = None
    last_ts: float | None = None
    messages: dict[str, int] = field(default_factory=dict)
    records: int = 0
    latest_objects: ObjectsMessage | None = None
    warnings: deque = field(default_factory=lambda: deque(maxlen=200))
    calibration: dict[str, Any] | None = None
    calibration_history: list[dict[str, Any]] = field(default_factory=list)
    status: dict[str, Any] | None = None
    # (wall second, messages, records) buckets for the rate estimate
    buckets: deque = field(default_factory=lambda: deque(maxlen=int(RATE_WINDOW_S) + 2))

    def rates(self, now: float) -> tuple[float, float]:
        """(messages/s, records/s) over the last :data:`RATE_WINDOW_S` seconds."""
        lo = now - RATE_WINDOW_S
        msgs = sum(b[1] for b in self.buckets if b[0] >= lo)
        recs = sum(b[2] for b in self.buckets if b[0] >= lo)
        if self.first_seen is None:
            return 0.0, 0.0
        span = max(1.0, min(RATE_WINDOW_S, now - self.first_seen))
        return msgs / span, recs / span


_HISTORY_KEYS = (
    "calib_version",
    "ts",
    "n_vehicles",
    "f_px",
    "camera_height_m",
    "tilt_deg",
    "roll_deg",
    "reprojection_rmse_px",
)


def _calibration_point(doc: dict[str, Any]) -> dict[str, Any]:
    return {k: doc.get(k) for k in _HISTORY_KEYS}


class LiveState:
    """Thread-safe store of the live view; ``clock`` is the wall clock (injectable)."""

    def __init__(self, clock: Callable[[], float] = time.time) -> None:
        self.clock = clock
        self._rsus: dict[str, RsuLive] = {}
        self._lock = threading.Lock()

    def _get(self, rsu_id: str) -> RsuLive:
        r = self._rsus.get(rsu_id)
        if r is None:
            r = self._rsus[rsu_id] = RsuLive(rsu_id)
        return r

    def known(self, rsu_id: str) -> None:
        """Register an RSU found in the archive at start (no live data yet)."""
        with self._lock:
            self._get(rsu_id)

    def load_calibration(self, rsu_id: str, docs: list[dict[str, Any]]) -> None:
        """Seed the calibration view from the archive's calibration.jsonl."""
        if not docs:
            return
        with self._lock:
            r = self._get(rsu_id)
            r.calibration = docs[-1]
            r.calibration_history = [_calibration_point(d) for d in docs]

    def update(self, msg: Message, n_records: int) -> None:
        now = self.clock()
        with self._lock:
            r = self._get(msg.rsu_id)
            if r.first_seen is None:
                r.first_seen = now
            r.last_seen = now
            r.last_ts = msg.ts if r.last_ts is None else max(r.last_ts, msg.ts)
            r.messages[msg.type] = r.messages.get(msg.type, 0) + 1
            r.records += n_records
            sec = float(int(now))
            if r.buckets and r.buckets[-1][0] == sec:
                b = r.buckets[-1]
                b[1] += 1
                b[2] += n_records
            else:
                r.buckets.append([sec, 1, n_records])
            if isinstance(msg, ObjectsMessage):
                # Kept as the model; turned into JSON only when someone asks (hot path).
                if r.latest_objects is None or msg.ts >= r.latest_objects.ts:
                    r.latest_objects = msg
            elif isinstance(msg, WarningsMessage):
                for w in msg.warnings:
                    d = w.model_dump(mode="json")
                    d["ts"] = msg.ts
                    d["seq"] = msg.seq
                    r.warnings.append(d)
            elif isinstance(msg, CalibrationMessage):
                doc = msg.model_dump(mode="json")
                r.calibration = doc
                r.calibration_history.append(_calibration_point(doc))
            elif isinstance(msg, StatusMessage):
                r.status = msg.model_dump(mode="json")

    def rsu_ids(self) -> list[str]:
        with self._lock:
            return sorted(self._rsus)

    def snapshot(self, rsu_id: str) -> dict[str, Any] | None:
        """Live view of one RSU (JSON-able), or None when unknown."""
        now = self.clock()
        with self._lock:
            r = self._rsus.get(rsu_id)
            if r is None:
                return None
            mps, rps = r.rates(now)
            cal = r.calibration
            return {
                "rsu_id": r.rsu_id,
                "first_seen": r.first_seen,
                "last_seen": r.last_seen,
                "last_ts": r.last_ts,
                "age_s": None if r.last_seen is None else round(now - r.last_seen, 3),
                "messages": dict(r.messages),
                "records": r.records,
                "message_rate_hz": round(mps, 3),
                "record_rate_hz": round(rps, 3),
                "calib_version": None if cal is None else cal.get("calib_version"),
                "status": r.status,
            }

    def live(self, rsu_id: str, max_warnings: int = 50) -> dict[str, Any] | None:
        """Newest objects, recent warnings and calibration of one RSU (dashboard feed)."""
        with self._lock:
            r = self._rsus.get(rsu_id)
            if r is None:
                return None
            return {
                "rsu_id": rsu_id,
                "objects": None
                if r.latest_objects is None
                else r.latest_objects.model_dump(mode="json", by_alias=True),
                "warnings": list(r.warnings)[-max_warnings:],
                "calibration": r.calibration,
                "calibration_history": list(r.calibration_history),
            }
