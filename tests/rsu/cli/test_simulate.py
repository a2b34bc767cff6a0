"""``rsu simulate`` smoke-run as a subprocess: --list, --preview, --out, crops, errors."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2


def _rsu(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rsu.cli.main", *args], capture_output=True,
                          text=True, timeout=300)


def test_list_json():
    r = _rsu("simulate", "--list", "--json")
    assert r.returncode == 0, r.stderr
    names = {row["name"] for row in json.loads(r.stdout)}
    assert {"highway", "intersection", "curve"} <= names


def test_preview_and_out(tmp_path):
    png = tmp_path / "p.png"
    r = _rsu("simulate", "wrong_way", "--preview", str(png), "--at", "4", "--out",
             str(tmp_path / "run"), "--duration", "0.4", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["frames"] == 12
    assert cv2.imread(str(png)).shape == (720, 1280, 3)
    assert (tmp_path / "run" / "video.mp4").stat().st_size > 1000
    assert len((tmp_path / "run" / "truth.jsonl").read_text().splitlines()) == 12


def test_crops(tmp_path):
    r = _rsu("simulate", "crops", "--n", "4", "--out", str(tmp_path), "--seed", "2",
             "--size", "64")
    assert r.returncode == 0, r.stderr
    lines = (tmp_path / "labels.jsonl").read_text().splitlines()
    assert len(lines) == 4
    assert cv2.imread(str(tmp_path / "images" / "000003.jpg")).shape == (64, 64, 3)


def test_errors_name_the_problem(tmp_path):
    r = _rsu("simulate", "nowhere", "--preview", str(tmp_path / "x.png"))
    assert r.returncode == 2 and "unknown scenario 'nowhere'" in r.stderr
    r = _rsu("simulate", "crops", "--n", "3")
    assert r.returncode == 2 and "--out" in r.stderr
