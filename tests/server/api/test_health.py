"""GET /api/v1/healthz, GET /metrics, the dashboard page and the OpenAPI schema."""

from __future__ import annotations

import json

from fastapi.testclient import TestClient

from server.service import BackOffice
from tests.server.api.conftest import feed, objects


def test_health_metrics_and_dashboard(backoffice: BackOffice, client: TestClient) -> None:
    feed(backoffice, objects(0, 2))
    backoffice.pipeline.handle_payload(b"junk")
    assert client.get("/api/v1/healthz").json()["status"] == "ok"
    text = client.get("/metrics").text
    assert 'rsu_server_messages_accepted_total{type="objects"} 1' in text
    assert 'rsu_server_messages_rejected_total{reason="bad_encoding"} 1' in text
    assert 'rsu_server_records_total{table="objects"} 2' in text
    page = client.get("/")
    assert page.status_code == 200 and "<svg" in page.text
    assert "http://" not in page.text and "https://" not in page.text  # no CDN
    assert client.get("/static/app.js").status_code == 200
    schema = client.get("/openapi.json").json()
    assert "/api/v1/objects" in schema["paths"] and "/api/v1/archive" in schema["paths"]
    json.dumps(schema)
