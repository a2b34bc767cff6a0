"""``rsu bench server`` runs end to end (a short run; correctness, not speed, is checked)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.network


def test_bench_server_short_run() -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "rsu.cli.main",
            "bench",
            "server",
            "--json",
            "--duration",
            "1",
            "--rate",
            "2000",
            "--query-rows",
            "5000",
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    doc = json.loads(r.stdout)
    assert doc["records_sent"] == 2000 and doc["records_archived"] == 2000
    assert doc["records_lost"] == 0 and doc["sequence_gaps"] == 0
    assert {k: v["rows"] for k, v in doc["query"].items()} == {
        "json_rows": 5000,
        "json_columns": 5000,
        "csv": 5000,
    }
    assert doc["pass_ingest"] is False  # a 1 s run never counts as the 60 s acceptance
