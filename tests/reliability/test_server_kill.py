"""Fault: the back office is killed with SIGKILL at random moments during a stream and
restarted. The edge's store-and-forward (EdgeStore + HttpBackhaul) resends whatever was
not acknowledged; the archive must end up holding every record sent exactly once, with
no torn or duplicated row."""

from __future__ import annotations

import random
import threading
import time
from pathlib import Path

import pytest

from rsu.backhaul import HttpBackhaul
from rsu.messages import encode
from rsu.store import EdgeStore

from .conftest import TOKEN, ServerProcess, archive_rows, free_port, objects_msg

PER_MESSAGE = 10


def run_stream(tmp_path: Path, n_messages: int, kills: int, seed: int, duration_s: float) -> dict:
    """Stream ``n_messages`` x 10 records over about ``duration_s`` through the edge store
    to a server that is killed ``kills`` times at random moments of the stream; returns the
    figures."""
    rng = random.Random(seed)
    srv = ServerProcess(tmp_path / "archive", free_port())
    srv.start()
    store = EdgeStore(tmp_path / "edge.db")
    bh = HttpBackhaul(store, srv.url, token=TOKEN, batch=200, retry_s=0.1, timeout_s=2.0)
    ts0 = time.time() - 1800.0
    done = threading.Event()
    progress = [0]

    def produce() -> None:
        for seq in range(n_messages):
            progress[0] = seq
            store.put(
                "objects", encode(objects_msg(seq, ts0 + seq * 0.01, PER_MESSAGE)), ts0 + seq * 0.01
            )
            if seq % 50 == 49:
                bh.notify()
                time.sleep(duration_s * 50 / n_messages)
        done.set()

    t_start = time.monotonic()
    bh.start()
    producer = threading.Thread(target=produce, daemon=True)
    producer.start()
    outages: list[float] = []
    mid_stream = 0
    try:
        span = n_messages / (kills + 1)
        for k in range(kills):
            # A random moment while records are flowing: around the (k+1)-th of kills+1
            # even steps of the stream, jittered, so that every kill lands mid-stream
            # however fast or slow the machine is.
            target = int(span * (k + 1) + rng.uniform(-span / 4, span / 4))
            while progress[0] < target and not done.is_set():
                time.sleep(0.01)
            mid_stream += not done.is_set() and store.pending_count() > 0
            srv.kill()
            down = time.monotonic()
            time.sleep(rng.uniform(0.0, 0.5))
            srv.start()
            outages.append(time.monotonic() - down)
        producer.join(120)
        assert done.is_set(), "producer stuck"
        assert bh.flush(120.0), f"back-haul did not catch up: {store.pending_count()} left"
        elapsed = time.monotonic() - t_start
    finally:
        bh.close()
        rc = srv.stop()
        store.close()
    assert rc == 0
    log = srv.log.read_text(errors="replace")
    return {
        "rows": archive_rows(srv.archive),
        "elapsed_s": elapsed,
        "starts": srv.starts,
        "kills_mid_stream": mid_stream,
        "outage_max_s": max(outages, default=0.0),
        "duplicates": bh.stats.duplicates,
        "failures": bh.stats.failures,
        "torn_truncated": log.count("truncated a torn last row"),
    }


def check_exact(rows: list[list[str]], n_messages: int) -> None:
    keys = [(int(c[2]), int(c[4])) for c in rows]
    expected = {(s, i) for s in range(n_messages) for i in range(PER_MESSAGE)}
    assert len(keys) == len(set(keys)), f"{len(keys) - len(set(keys))} duplicated rows"
    assert set(keys) == expected, f"{len(expected - set(keys))} records missing"


@pytest.mark.network
def test_one_kill_during_a_short_stream_loses_and_duplicates_nothing(tmp_path) -> None:
    fig = run_stream(tmp_path, n_messages=600, kills=1, seed=1, duration_s=2.0)
    check_exact(fig["rows"], 600)
    assert fig["starts"] == 2 and fig["kills_mid_stream"] == 1


@pytest.mark.slow
@pytest.mark.network
def test_random_kills_during_a_50k_record_stream(tmp_path) -> None:
    n = 5000  # x 10 records = 50,000
    fig = run_stream(tmp_path, n_messages=n, kills=6, seed=8, duration_s=20.0)
    check_exact(fig["rows"], n)
    assert len(fig["rows"]) == 50_000
    assert fig["starts"] == 7 and fig["kills_mid_stream"] == 6
    fig.pop("rows")
    print(f"\nkill -9 x6 during 50k records: {fig}")
