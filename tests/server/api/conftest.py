"""Helpers of the REST API tests: a TestClient on the backoffice fixture, message makers."""

from __future__ import annotations

import time

import pytest
from fastapi.testclient import TestClient

from rsu import messages as m
from server.service import BackOffice

NOW = time.time()
H = int(NOW // 3600) * 3600  # the current hour
WRITE = {"Authorization": "Bearer w-token"}


def objects(seq: int, n: int, rsu_id: str = "rsu-1", ts: float | None = None):
    return m.ObjectsMessage(
        rsu_id=rsu_id,
        seq=seq,
        ts=(H + 1 + seq * 0.01) if ts is None else ts,
        frame=seq,
        objects=[
            m.ObjectRecord(
                id=k,
                cls="truck" if k == 0 else "car",
                conf=0.7,
                x_m=float(k),
                y_m=float(seq),
                lat=47.0 + k * 0.001,
                lon=8.0 + k * 0.001,
            )
            for k in range(n)
        ],
    )


@pytest.fixture
def client(backoffice: BackOffice) -> TestClient:
    return TestClient(backoffice.app)


def feed(bo: BackOffice, *msgs: m.Message) -> None:
    for msg in msgs:
        out = bo.pipeline.handle_payload(m.encode(msg))
        assert out.accepted, out
