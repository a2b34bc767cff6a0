"""``rsu doctor``: problems are found and said in words; a healthy setup exits 0."""

from __future__ import annotations

import http.server
import json
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from rsu.cli import doctor
from rsu.cli.main import main

CHRONY_SYNCED = """\
Reference ID    : C0A80001 (192.168.0.1)
Stratum         : 2
Ref time (UTC)  : Sun Dec 13 10:00:00 2026
System time     : 0.000012500 seconds slow of NTP time
Last offset     : -0.000003000 seconds
Leap status     : Normal
"""
CHRONY_UNSYNCED = """\
Reference ID    : 00000000 ()
Stratum         : 0
System time     : 0.000000000 seconds fast of NTP time
Leap status     : Not synchronised
"""


def _free_port() -> int:
    """A port on 127.0.0.1 that nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _write_clip(path: Path, n: int = 5, size: tuple[int, int] = (160, 120)) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, size)
    assert w.isOpened(), "OpenCV cannot write an MJPG test clip here"
    for k in range(n):
        img = np.full((size[1], size[0], 3), 40, np.uint8)
        cv2.rectangle(img, (10 + 5 * k, 30), (50 + 5 * k, 60), (200, 200, 200), -1)
        w.write(img)
    w.release()
    return path


@pytest.fixture
def fake_chrony(monkeypatch: pytest.MonkeyPatch) -> None:
    """A synchronised chrony, so the result does not depend on this machine's clock."""
    monkeypatch.setattr(
        doctor, "_run_tool", lambda argv: CHRONY_SYNCED if argv[0] == "chronyc" else None
    )


@pytest.fixture
def health_server() -> Iterator[str]:
    """A stand-in back office on 127.0.0.1 answering /api/v1/healthz with status ok."""

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            ok = self.path == "/api/v1/healthz"
            body = json.dumps({"status": "ok"}).encode() if ok else b"{}"
            self.send_response(200 if ok else 404)
            self.send_header("Content-Type", "application/json")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}"
    srv.shutdown()
    srv.server_close()


def _config(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "rsu.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


@pytest.mark.network
def test_missing_video_and_unreachable_port_are_reported(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], fake_chrony: None
) -> None:
    port = _free_port()
    missing = tmp_path / "no-such-clip.avi"
    cfg = _config(
        tmp_path,
        {
            "source": {"uri": str(missing)},
            "keypoints": {"enabled": False},
            "zenoh": {"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"]},
            "storage": {"path": str(tmp_path / "store" / "edge.db"), "max_mb": 1},
        },
    )
    rc = main(["doctor", "--config", str(cfg), "--timeout", "2"])
    out = capsys.readouterr().out
    assert rc == 1
    assert f"video file {missing} does not exist" in out
    assert f"tcp/127.0.0.1:{port} is unreachable: connection refused" in out
    assert "2 problem(s) found" in out


@pytest.mark.network
def test_healthy_config_with_local_clip_exits_zero(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    fake_chrony: None,
    health_server: str,
) -> None:
    clip = _write_clip(tmp_path / "clip.avi")
    router = socket.socket()
    router.bind(("127.0.0.1", 0))
    router.listen(4)
    key = tmp_path / "hmac.key"
    key.write_text("ab" * 32)
    key.chmod(0o600)
    try:
        cfg = _config(
            tmp_path,
            {
                "source": {"uri": str(clip)},
                "detector": {"spec": "motion"},
                "keypoints": {"enabled": False},
                "zenoh": {
                    "mode": "client",
                    "connect": [f"tcp/127.0.0.1:{router.getsockname()[1]}"],
                },
                "rsu_id": "district-a-001",
                "security": {"key_file": str(key), "key_id": "district-a-001"},
                "backhaul": {"url": health_server},
                "storage": {"path": str(tmp_path / "store" / "edge.db"), "max_mb": 1},
            },
        )
        rc = main(["doctor", "--config", str(cfg), "--json", "--timeout", "3"])
    finally:
        router.close()
    doc = json.loads(capsys.readouterr().out)
    status = {c["name"]: c["status"] for c in doc["checks"]}
    assert rc == 0, doc
    assert doc["ok"] is True
    assert status == {
        "config": "ok",
        "source": "ok",
        "detector": "ok",
        "keypoints": "skip",
        "clock": "ok",
        "disk": "ok",
        "security": "ok",
        "zenoh": "ok",
        "server": "ok",
    }
    source = next(c for c in doc["checks"] if c["name"] == "source")
    assert "160x120" in source["detail"]


