"""The dashboard in real headless Chromium: it loads and shows positions from a test feed.

Needs the Debian ``chromium`` package (``apt-get install -y chromium``); skipped without it.
Set ``RSU_DASHBOARD_SCREENSHOT=docs/dashboard.png`` to also keep the screenshot.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from rsu import messages as m
from server.service import BackOffice
from tests.server.conftest import make_config

pytestmark = pytest.mark.network

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def chromium(url: str, profile: Path, *extra: str) -> subprocess.CompletedProcess:
    assert CHROMIUM is not None
    cmd = [
        CHROMIUM,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--disable-dev-shm-usage",
        f"--user-data-dir={profile}",
        "--window-size=1280,1000",
        "--virtual-time-budget=8000",
        *extra,
        url,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def feed(bo: BackOffice) -> None:
    now = time.time()
    objs = [
        m.ObjectRecord(
            id=i,
            cls="car" if i != 4 else "truck",
            conf=0.9,
            x_m=-6.0 + 3 * i,
            y_m=10.0 + 7 * i,
            heading_deg=(15.0 * i) % 360,
            speed_mps=8.0 + i,
            length_m=4.5,
            width_m=1.8,
            height_m=1.5,
        )
        for i in range(1, 6)
    ]
    msgs: list[m.Message] = [
        m.CalibrationMessage(
            rsu_id="dash-1",
            seq=0,
            ts=now - 30,
            calib_version=3,
            f_px=905.0,
            camera_height_m=8.1,
            tilt_deg=17.5,
            roll_deg=0.4,
            n_vehicles=40,
            history=[{"n_vehicles": n, "f_px": 905 + 200 / n} for n in (1, 2, 5, 10, 20, 40)],
        ),
        m.ObjectsMessage(
            rsu_id="dash-1", seq=0, ts=now - 1, frame=100, calib_version=3, objects=objs
        ),
        m.WarningsMessage(
            rsu_id="dash-1",
            seq=0,
            ts=now - 1,
            warnings=[
                m.WarningRecord(
                    kind="ttc",
                    severity="critical",
                    objects=[2, 3],
                    ttc_s=1.4,
                    valid_until=now + 3600,
                ),
            ],
        ),
        m.ObjectsMessage(rsu_id="dash-2", seq=0, ts=now - 1, frame=7, objects=objs[:2]),
    ]
    for msg in msgs:
        assert bo.pipeline.handle_payload(m.encode(msg)).accepted


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (apt-get install -y chromium)")
def test_dashboard_shows_positions_in_chromium(tmp_path: Path) -> None:
    with BackOffice(make_config(tmp_path)) as bo:
        port = bo.start_http()
        feed(bo)
        url = f"http://127.0.0.1:{port}/"
        r = chromium(url, tmp_path / "profile", "--dump-dom")
        assert r.returncode == 0, r.stderr[-2000:]
        dom = r.stdout
        assert 'data-ready="1"' in dom, dom[:3000]
        # Both RSU cards, five vehicles on dash-1's plot, the two in the warning in red.
        for rsu in ("dash-1", "dash-2"):
            assert f'data-rsu-id="{rsu}"' in dom
        card = dom[dom.index('<article class="card" data-rsu-id="dash-1"') :]
        card = card[: card.index("</article>")]
        circles = re.findall(r'<circle class="(vehicle[^"]*)"[^>]*data-object-id="(\d+)"', card)
        assert sorted(int(i) for _, i in circles) == [1, 2, 3, 4, 5]
        assert {int(i) for c, i in circles if "warned" in c} == {2, 3}
        assert "calibration v3: f = 905.0 px" in card
        assert card.count('class="curve-point"') == 6
        assert re.search(r'<tr class="warning-row critical">.*?ttc', dom)
        shot = Path(os.environ.get("RSU_DASHBOARD_SCREENSHOT", tmp_path / "dashboard.png"))
        shot.parent.mkdir(parents=True, exist_ok=True)
        r = chromium(url, tmp_path / "profile2", f"--screenshot={shot.resolve()}")
        assert r.returncode == 0, r.stderr[-2000:]
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
