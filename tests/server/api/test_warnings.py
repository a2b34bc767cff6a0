"""GET /api/v1/warnings: kind filter and ids as JSON lists."""

from __future__ import annotations

from fastapi.testclient import TestClient

from rsu import messages as m
from server.service import BackOffice
from tests.server.api.conftest import H, feed


def test_warnings_query(backoffice: BackOffice, client: TestClient) -> None:
    feed(
        backoffice,
        m.WarningsMessage(
            rsu_id="rsu-1",
            seq=0,
            ts=H + 5,
            warnings=[
                m.WarningRecord(kind="ttc", severity="critical", objects=[1, 2], ttc_s=1.25),
                m.WarningRecord(kind="speeding", severity="warning", objects=[3]),
            ],
        ),
    )
    doc = client.get(
        "/api/v1/warnings", params={"rsu_id": "rsu-1", "start": H, "end": H + 60, "kind": "ttc"}
    ).json()
    assert doc["count"] == 1
    assert doc["rows"][0]["objects"] == [1, 2] and doc["rows"][0]["ttc_s"] == 1.25
