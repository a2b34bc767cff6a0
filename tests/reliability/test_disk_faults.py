"""Fault: the disk fills up or refuses writes.

* Edge: the ring buffer (:class:`rsu.store.EdgeStore`) bounded by a tiny ``max_bytes``
  evicts the oldest rows and keeps every write; under a real "file too large" limit
  (RLIMIT_FSIZE in a child process, which works even as root) it keeps running.
* Server: with the archive's disk full (ENOSPC injected into the archive's file opens),
  ingest answers 503 so the edge keeps its messages, ``/api/v1/healthz`` reports the
  condition, reads keep working, no torn row is left, and once space is back the
  back-haul catches up with nothing lost. The slow variant runs ``rsu-server`` under a
  real RLIMIT_FSIZE.
"""

from __future__ import annotations

import errno
import json
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

import server.archive
from rsu.backhaul import HttpBackhaul
from rsu.messages import encode
from rsu.store import EdgeStore

from .conftest import (
    RSU,
    TOKEN,
    ServerProcess,
    archive_rows,
    free_port,
    make_office,
    objects_msg,
    wait_until,
)


def test_edge_ring_buffer_evicts_oldest_under_a_tiny_bound(tmp_path) -> None:
    payload_len = len(encode(objects_msg(0, 1.8e9, 3)))
    bound = 50 * payload_len
    with EdgeStore(tmp_path / "edge.db", max_bytes=bound) as store:
        for seq in range(2000):
            assert store.put("objects", encode(objects_msg(seq, 1.8e9 + seq, 3)), 1.8e9 + seq)
            assert store.size_bytes <= bound
        kept = store.pending(10_000)
        st = store.stats
    assert st.written == 2000 and st.write_errors == 0
    assert st.evicted == 2000 - len(kept) and st.evicted_unsent == st.evicted
    # the newest messages survive, oldest first in the pending list
    assert kept[-1].ts == 1.8e9 + 1999
    assert [m.ts for m in kept] == sorted(m.ts for m in kept)
    assert 0 < len(kept) <= 50


def test_edge_store_evicts_oldest_when_the_disk_runs_low(tmp_path) -> None:
    # A simulated disk: 1.5 MB, of which the store must leave 1 MB free -> ~50 rows fit.
    holder: dict = {}
    capacity = 1_500_000
    with EdgeStore(
        tmp_path / "edge.db",
        min_free_bytes=1_000_000,
        disk_free=lambda: capacity - holder["store"].size_bytes,
        disk_check_s=0.0,
    ) as store:
        holder["store"] = store
        for seq in range(200):
            assert store.put("objects", bytes(10_000) + str(seq).encode(), float(seq))
            assert capacity - store.size_bytes >= 1_000_000 - 10_010
        st = store.stats
        kept = store.pending(1000)
    assert st.low_disk_evictions > 0 and st.evicted == 200 - len(kept)
    assert st.write_errors == 0
    assert kept[-1].payload.endswith(b"199")  # the newest stays
    assert 40 <= len(kept) <= 51


EDGE_FULL = r"""
import json, resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
limit = int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
from rsu.store import EdgeStore
store = EdgeStore(sys.argv[1])
ok = 0
for i in range(800):
    ok += store.put("objects", bytes(400) + str(i).encode(), 1.8e9 + i)
print(json.dumps({"ok": ok, "write_errors": store.stats.write_errors}))
"""


