"""End to end: ``rsu demo`` on the built-in simulated intersection.

The whole stack runs as a user starts it — simulator source, detector, keypoint network,
self-calibration from zero, safety, Zenoh publishing to an in-process back-office server —
and its summary is checked against the simulator's truth at thresholds looser than the
issue's 60-s goals (README "Edge pipeline and demo" has the measured figures), so a
regression anywhere in the chain shows here.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


def _demo(*args: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "rsu.cli.main", "demo", "--json", *args],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def test_demo_with_the_shipped_detector_calibrates_tracks_and_delivers() -> None:
    s = _demo("--duration", "30", "--detector", "centernet")
    assert s["detector"] == "centernet"
    # Delivery: every message the edge sent reached the back office.
    assert s["objects_sent"] > 100
    assert s["objects_received"] == s["objects_sent"]
    assert s["warnings_received"] == s["warnings_sent"]
    # Perception and self-calibration from zero, loose bounds (60-s figures in README).
    assert s["detection_recall"] >= 0.6, s
    assert s["calibrated"], s
    assert abs(s["f_error_pct"]) < 25 and abs(s["height_error_pct"]) < 15, s
    assert s["position_rmse_m"] < 10 and s["speed_mae_kmh"] < 10, s
    assert s["conflicts"]["true_conflicts"] > 0


def test_demo_default_runs_the_motion_detector() -> None:
    s = _demo("--duration", "8")
    assert s["detector"] == "motion" and s["scenario"] == "intersection"
    assert s["frames_processed"] > 30
    assert s["objects_received"] == s["objects_sent"] > 0


def test_demo_every_frame_is_reproducible() -> None:
    # 20 s: the self-calibration publishes its first camera on the way (measured: version
    # 3 from 13 vehicles, f -0.4 %), so the camera's timing is compared too
    runs = [_demo("--duration", "20", "--every-frame", "--detector", "centernet")
            for _ in range(2)]
    for s in runs:
        assert s["realtime"] is False and s["frames_skipped"] == 0, s
        assert s["frames_processed"] == 600 and s["calibrated"], s
        assert s["objects_received"] == s["objects_sent"] > 0
    keys = ("frames_processed", "objects_sent", "warnings_sent", "position_rmse_m",
            "speed_mae_kmh", "id_switches", "detection_recall", "calib_version",
            "f_error_pct")
    assert {k: runs[0][k] for k in keys} == {k: runs[1][k] for k in keys}


def test_demo_with_the_true_camera_scores_the_stages_after_the_calibration(tmp_path) -> None:
    # the self-calibration's share of the error removed: zero calibration error, and the
    # positions of the same 20 s of traffic better than the self-calibrated run's, whose
    # camera is from its first 13 vehicles (measured: 0.83 against 1.81 m)
    runs = {cam: _demo("--duration", "20", "--every-frame", "--detector", "centernet",
                       *(["--true-camera", "--report", str(tmp_path)] if cam == "true"
                         else []))
            for cam in ("true", "self")}
    t, s = runs["true"], runs["self"]
    assert t["camera"] == "true" and s["camera"] == "self"
    assert t["calibrated"] and t["calibration_vehicles"] == 0
    for key in ("f_error_pct", "height_error_pct", "tilt_error_deg", "roll_error_deg"):
        assert abs(t[key]) < 1e-6, (key, t[key])
    assert t["frames_processed"] == s["frames_processed"] == 600
    assert t["position_rmse_m"] < s["position_rmse_m"], (t, s)
    assert t["objects_received"] == t["objects_sent"] > 0
    # --report: the evidence files give back the summary's figures
    assert sorted(Path(p).name for p in t["report_files"]) == [
        "conflicts.csv", "objects.csv", "warnings.csv"]
    with (tmp_path / "conflicts.csv").open() as fh:
        targets = list(csv.DictReader(fh))
    c = t["conflicts"]
    assert len(targets) == c["true_conflicts"]
    assert sum(r["found"] == "True" for r in targets) == c["found"]
    assert Counter(r["cause"] for r in targets if r["found"] == "False") == Counter(
        {k: v for k, v in c["missed_by_cause"].items() if v})
    with (tmp_path / "objects.csv").open() as fh:
        err = [float(r["error_m"]) for r in csv.DictReader(fh)
               if r["error_m"] and float(r["range_m"]) <= 60.0]
    assert len(err) == t["position_samples"]
    assert math.sqrt(sum(e * e for e in err) / len(err)) == pytest.approx(
        t["position_rmse_m"], rel=1e-9)
    with (tmp_path / "warnings.csv").open() as fh:
        warned = list(csv.DictReader(fh))
    assert len(warned) >= c["warned_pairs"] > 0
    ranges = [float(r["range_m"]) for r in warned if r["range_m"]]
    assert ranges and all(0.0 <= r <= 1000.0 for r in ranges)
