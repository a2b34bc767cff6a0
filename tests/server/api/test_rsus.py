"""GET /api/v1/rsus and /rsus/{id}/live; GET /api/v1/calibration."""

from __future__ import annotations

from fastapi.testclient import TestClient

from rsu import messages as m
from server.service import BackOffice
from tests.server.api.conftest import H, feed, objects


def test_rsus_calibration_and_live(backoffice: BackOffice, client: TestClient) -> None:
    assert client.get("/api/v1/calibration", params={"rsu_id": "rsu-1"}).status_code == 404
    feed(
        backoffice,
        objects(0, 3),
        objects(2, 3),
        m.CalibrationMessage(
            rsu_id="rsu-1",
            seq=0,
            ts=H,
            calib_version=7,
            f_px=850.0,
            history=[{"n_vehicles": 1, "f_px": 800.0}],
        ),
    )
    rsus = client.get("/api/v1/rsus").json()["rsus"]
    assert rsus[0]["rsu_id"] == "rsu-1" and rsus[0]["calib_version"] == 7
    assert rsus[0]["loss"]["gaps"] == 1 and rsus[0]["messages"]["objects"] == 2
    cal = client.get("/api/v1/calibration", params={"rsu_id": "rsu-1"}).json()
    assert cal["latest"]["f_px"] == 850.0 and cal["versions"] == 1
    live = client.get("/api/v1/rsus/rsu-1/live").json()
    assert len(live["objects"]["objects"]) == 3 and live["objects"]["seq"] == 2
    assert client.get("/api/v1/rsus/nobody/live").status_code == 404
