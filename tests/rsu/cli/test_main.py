"""The ``rsu`` entry point as a user runs it: help everywhere, errors on stderr, exit 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

RSU = [str(Path(sys.executable).parent / "rsu")]


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(RSU + list(args), capture_output=True, text=True, timeout=timeout)


def test_help_lists_every_subcommand() -> None:
    out = run("--help")
    assert out.returncode == 0
    for name in ("calibrate", "simulate", "keypoints", "detector", "run", "demo", "bench",
                 "doctor"):
        assert name in out.stdout


@pytest.mark.parametrize("cmd", [["run"], ["demo"], ["bench", "pipeline"], ["calibrate", "points"],
                                 ["detector", "train"]])
def test_subcommand_help(cmd) -> None:
    out = run(*cmd, "--help")
    assert out.returncode == 0 and "usage:" in out.stdout


def test_run_names_a_missing_source(tmp_path) -> None:
    missing = tmp_path / "nope.mp4"
    out = run("run", "--source", str(missing), "--no-zenoh", "--no-keypoints",
              "--out", str(tmp_path / "o"))
    assert out.returncode == 2
    assert str(missing) in out.stderr and "Traceback" not in out.stderr


def test_run_names_a_bad_config_field(tmp_path) -> None:
    cfg = tmp_path / "rsu.yaml"
    cfg.write_text("detector: {conf_threshold: 3}\n")
    out = run("run", "--config", str(cfg))
    assert out.returncode == 2 and "detector.conf_threshold" in out.stderr


def test_demo_rejects_bad_duration() -> None:
    out = run("demo", "--duration", "0")
    assert out.returncode == 2 and "--duration" in out.stderr


def test_run_on_a_real_clip_writes_messages(tmp_path, shared_data) -> None:
    out_dir = tmp_path / "out"
    res = run("run", "--source", str(shared_data / "clips" / "video02.avi"), "--no-zenoh",
              "--no-keypoints", "--max-frames", "60", "--out", str(out_dir), "--json")
    assert res.returncode == 0, res.stderr
    lines = (out_dir / "objects.jsonl").read_text().splitlines()
    assert len(lines) == 60  # one objects message per frame
    assert '"calibrated":false' in lines[-1]  # no camera yet after 60 frames, and it says so
