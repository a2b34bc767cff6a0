"""GET /api/v1/archive: listing, download, and path traversal refused."""

from __future__ import annotations

import os
from pathlib import Path

from fastapi.testclient import TestClient

from server.service import BackOffice
from tests.server.api.conftest import feed, objects


def test_archive_listing_and_download(backoffice: BackOffice, client: TestClient) -> None:
    feed(backoffice, objects(0, 3))
    backoffice.writer.flush()
    files = client.get("/api/v1/archive", params={"rsu_id": "rsu-1"}).json()["files"]
    assert len(files) == 1
    rel = files[0]["path"]
    _, date, name = rel.split("/")
    r = client.get(f"/api/v1/archive/rsu-1/{date}/{name}")
    assert r.status_code == 200
    assert r.text == (backoffice.writer.root / rel).read_text()
    assert files[0]["bytes"] == len(r.content)


def test_download_refuses_path_traversal(
    backoffice: BackOffice, client: TestClient, tmp_path: Path
) -> None:
    secret = tmp_path / "secret.csv"
    secret.write_text("top secret\n")
    feed(backoffice, objects(0, 1))
    backoffice.writer.flush()
    day = next((backoffice.writer.root / "rsu-1").iterdir())
    # A symlink planted inside the archive that points outside it, named as an hour file
    # of that day the feed did not write (the feed's own hour is the current one).
    taken = {p.name for p in day.iterdir()}
    planted = next(f"{h:02d}.csv" for h in range(24) if f"{h:02d}.csv" not in taken)
    os.symlink(secret, day / planted)
    os.symlink(tmp_path, backoffice.writer.root / "evil")
    attempts = [
        "/api/v1/archive/rsu-1/../../secret.csv",
        "/api/v1/archive/..%2F..%2F/2025-01-01/10.csv",
        "/api/v1/archive/rsu-1/2025-01-01/..%2F..%2F..%2Fsecret.csv",
        "/api/v1/archive/rsu-1/%2E%2E/%2E%2E",
        f"/api/v1/archive/rsu-1/{day.name}/..%2f..%2f..%2fsecret.csv",
        f"/api/v1/archive/rsu-1/{day.name}/{planted}",
        "/api/v1/archive/evil/secret.csv/10.csv",
        f"/api/v1/archive/rsu-1/{day.name}/images/..%2F..%2F..%2F..%2Fsecret.csv",
        "/api/v1/archive/rsu-1/2025-01-01/%00.csv",
        "/static/../../secret.csv",
        "/static/%2e%2e/%2e%2e/%2e%2e/secret.csv",
    ]
    for url in attempts:
        r = client.get(url)
        assert r.status_code in (404, 422), (url, r.status_code)
        assert "top secret" not in r.text, url
