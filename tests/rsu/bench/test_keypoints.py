from __future__ import annotations

import json
import subprocess
import sys


def test_bench_keypoints_json_reports_per_vehicle_time_and_size():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "rsu.cli.main",
            "bench",
            "keypoints",
            "--batches",
            "1",
            "4",
            "--repeats",
            "2",
            "--json",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    doc = json.loads(out.stdout)
    assert [r["vehicles"] for r in doc["rows"]] == [1, 4]
    assert all(r["ms_per_vehicle"] > 0 for r in doc["rows"])
    assert 0 < doc["model_mb"] <= 10
    assert doc["ms_per_vehicle_batched"] == min(r["ms_per_vehicle"] for r in doc["rows"])
