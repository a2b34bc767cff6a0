"""``rsu-server`` as a subprocess with no config file (contract), stopped by SIGTERM."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from rsu import messages as m
from rsu.errors import ConfigError
from server.cli import build_parser, resolve_config

pytestmark = pytest.mark.network


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_flags_override_the_config_file(tmp_path: Path) -> None:
    cfg_file = tmp_path / "server.yaml"
    cfg_file.write_text("udp:\n  port: 6000\nhttp:\n  port: 9000\narchive:\n  gzip_closed: true\n")
    args = build_parser().parse_args(
        [
            "--config",
            str(cfg_file),
            "--udp-port",
            "7000",
            "--archive",
            str(tmp_path / "a"),
            "--zenoh-listen",
            "tcp/127.0.0.1:7447",
        ]
    )
    cfg = resolve_config(args)
    assert (cfg.udp.port, cfg.http.port, cfg.archive.gzip_closed) == (7000, 9000, True)
    assert cfg.archive.path == tmp_path / "a"
    assert cfg.zenoh.enabled and cfg.zenoh.listen == ["tcp/127.0.0.1:7447"]


def test_bad_config_names_the_field(tmp_path: Path) -> None:
    cfg_file = tmp_path / "server.yaml"
    cfg_file.write_text("udp:\n  prot: 6000\n")
    with pytest.raises(ConfigError, match=r"udp\.prot"):
        resolve_config(build_parser().parse_args(["--config", str(cfg_file)]))
    cfg_file.write_text("udp:\n  port: 70000\n")
    with pytest.raises(ConfigError, match=r"udp\.port"):
        resolve_config(build_parser().parse_args(["--config", str(cfg_file)]))
    r = subprocess.run(
        [sys.executable, "-m", "server.cli", "--config", str(cfg_file)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "udp.port" in r.stderr


def test_rsu_server_runs_without_config(tmp_path: Path) -> None:
    http_port = free_port()
    archive = tmp_path / "archive"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "server.cli",
            "--archive",
            str(archive),
            "--udp-port",
            "0",
            "--http-port",
            str(http_port),
            "--host",
            "127.0.0.1",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    base = f"http://127.0.0.1:{http_port}"
    try:
        deadline = time.monotonic() + 30
        health = None
        while time.monotonic() < deadline:
            try:
                health = httpx.get(base + "/api/v1/healthz", timeout=1).json()
                break
            except httpx.HTTPError:
                assert proc.poll() is None, proc.stderr.read()
                time.sleep(0.1)
        assert health is not None and health["status"] == "ok"
        msg = m.ObjectsMessage(
            rsu_id="cli-1",
            seq=0,
            ts=time.time(),
            frame=0,
            objects=[m.ObjectRecord(id=1, cls="bus", conf=1.0, x_m=0, y_m=9)],
        )
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(m.encode(msg), ("127.0.0.1", health["udp_port"]))
        for _ in range(100):
            rows = httpx.get(base + "/api/v1/objects", params={"rsu_id": "cli-1"}).json()["rows"]
            if rows:
                break
            time.sleep(0.05)
        assert rows[0]["class"] == "bus"
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
    assert proc.returncode == 0
    assert len(list(archive.glob("cli-1/*/*.csv"))) == 1
