"""The UDP receiver on a real loopback socket: chunked JSON/CBOR, garbage, duplicates."""

from __future__ import annotations

import random
import socket
import time
from pathlib import Path

import pytest

from rsu import messages as m
from server.service import BackOffice
from tests.server.conftest import make_config

pytestmark = pytest.mark.network


def wait_for(cond, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not reached in time")
        time.sleep(0.02)


def test_udp_ingest_end_to_end(tmp_path: Path) -> None:
    cfg = make_config(tmp_path, udp={"enabled": True, "port": 0, "rcvbuf_bytes": 4 << 20})
    with BackOffice(cfg) as bo:
        assert bo.udp is not None and bo.udp.rcvbuf_bytes >= 65536
        addr = ("127.0.0.1", bo.udp.port)
        rng = random.Random(5)
        now = time.time()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for seq in range(200):
                msg = m.ObjectsMessage(
                    rsu_id="udp-1",
                    seq=seq,
                    ts=now - 1 + seq * 1e-3,
                    frame=seq,
                    objects=[
                        m.ObjectRecord(id=k, cls="car", conf=0.5, x_m=k, y_m=seq) for k in range(30)
                    ],
                )
                chunks = m.split_datagram(m.encode(msg, "cbor" if seq % 2 else "json"), 900, seq)
                rng.shuffle(chunks)
                for c in chunks:
                    s.sendto(c, addr)
                if seq % 10 == 0:
                    s.sendto(rng.randbytes(rng.randint(0, 1500)), addr)  # garbage
                    s.sendto(chunks[0], addr)  # a stray duplicate chunk
                if seq % 50 == 0:
                    for c in chunks:  # a whole resend: dropped as a duplicate
                        s.sendto(c, addr)
        wait_for(lambda: bo.pipeline.accepted["objects"] == 200)
        wait_for(lambda: bo.pipeline.duplicates >= 4)
        counters = bo.pipeline.counters()
        assert counters["streams"]["udp-1/objects"]["gaps"] == 0
        assert counters["records"]["objects"] == 200 * 30
        assert sum(counters["rejected"].values()) >= 1
        assert bo.udp._thread.is_alive()
    # After shutdown every row is on disk.
    files = (tmp_path / "archive" / "udp-1").glob("*/*.csv")
    rows = sum(len(p.read_text().splitlines()) - 1 for p in files)
    assert rows == 200 * 30
