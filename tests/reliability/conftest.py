"""Shared helpers of the reliability suite: loopback ports, messages, archive reading, a
``rsu-server`` subprocess and an in-process back office. Everything binds 127.0.0.1."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest

from rsu.messages import ObjectsMessage, WarningsMessage

TOKEN = "reliability-token"
RSU = "rsu-rel"
OBJECT_COLUMNS = 17


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def objects_msg(seq: int, ts: float, n: int = 10, rsu_id: str = RSU) -> ObjectsMessage:
    """An objects message with ``n`` records, ids 0..n-1; ``y_m`` encodes ``seq``."""
    return ObjectsMessage.model_validate(
        {
            "type": "objects",
            "rsu_id": rsu_id,
            "seq": seq,
            "ts": ts,
            "frame": seq,
            "objects": [
                {
                    "id": i,
                    "class": "car",
                    "conf": 0.9,
                    "x_m": float(i),
                    "y_m": float(seq % 1000),
                    "lat": 48.1 + i * 1e-5,
                    "lon": 11.5,
                    "heading_deg": 90.0,
                    "speed_mps": 10.0,
                    "accel_mps2": 0.0,
                    "length_m": 4.5,
                    "width_m": 1.8,
                    "height_m": 1.5,
                }
                for i in range(n)
            ],
        }
    )


def warnings_msg(seq: int, ts: float, rsu_id: str = RSU) -> WarningsMessage:
    return WarningsMessage.model_validate(
        {
            "type": "warnings",
            "rsu_id": rsu_id,
            "seq": seq,
            "ts": ts,
            "warnings": [{"kind": "ttc", "severity": "warning", "objects": [1, 2], "ttc_s": 2.0}],
        }
    )


def archive_rows(root: Path, rsu_id: str = RSU) -> list[list[str]]:
    """Every object row (cells) of every hour file of ``rsu_id``; asserts that each file
    starts with its header and that every line is a whole row of the contract width."""
    rows: list[list[str]] = []
    for path in sorted((root / rsu_id).glob("*/*.csv")):
        if path.name.endswith(".warnings.csv"):
            continue
        data = path.read_bytes()
        assert data.endswith(b"\n"), f"{path} ends in a torn row"
        lines = data.decode().splitlines()
        assert lines[0].startswith("ts,rsu_id,seq"), f"{path} has no header first"
        for ln in lines[1:]:
            cells = ln.split(",")
            assert len(cells) == OBJECT_COLUMNS, f"torn or merged row in {path}: {ln!r}"
            rows.append(cells)
    return rows


def wait_until(pred: Callable[[], bool], timeout: float, step: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return pred()


class ServerProcess:
    """``rsu-server`` in a subprocess on loopback (the real CLI, contract flags)."""

    def __init__(
        self,
        archive: Path,
        http_port: int,
        udp_port: int = 0,
        extra: list[str] | None = None,
        preexec: Callable[[], None] | None = None,
    ) -> None:
        self.archive = archive
        self.http_port = http_port
        self.udp_port = udp_port
        self.extra = extra or []
        self.preexec = preexec
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = archive.parent / "server.log"
        self.starts = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def start(self, timeout: float = 30.0) -> None:
        exe = Path(sys.executable).with_name("rsu-server")
        cmd = [
            str(exe),
            "--archive",
            str(self.archive),
            "--udp-port",
            str(self.udp_port),
            "--http-port",
            str(self.http_port),
            "--host",
            "127.0.0.1",
            "--write-token",
            TOKEN,
            *self.extra,
        ]
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=log, preexec_fn=self.preexec)
        self.starts += 1
        if not wait_until(self.healthy, timeout, 0.1):
            self.kill()
            raise RuntimeError(f"rsu-server did not come up: {self.log.read_text()[-2000:]}")

    def healthy(self) -> bool:
        if self.proc is None or self.proc.poll() is not None:
            return False
        try:
            return httpx.get(self.url + "/api/v1/healthz", timeout=1.0).status_code == 200
        except httpx.HTTPError:
            return False

    def healthz(self) -> dict:
        return httpx.get(self.url + "/api/v1/healthz", timeout=5.0).json()

    def kill(self) -> None:
        """kill -9: no shutdown, no flush, no fsync."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self.proc = None

    def stop(self) -> int:
        """Orderly stop (SIGTERM); returns the exit code."""
        if self.proc is None:
            return 0
        self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait(10)
        self.proc = None
        return rc


@pytest.fixture
def server_process(tmp_path: Path) -> Iterator[ServerProcess]:
    srv = ServerProcess(tmp_path / "archive", free_port())
    try:
        yield srv
    finally:
        srv.kill()


def make_office(archive: Path, http_port: int = 0, udp_port: int | None = None, **sections):
    """An in-process BackOffice on loopback with the test token (not started)."""
    from server.config import config_from_dict
    from server.service import BackOffice

    doc: dict = {
        "archive": {"path": str(archive), "flush_interval_s": 0.05},
        "udp": {"enabled": udp_port is not None, "host": "127.0.0.1", "port": udp_port or 0},
        "http": {"host": "127.0.0.1", "port": http_port},
        "auth": {"write_tokens": [TOKEN]},
    }
    for name, values in sections.items():
        doc.setdefault(name, {}).update(values)
    return BackOffice(config_from_dict(doc))
