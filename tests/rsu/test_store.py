"""Edge ring buffer: retention, size bound, store-and-forward, persistence, disk errors."""

from __future__ import annotations

import sqlite3

import pytest

from rsu.store import EdgeStore


class Clock:
    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_pending_ack_round_trip(tmp_path) -> None:
    with EdgeStore(tmp_path / "s.db") as st:
        for i in range(10):
            st.put("objects", f"m{i}".encode(), ts=1000.0 + i)
        first = st.pending(limit=4)
        assert [m.payload for m in first] == [b"m0", b"m1", b"m2", b"m3"]
        st.ack([m.id for m in first])
        rest = st.pending()
        assert [m.payload for m in rest] == [f"m{i}".encode() for i in range(4, 10)]
        assert st.pending_count() == 6


def test_unacked_survive_restart(tmp_path) -> None:
    path = tmp_path / "s.db"
    with EdgeStore(path) as st:
        st.put("objects", b"a", ts=1.0)
        st.put("objects", b"b", ts=2.0)
        st.ack([st.pending()[0].id])
        st.set_value("calibration", b'{"v": 3}')
    with EdgeStore(path) as st:
        assert [m.payload for m in st.pending()] == [b"b"]
        assert st.get_value("calibration") == b'{"v": 3}'


def test_retention_evicts_old_rows(tmp_path) -> None:
    clock = Clock(10_000.0)
    with EdgeStore(tmp_path / "s.db", retention_s=3600.0, clock=clock) as st:
        st.put("objects", b"old", ts=1.0)  # stored at 10 000 s
        clock.t = 12_000.0
        st.put("objects", b"new", ts=2.0)
        clock.t = 13_700.0  # "old" was stored 3 700 s ago: past the 1 h retention
        st.put("objects", b"newer", ts=3.0)
        assert [m.payload for m in st.pending()] == [b"new", b"newer"]
        assert st.stats.evicted == 1 and st.stats.evicted_unsent == 1


def test_size_bound_evicts_oldest(tmp_path) -> None:
    with EdgeStore(tmp_path / "s.db", max_bytes=10_000) as st:
        for i in range(100):
            st.put("objects", bytes([i % 256]) * 500, ts=float(i))
        st.put_snapshot(b"\xff" * 2000, ts=100.0)
        assert st.size_bytes <= 10_000
        remaining = st.pending(1000)
        assert remaining[-1].ts == 99.0  # newest kept
        assert remaining[0].ts > 0.0  # oldest gone
        assert st.stats.evicted > 0


def test_write_error_is_counted_not_raised(tmp_path) -> None:
    st = EdgeStore(tmp_path / "s.db")
    st.put("objects", b"ok", ts=1.0)

    class Broken:
        def __init__(self, real):
            self.real = real

        def execute(self, sql, *a):
            if sql.startswith("INSERT"):
                raise sqlite3.OperationalError("database or disk is full")
            return self.real.execute(sql, *a)

    st._db = Broken(st._db)
    assert st.put("objects", b"lost", ts=2.0) is False
    assert st.stats.write_errors == 1
    assert [m.payload for m in st.pending()] == [b"ok"]


def test_bad_bounds_rejected(tmp_path) -> None:
    with pytest.raises(ValueError, match="positive"):
        EdgeStore(tmp_path / "s.db", max_bytes=0)
