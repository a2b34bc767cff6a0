"""POST /api/v1/ingest and /images: write tokens, duplicates, 422 reasons."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from rsu import messages as m
from server.service import BackOffice
from tests.server.api.conftest import WRITE, H, objects


def test_http_ingest_needs_a_token(backoffice: BackOffice, client: TestClient) -> None:
    body = m.encode(objects(0, 2))
    assert client.post("/api/v1/ingest", content=body).status_code == 401
    assert (
        client.post(
            "/api/v1/ingest", content=body, headers={"Authorization": "Bearer nope"}
        ).status_code
        == 401
    )
    r = client.post("/api/v1/ingest", content=body, headers=WRITE)
    assert r.status_code == 200 and r.json()["accepted"]
    assert client.post("/api/v1/ingest", content=body, headers=WRITE).json()["verdict"] == (
        "duplicate"
    )
    cbor = m.encode(objects(1, 2), "cbor")
    assert client.post("/api/v1/ingest", content=cbor, headers=WRITE).json()["accepted"]
    bad = client.post("/api/v1/ingest", content=b'{"type":"objects"}', headers=WRITE)
    assert bad.status_code == 422 and bad.json()["detail"]["reason"] == "missing_field"
    img = client.post(
        "/api/v1/images/rsu-1", params={"ts": H + 1.5}, content=b"\xff\xd8abc", headers=WRITE
    )
    assert img.status_code == 200, img.text
    assert (
        client.post(
            "/api/v1/images/rsu-1", params={"ts": H}, content=b"GIF89a", headers=WRITE
        ).status_code
        == 422
    )
    assert backoffice.pipeline.by_transport["http"] == 2


def test_writes_disabled_without_tokens(tmp_path: Path) -> None:
    from tests.server.conftest import make_config

    with BackOffice(make_config(tmp_path)) as bo:
        r = TestClient(bo.app).post("/api/v1/ingest", content=b"{}")
        assert r.status_code == 403 and "write_tokens" in r.json()["detail"]


def test_read_tokens(tmp_path: Path) -> None:
    from tests.server.conftest import make_config

    with BackOffice(make_config(tmp_path, auth={"read_tokens": ["r"]})) as bo:
        c = TestClient(bo.app)
        assert c.get("/api/v1/rsus").status_code == 401
        assert c.get("/api/v1/rsus", headers={"Authorization": "Bearer r"}).status_code == 200
