"""GET /api/v1/objects: paging with cursors, filters, layouts, 422 on bad parameters."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from server.service import BackOffice
from tests.server.api.conftest import H, feed, objects


def test_paging_returns_every_row_once(backoffice: BackOffice, client: TestClient) -> None:
    feed(backoffice, *(objects(s, 25) for s in range(100)))  # 2,500 rows
    params = {"rsu_id": "rsu-1", "start": H, "end": H + 3600, "limit": 1000}
    seen, cursor, pages = [], None, 0
    while True:
        r = client.get(
            "/api/v1/objects", params={**params, **({"cursor": cursor} if cursor else {})}
        )
        assert r.status_code == 200, r.text
        doc = r.json()
        seen += [(row["seq"], row["id"]) for row in doc["rows"]]
        pages += 1
        cursor = doc["next_cursor"]
        if cursor is None:
            break
    assert pages == 3
    assert len(seen) == 2500 and len(set(seen)) == 2500
    row = client.get("/api/v1/objects", params={**params, "limit": 1}).json()["rows"][0]
    assert set(row) == {
        "ts",
        "rsu_id",
        "seq",
        "frame",
        "id",
        "class",
        "conf",
        "x_m",
        "y_m",
        "lat",
        "lon",
        "heading_deg",
        "speed_mps",
        "accel_mps2",
        "length_m",
        "width_m",
        "height_m",
    }
    assert row["heading_deg"] is None and row["class"] == "truck"


def test_filters(backoffice: BackOffice, client: TestClient) -> None:
    feed(backoffice, *(objects(s, 4) for s in range(10)))
    base = {"rsu_id": "rsu-1", "start": H, "end": H + 3600}
    trucks = client.get("/api/v1/objects", params={**base, "class": "truck"}).json()
    assert trucks["count"] == 10 and {r["class"] for r in trucks["rows"]} == {"truck"}
    box = client.get("/api/v1/objects", params={**base, "bbox": "47.0005,8.0005,47.0015,8.0015"})
    assert {r["id"] for r in box.json()["rows"]} == {1}
    window = client.get("/api/v1/objects", params={**base, "start": H + 1.045, "end": H + 1.075})
    assert sorted({r["seq"] for r in window.json()["rows"]}) == [5, 6, 7]
    csv_text = client.get("/api/v1/objects", params={**base, "format": "csv", "limit": 3}).text
    assert csv_text.splitlines()[0].startswith("ts,rsu_id,seq,frame,id,class")
    assert len(csv_text.splitlines()) == 4


@pytest.mark.parametrize(
    "params",
    [
        {"limit": 0},
        {"limit": 10001},
        {"start": 100, "end": 50},
        {"start": "yesterday"},
        {"bbox": "1,2,3"},
        {"bbox": "50,8,40,9"},
        {"cursor": "!!!"},
        {"rsu_id": "a/b"},
        {"start": 0, "end": 40 * 86400},
    ],
)
def test_bad_parameters_are_422_with_reason(client: TestClient, params: dict) -> None:
    r = client.get("/api/v1/objects", params=params)
    assert r.status_code == 422, r.text
    assert r.json()["detail"]
