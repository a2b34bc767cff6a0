"""Store-and-forward back-haul against the real back office on 127.0.0.1."""

from __future__ import annotations

import socket
import time

import cv2
import numpy as np
import pytest

from rsu.backhaul import HttpBackhaul
from rsu.messages import ObjectsMessage, encode
from rsu.store import EdgeStore

TOKEN = "test-token"
TS0 = 1_797_000_000.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def objects(seq: int) -> ObjectsMessage:
    return ObjectsMessage.model_validate({
        "type": "objects", "rsu_id": "rsu-bh", "seq": seq, "ts": TS0 + seq * 0.1,
        "frame": seq, "objects": [{"id": 1, "class": "car", "conf": 0.9, "x_m": 1.0,
                                   "y_m": float(seq)}],
    })


def office(tmp_path, port):
    from server.config import ServerConfig
    from server.service import BackOffice

    cfg = ServerConfig.model_validate({
        "archive": {"path": str(tmp_path / "archive")},
        "udp": {"enabled": False},
        "http": {"host": "127.0.0.1", "port": port},
        "auth": {"write_tokens": [TOKEN]},
    })
    return BackOffice(cfg, clock=lambda: TS0 + 60)


@pytest.mark.network
def test_nothing_lost_while_server_is_down(tmp_path) -> None:
    port = free_port()
    store = EdgeStore(tmp_path / "edge.db")
    for i in range(50):
        store.put("objects", encode(objects(i)), TS0 + i * 0.1)
    _, jpg = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    store.put_snapshot(jpg.tobytes(), TS0 + 1.0)
    bh = HttpBackhaul(store, f"http://127.0.0.1:{port}", rsu_id="rsu-bh", token=TOKEN,
                      retry_s=0.1, timeout_s=2.0)
    with pytest.raises(OSError):
        bh.send_pending()  # nobody listening
    assert store.pending_count() == 50 and bh.stats.failures == 1
    with office(tmp_path, port) as bo:
        bo.start_http()
        bh.start()
        # one message is resent on purpose: the server must drop it as a duplicate
        store.put("objects", encode(objects(7)), TS0 + 0.7)
        assert bh.flush(20.0)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and bh.stats.snapshots == 0:
            time.sleep(0.05)
        bh.close()
        rows = bo.writer.root / "rsu-bh"
    csvs = list(rows.rglob("*.csv"))
    lines = [ln for f in csvs for ln in f.read_text().splitlines()[1:] if ln and
             "warnings" not in f.name]
    assert len(lines) == 50  # every record exactly once
    assert bh.stats.sent == 50 and bh.stats.duplicates == 1
    assert list(rows.rglob("images/*.jpg")), "snapshot not uploaded"
    store.close()


def test_bad_url_is_named(tmp_path) -> None:
    from rsu.errors import ConfigError

    with EdgeStore(tmp_path / "e.db") as st, pytest.raises(ConfigError, match=r"backhaul\.url"):
        HttpBackhaul(st, "ftp://x")