def test_invalid_config_is_a_failed_check(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _config(tmp_path, {"detector": {"conf_threshold": 2.0}})
    assert main(["doctor", "--config", str(cfg)]) == 1
    out = capsys.readouterr().out
    assert "detector.conf_threshold" in out


def test_unsynchronised_chrony_fails_and_silence_is_unknown(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(doctor, "_run_tool", lambda argv: CHRONY_UNSYNCED)
    c = doctor.check_clock()
    assert c.status == "fail" and "not synchronised" in c.detail
    monkeypatch.setattr(doctor, "_run_tool", lambda argv: None)
    assert doctor.check_clock().status == "unknown"
    monkeypatch.setattr(
        doctor, "_run_tool", lambda argv: "no\n" if argv[0] == "timedatectl" else None
    )
    assert doctor.check_clock().status == "fail"


def test_parse_chronyc_tracking_signs_the_offset() -> None:
    assert doctor.parse_chronyc_tracking(CHRONY_SYNCED) == (True, pytest.approx(-12.5e-6))
    assert doctor.parse_chronyc_tracking(CHRONY_UNSYNCED) == (False, 0.0)
    assert doctor.parse_chronyc_tracking("garbage") == (None, None)


@pytest.mark.parametrize(
    ("endpoint", "expected"),
    [
        ("tcp/10.0.0.1:7447", ("tcp", "10.0.0.1", 7447)),
        ("tls/router.city.example:7448", ("tls", "router.city.example", 7448)),
        ("tcp/[::1]:7447", ("tcp", "::1", 7447)),
        ("tcp/192.168.1.2:7447#iface=eth0", ("tcp", "192.168.1.2", 7447)),
        ("unixsock-stream//run/zenoh.sock", ("unixsock-stream", "/run/zenoh.sock", None)),
    ],
)
def test_parse_endpoint(endpoint: str, expected: tuple) -> None:
    assert doctor.parse_endpoint(endpoint) == expected


@pytest.mark.parametrize("endpoint", ["tcp7447", "tcp/host", "tcp/host:99999"])
def test_parse_endpoint_rejects_malformed(endpoint: str) -> None:
    with pytest.raises(ValueError, match="endpoint"):
        doctor.parse_endpoint(endpoint)


def test_weak_or_exposed_key_is_a_warning(tmp_path: Path) -> None:
    key = tmp_path / "k"
    key.write_bytes(b"short")
    key.chmod(0o644)
    cfg = doctor.RsuConfig.model_validate(
        {"rsu_id": "u1", "security": {"key_file": str(key), "key_id": "u1"}}
    )
    c = doctor.check_security(cfg)
    assert c.status == "warn"
    assert "5 bytes" in c.detail and "readable by other users" in c.detail
    missing = doctor.RsuConfig.model_validate({"security": {"key_file": str(tmp_path / "x")}})
    assert doctor.check_security(missing).status == "fail"


def test_key_id_other_than_rsu_id_fails(tmp_path: Path) -> None:
    key = tmp_path / "k"
    key.write_text("cd" * 32)
    key.chmod(0o600)
    cfg = doctor.RsuConfig.model_validate(
        {"rsu_id": "district-a-001", "security": {"key_file": str(key), "key_id": "k1"}}
    )
    c = doctor.check_security(cfg)
    assert c.status == "fail" and "set key_id to the rsu_id" in c.detail


def test_disk_check_fails_when_max_mb_exceeds_free_space(tmp_path: Path) -> None:
    cfg = doctor.RsuConfig.model_validate(
        {"storage": {"path": str(tmp_path / "edge.db"), "max_mb": 9.9e6}}
    )
    c = doctor.check_disk(cfg)
    assert c.status == "fail" and "storage.max_mb" in c.detail


@pytest.mark.network
def test_unreachable_stream_fails_without_showing_the_password(tmp_path: Path) -> None:
    port = _free_port()
    cfg = doctor.RsuConfig.model_validate(
        {"source": {"uri": f"rtsp://admin:s3cret@127.0.0.1:{port}/stream1"}}
    )
    c, frame = doctor.check_source(cfg, timeout_s=3.0)
    assert frame is None
    assert c.status == "fail"
    assert f"rtsp://***@127.0.0.1:{port}/stream1" in c.detail
    assert "s3cret" not in c.detail


def test_missing_zenoh_config_file_fails(tmp_path: Path) -> None:
    cfg = doctor.RsuConfig.model_validate({"zenoh": {"config_file": str(tmp_path / "nope.json5")}})
    (c,) = doctor.check_zenoh(cfg, timeout_s=1.0)
    assert c.status == "fail"
    assert "nope.json5" in c.detail


def test_client_mode_without_a_router_fails() -> None:
    cfg = doctor.RsuConfig.model_validate({"zenoh": {"mode": "client"}})
    (c,) = doctor.check_zenoh(cfg, timeout_s=1.0)
    assert c.status == "fail" and "can reach no router" in c.detail


@pytest.mark.parametrize(("spec", "expected"), [
    ("centernet", "keypoints_sim.onnx"), ("motion", "keypoints.onnx"),
])
def test_the_keypoint_check_loads_the_model_the_pipeline_would(spec, expected) -> None:
    from rsu.config import validate_config

    check = doctor.check_keypoints(validate_config({"detector": {"spec": spec}}, "test"))
    assert check.status == "ok"
    assert check.detail.endswith(f"{expected} loaded"), check.detail
