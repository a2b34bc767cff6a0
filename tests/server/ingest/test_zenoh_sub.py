"""Zenoh subscriber on rsu/**: a publisher session connects over tcp/127.0.0.1."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest

from rsu import messages as m
from server.ingest.zenoh_sub import zenoh_config
from server.service import BackOffice
from tests.server.conftest import make_config

zenoh = pytest.importorskip("zenoh")
pytestmark = pytest.mark.network


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_zenoh_samples_reach_the_archive(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = make_config(tmp_path, zenoh={"enabled": True, "mode": "peer", "listen": [endpoint]})
    with BackOffice(cfg) as bo:
        now = time.time()
        with zenoh.open(zenoh_config("peer", connect=[endpoint])) as session:
            good = m.ObjectsMessage(
                rsu_id="z-1",
                seq=0,
                ts=now,
                frame=1,
                objects=[m.ObjectRecord(id=1, cls="car", conf=0.9, x_m=1.0, y_m=2.0)],
            )
            warn = m.WarningsMessage(
                rsu_id="z-1",
                seq=0,
                ts=now,
                warnings=[m.WarningRecord(kind="pet", severity="warning", objects=[1], pet_s=0.8)],
            )
            deadline = time.monotonic() + 15
            # Publish until the subscriber (connected asynchronously) has it.
            while bo.pipeline.accepted["objects"] == 0 and time.monotonic() < deadline:
                session.put("rsu/z-1/objects", m.encode(good))
                time.sleep(0.1)
            session.put("rsu/z-1/warnings", m.encode(warn, "cbor"))
            session.put("rsu/z-2/objects", m.encode(good))  # key names another RSU
            session.put("rsu/z-1/status", b"not a message")
            while sum(bo.pipeline.rejected.values()) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            while bo.pipeline.accepted["warnings"] == 0 and time.monotonic() < deadline:
                time.sleep(0.05)
        assert bo.pipeline.accepted["objects"] == 1  # repeats were duplicates
        assert bo.pipeline.accepted["warnings"] == 1
        assert bo.pipeline.rejected["key_mismatch"] == 1
        assert bo.pipeline.rejected["bad_encoding"] == 1
        assert bo.pipeline.by_transport["zenoh"] == 2
