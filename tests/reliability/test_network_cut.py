"""Fault: the link between edge and back office is cut (the server is stopped) for a while
and restored. Nothing may be lost, the back-haul must catch up, and the live warnings to
vehicles (UDP broadcast from the unit, independent of the back office) must keep flowing."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import pytest

from rsu.backhaul import HttpBackhaul
from rsu.messages import decode, encode
from rsu.store import EdgeStore
from rsu.transports import PublishQueue, UdpPublisher

from .conftest import (
    TOKEN,
    archive_rows,
    free_port,
    make_office,
    objects_msg,
    wait_until,
    warnings_msg,
)


class Vehicle:
    """A UDP receiver standing in for a vehicle listening to the unit's broadcast."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.received: list[tuple[float, str, int]] = []  # (arrival, type, seq)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            msg = decode(data)
            self.received.append((time.monotonic(), msg.type, msg.seq))

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.sock.close()


def run_cut(tmp_path: Path, before: int, outage_s: float, rate_hz: float) -> dict:
    port = free_port()
    archive = tmp_path / "archive"
    store = EdgeStore(tmp_path / "edge.db")
    vehicle = Vehicle()
    live = PublishQueue([UdpPublisher([("127.0.0.1", vehicle.port)])])
    bh = HttpBackhaul(store, f"http://127.0.0.1:{port}", token=TOKEN, retry_s=0.2, timeout_s=1.0)
    ts0 = time.time() - 3600.0
    seq = 0

    def frame() -> None:
        nonlocal seq
        ts = ts0 + seq * 0.05
        obj, warn = objects_msg(seq, ts, 5), warnings_msg(seq, ts)
        for m in (obj, warn):
            live.put(m)  # to vehicles, never waits on the back office
            store.put(m.type, encode(m), ts)
        bh.notify()
        seq += 1

    office = make_office(archive, port)
    office.start()
    office.start_http()
    bh.start()
    try:
        for _ in range(before):
            frame()
            time.sleep(1.0 / rate_hz)
        assert bh.flush(20.0)
        office.stop()  # the cut
        cut_at, first_in_cut = time.monotonic(), seq
        while time.monotonic() - cut_at < outage_s:
            frame()
            time.sleep(1.0 / rate_hz)
        in_cut = seq - first_in_cut
        assert live.flush(5.0)
        # every warning published during the cut reached the vehicle
        time.sleep(0.2)
        warn_seen = {s for _, t, s in vehicle.received if t == "warnings"}
        warnings_during_cut = sum(1 for s in range(first_in_cut, seq) if s in warn_seen)
        pending_at_restore = store.pending_count()
        office = make_office(archive, port)  # restore
        office.start()
        office.start_http()
        restored = time.monotonic()
        assert bh.flush(60.0), f"{store.pending_count()} messages still pending"
        catch_up_s = time.monotonic() - restored
        assert wait_until(lambda: office.pipeline.records.get("objects", 0) > 0, 5.0)
    finally:
        bh.close()
        live.close()
        vehicle.close()
        office.stop()
        store.close()
    return {
        "rows": archive_rows(archive),
        "messages": seq,
        "in_cut": in_cut,
        "warnings_during_cut": warnings_during_cut,
        "pending_at_restore": pending_at_restore,
        "catch_up_s": catch_up_s,
        "failures": bh.stats.failures,
        "dropped_live": live.stats.dropped,
    }


def check(fig: dict) -> None:
    keys = [(int(c[2]), int(c[4])) for c in fig["rows"]]
    assert len(keys) == len(set(keys))
    assert set(keys) == {(s, i) for s in range(fig["messages"]) for i in range(5)}
    # both message types of every frame in the cut waited in the store
    assert fig["pending_at_restore"] == 2 * fig["in_cut"]
    assert fig["in_cut"] > 0 and fig["failures"] > 0
    # the vehicle kept receiving every warning while the back office was away
    assert fig["warnings_during_cut"] == fig["in_cut"]
    assert fig["dropped_live"] == 0


@pytest.mark.network
def test_a_short_cut_loses_nothing_and_vehicles_keep_receiving(tmp_path) -> None:
    check(run_cut(tmp_path, before=20, outage_s=2.0, rate_hz=50.0))


@pytest.mark.slow
@pytest.mark.network
def test_a_one_minute_cut_catches_up(tmp_path) -> None:
    fig = run_cut(tmp_path, before=100, outage_s=60.0, rate_hz=20.0)
    check(fig)
    fig.pop("rows")
    print(f"\nnetwork cut 60 s: {fig}")
