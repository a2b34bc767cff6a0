"""City deployment on 127.0.0.1: two ``rsu run`` processes as Zenoh clients of a router,
two ``rsu-server`` archivers each subscribed to its own partition of ``rsu/**``.

Every object record either unit published (its ``--out`` objects.jsonl) must be archived
exactly once, by its own district's archiver and by no other.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml

pytestmark = [pytest.mark.network, pytest.mark.slow]

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=1.0):
                return
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"{url} did not come up")


def archived(root: Path) -> dict[str, set[tuple[int, int]]]:
    """rsu_id -> {(seq, object id)} over every hourly objects CSV under ``root``."""
    out: dict[str, set[tuple[int, int]]] = {}
    count: dict[str, int] = {}
    for f in root.rglob("*.csv"):
        if f.name.endswith(".warnings.csv"):
            continue
        with f.open() as fh:
            for row in csv.DictReader(fh):
                out.setdefault(row["rsu_id"], set()).add((int(row["seq"]), int(row["id"])))
                count[row["rsu_id"]] = count.get(row["rsu_id"], 0) + 1
    for rsu, rows in out.items():
        assert count[rsu] == len(rows), f"{rsu}: duplicated rows in {root}"
    return out


def published(out_dir: Path) -> set[tuple[int, int]]:
    rows = set()
    for line in (out_dir / "objects.jsonl").read_text().splitlines():
        msg = json.loads(line)
        rows.update((msg["seq"], o["id"]) for o in msg["objects"])
    return rows


def test_two_rsus_two_archivers_disjoint_partitions(tmp_path, shared_data) -> None:
    zenoh = pytest.importorskip("zenoh")
    from rsu.transports import zenoh_config

    clip = shared_data / "clips" / "video03.avi"
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(zenoh_config("router", listen=[router_ep]))
    procs: list[subprocess.Popen] = []
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    try:
        archivers = {}
        for district in ("a", "b"):
            port = free_port()
            cfg = tmp_path / f"archiver-{district}.yaml"
            cfg.write_text(yaml.safe_dump({
                "archive": {"path": str(tmp_path / f"archive-{district}")},
                "udp": {"enabled": False},
                "http": {"host": "127.0.0.1", "port": port},
                "zenoh": {"enabled": True, "mode": "client", "connect": [router_ep],
                          "key_expr": f"rsu/district-{district}-$*/**"},
            }))
            procs.append(subprocess.Popen([BIN / "rsu-server", "--config", str(cfg)], env=env))
            archivers[district] = port
        for port in archivers.values():
            wait_http(f"http://127.0.0.1:{port}/api/v1/healthz")
        time.sleep(1.0)  # let the subscriptions reach the router
        units = {}
        for district in ("a", "b"):
            rsu_id = f"district-{district}-001"
            cfg = tmp_path / f"{rsu_id}.yaml"
            cfg.write_text(yaml.safe_dump({
                "rsu_id": rsu_id,
                "source": {"uri": str(clip)},
                "keypoints": {"enabled": False},
                "zenoh": {"enabled": True, "mode": "client", "connect": [router_ep]},
                "storage": {"path": str(tmp_path / f"{rsu_id}.db"), "snapshot_every_s": 0},
            }))
            out = tmp_path / f"out-{rsu_id}"
            procs.append(subprocess.Popen(
                [BIN / "rsu", "run", "--config", str(cfg), "--max-frames", "150",
                 "--out", str(out)], env=env))
            units[district] = (rsu_id, out)
        for p in procs[2:]:
            assert p.wait(timeout=240) == 0
        time.sleep(1.5)  # last samples in flight through the router
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        router.close()
    for district, (rsu_id, out) in units.items():
        sent = published(out)
        assert len(sent) > 50, f"{rsu_id} published too little to test ({len(sent)} rows)"
        mine = archived(tmp_path / f"archive-{district}")
        other = archived(tmp_path / f"archive-{'b' if district == 'a' else 'a'}")
        assert mine.get(rsu_id, set()) == sent, f"{rsu_id}: archive differs from what was sent"
        assert rsu_id not in other, f"{rsu_id} leaked into the other district's archive"