def test_edge_store_survives_a_disk_that_is_completely_full(tmp_path) -> None:
    limit = 256 * 1024  # "disk": 256 KiB per file, far less than 800 x 400 B
    db = tmp_path / "edge.db"
    out = subprocess.run(
        [sys.executable, "-c", EDGE_FULL, str(db), str(limit)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]  # kept running, nothing raised
    fig = json.loads(out.stdout.strip().splitlines()[-1])
    assert fig["ok"] + fig["write_errors"] == 800 and fig["write_errors"] > 0
    # nothing it acknowledged was lost or corrupted: reopen with the disk freed
    with EdgeStore(db) as store:
        assert store.pending_count() == fig["ok"]
        assert store._db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert store.put("objects", b"after", 2e9)


class _Disk:
    """ENOSPC for every archive file opened for writing while ``full``."""

    def __init__(self) -> None:
        self.full = False
        self.refused = 0

    def open(self, file, mode="r", *args, **kwargs):
        fh = open(file, mode, *args, **kwargs)  # handed to the writer, closed by it
        if not any(c in mode for c in "wax+"):
            return fh
        disk = self

        class Full:
            def write(self, data):
                if disk.full:
                    disk.refused += 1
                    fh.write(data[: len(data) // 2])  # half a block reaches the disk
                    fh.flush()
                    raise OSError(errno.ENOSPC, "No space left on device")
                return fh.write(data)

            def __enter__(self):
                return self

            def __exit__(self, *exc):
                fh.close()

            def __getattr__(self, name):
                return getattr(fh, name)

        return Full()


@pytest.mark.network
def test_server_on_a_full_disk_refuses_reports_serves_reads_and_recovers(
    tmp_path, monkeypatch
) -> None:
    disk = _Disk()
    monkeypatch.setattr(server.archive, "open", disk.open, raising=False)
    port = free_port()
    archive = tmp_path / "archive"
    bo = make_office(archive, port)
    bo.start()
    bo.start_http()
    url = f"http://127.0.0.1:{port}"
    store = EdgeStore(tmp_path / "edge.db")
    bh = HttpBackhaul(store, url, token=TOKEN, retry_s=0.1, timeout_s=2.0)
    ts0 = time.time() - 600
    try:
        for seq in range(50):
            store.put("objects", encode(objects_msg(seq, ts0 + seq, 4)), ts0 + seq)
        assert bh.send_pending() == 50
        disk.full = True
        for seq in range(50, 150):
            store.put("objects", encode(objects_msg(seq, ts0 + seq, 4)), ts0 + seq)
        for _ in range(2):  # the first is stored but not yet on disk, the next refused
            with pytest.raises(OSError, match="503"):
                bh.send_pending()
        assert store.pending_count() >= 99  # kept on the edge for later
        health = httpx.get(url + "/api/v1/healthz").json()
        assert health["status"] == "degraded" and health["archive_writable"] is False
        assert "No space left" in health["archive_error"]
        # reads keep working while the disk is full
        r = httpx.get(url + "/api/v1/objects", params={"rsu_id": RSU, "limit": 10000})
        assert r.status_code == 200 and r.json()["count"] >= 50 * 4
        assert httpx.get(url + "/api/v1/rsus").status_code == 200
        # the refusals are counted by reason
        assert bo.pipeline.counters()["rejected"].get("archive_error", 0) >= 1
        bh.start()
        time.sleep(1.0)  # the back-haul retries against the full disk meanwhile
        disk.full = False  # space is back
        assert bh.flush(30.0), f"{store.pending_count()} still pending"
        assert wait_until(
            lambda: httpx.get(url + "/api/v1/healthz").json()["archive_writable"], 5.0
        )
    finally:
        bh.close()
        bo.stop()
        store.close()
    assert disk.refused >= 1
    keys = [(int(c[2]), int(c[4])) for c in archive_rows(archive)]  # no torn row
    assert len(keys) == len(set(keys)) == 150 * 4
    assert set(keys) == {(s, i) for s in range(150) for i in range(4)}


def _fsize_limit(limit: int):
    def pre() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of death
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return pre


@pytest.mark.slow
@pytest.mark.network
def test_rsu_server_under_a_real_file_size_limit(tmp_path) -> None:
    srv = ServerProcess(tmp_path / "archive", free_port(), preexec=_fsize_limit(40_000))
    srv.log = Path("/dev/null")  # the log must not count against the limit
    srv.start()
    store = EdgeStore(tmp_path / "edge.db")
    bh = HttpBackhaul(store, srv.url, token=TOKEN, retry_s=0.1, timeout_s=2.0)
    ts0 = time.time() - 600
    try:
        for seq in range(300):  # ~300 x 10 rows x ~110 B: far beyond 40 kB
            store.put("objects", encode(objects_msg(seq, ts0 + seq, 10)), ts0 + seq)
        with pytest.raises(OSError):
            while True:
                bh.send_pending()
        assert srv.healthy()
        health = srv.healthz()
        assert health["archive_writable"] is False and health["status"] == "degraded"
        r = httpx.get(srv.url + "/api/v1/objects", params={"rsu_id": RSU})
        assert r.status_code == 200
        srv.stop()
        srv.preexec = None  # restart with the disk freed
        srv.start()
        bh.start()
        assert bh.flush(60.0)
    finally:
        bh.close()
        srv.stop()
        store.close()
    keys = [(int(c[2]), int(c[4])) for c in archive_rows(srv.archive)]
    assert len(keys) == len(set(keys)) == 3000
