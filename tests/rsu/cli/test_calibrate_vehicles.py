"""``rsu calibrate vehicles``: round trip from a generated JSONL file, output contract,
error paths (exit 2 with a message naming the bad input)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration.camera import rotation_from_pose
from calibration.selfcal.synth import SynthConfig, generate_scene, synth_camera
from calibration.templates import TEMPLATES, save_templates
from rsu.cli.main import main

CONTRACT_FIELDS = {
    "f_px",
    "camera_height_m",
    "tilt_deg",
    "roll_deg",
    "R",
    "T",
    "n_vehicles",
    "n_observations",
    "reprojection_rmse_px",
    "uncertainty",
    "history",
}
HISTORY_FIELDS = {"n_vehicles", "f_px", "camera_height_m", "tilt_deg", "roll_deg"}
TRUTH = {"f": 1000.0, "h": 7.5, "tilt": 18.0, "roll": 1.0, "size": (1280, 720)}


def _write_jsonl(path: Path, observations) -> Path:
    path.write_text("".join(json.dumps(o.to_json()) + "\n" for o in observations))
    return path


@pytest.fixture(scope="module")
def jsonl(tmp_path_factory) -> Path:
    cam = synth_camera(TRUTH["f"], TRUTH["h"], TRUTH["tilt"], TRUTH["roll"], TRUTH["size"])
    scene = generate_scene(cam, SynthConfig(n_vehicles=60, frames_per_track=4), seed=7)
    return _write_jsonl(tmp_path_factory.mktemp("veh") / "obs.jsonl", scene.observations)


def _run(capsys, *args: str | Path) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_round_trip_recovers_the_camera(jsonl: Path, capsys) -> None:
    code, out, _ = _run(
        capsys, "calibrate", "vehicles", jsonl, "--image-size", "1280", "720", "--json"
    )
    assert code == 0
    doc = json.loads(out)
    assert CONTRACT_FIELDS <= set(doc)
    # 60 vehicles: within 1.5 % / 0.3° (the 1 % goal is for 100 vehicles).
    assert abs(doc["f_px"] / TRUTH["f"] - 1) < 0.015
    assert abs(doc["camera_height_m"] / TRUTH["h"] - 1) < 0.015
    assert abs(doc["tilt_deg"] - TRUTH["tilt"]) < 0.3
    assert abs(doc["roll_deg"] - TRUTH["roll"]) < 0.3
    assert 57 <= doc["n_vehicles"] <= 60
    # R, T are the scene-frame camera: T = -R (0, 0, h).
    R = np.array(doc["R"])
    np.testing.assert_allclose(
        R,
        rotation_from_pose(math.radians(doc["tilt_deg"]), math.radians(doc["roll_deg"])),
        atol=1e-12,
    )
    np.testing.assert_allclose(doc["T"], -R @ [0.0, 0.0, doc["camera_height_m"]], atol=1e-12)
    unc = doc["uncertainty"]
    assert unc["f_px"] > 0 and unc["camera_height_m"] > 0
    hist = doc["history"]
    assert len(hist) >= 3 and all(HISTORY_FIELDS <= set(h) for h in hist)
    counts = [h["n_vehicles"] for h in hist]
    assert counts == sorted(counts) and counts[-1] == doc["n_vehicles"]


def test_principal_point_and_template_options(jsonl: Path, tmp_path: Path, capsys) -> None:
    tpl = tmp_path / "templates.json"
    save_templates(TEMPLATES, tpl)
    code, out, _ = _run(
        capsys,
        "calibrate",
        "vehicles",
        jsonl,
        "--image-size",
        "1280",
        "720",
        "--principal-point",
        "640",
        "360",
        "--template",
        tpl,
        "--json",
    )
    assert code == 0
    doc = json.loads(out)
    assert doc["cx"] == 640.0 and doc["cy"] == 360.0
    assert abs(doc["f_px"] / TRUTH["f"] - 1) < 0.015


def test_entry_point_runs_as_a_subprocess(jsonl: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "rsu.cli.main",
            "calibrate",
            "vehicles",
            str(jsonl),
            "--image-size",
            "1280",
            "720",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "height" in proc.stdout and "tilt" in proc.stdout


def _good_line(track: int = 1) -> dict:
    return {
        "t": 0.0,
        "track_id": track,
        "class": "car",
        "keypoints": [[100.0 + i, 200.0, 1.0] for i in range(12)],
    }


@pytest.mark.parametrize(
    ("line", "fragment"),
    [
        ("{not json", "line 2: invalid JSON"),
        (json.dumps({"t": 0, "track_id": 1, "class": "car"}), "line 2: missing field 'keypoints'"),
        (json.dumps({**_good_line(), "keypoints": [[0, 0, 1]] * 3}), "line 2: keypoints"),
        (json.dumps({**_good_line(), "track_id": "a"}), "line 2: track_id"),
    ],
)
def test_bad_lines_exit_2_naming_the_line(tmp_path: Path, capsys, line: str, fragment: str):
    path = tmp_path / "bad.jsonl"
    path.write_text(json.dumps(_good_line()) + "\n" + line + "\n")
    code, out, err = _run(capsys, "calibrate", "vehicles", path, "--image-size", "640", "480")
    assert code == 2
    assert fragment in err
    assert out == ""


def test_unknown_class_exits_2(tmp_path: Path, capsys) -> None:
    path = tmp_path / "cls.jsonl"
    path.write_text(json.dumps({**_good_line(), "class": "tram"}) + "\n")
    code, _, err = _run(capsys, "calibrate", "vehicles", path, "--image-size", "640", "480")
    assert code == 2
    assert "tram" in err and "observation 1" in err


def test_too_few_vehicles_exits_2(tmp_path: Path, capsys) -> None:
    path = tmp_path / "few.jsonl"
    path.write_text(json.dumps(_good_line(1)) + "\n" + json.dumps(_good_line(2)) + "\n")
    code, _, err = _run(capsys, "calibrate", "vehicles", path, "--image-size", "640", "480")
    assert code == 2
    assert "could not calibrate" in err


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--image-size", "0", "480"], "--image-size"),
        (["--image-size", "640", "480", "--principal-point", "nan", "1"], "--principal-point"),
        (["--image-size", "640", "480", "--template", "missing.json"], "--template"),
        (["--image-size", "640", "480", "--refine-every", "0"], "--refine-every"),
    ],
)
def test_bad_arguments_exit_2(jsonl: Path, capsys, args: list[str], fragment: str) -> None:
    code, _, err = _run(capsys, "calibrate", "vehicles", jsonl, *args)
    assert code == 2
    assert fragment in err


def test_missing_and_empty_input_exit_2(tmp_path: Path, capsys) -> None:
    code, _, err = _run(
        capsys, "calibrate", "vehicles", tmp_path / "nope.jsonl", "--image-size", "640", "480"
    )
    assert code == 2 and "not found" in err
    empty = tmp_path / "empty.jsonl"
    empty.write_text("\n\n")
    code, _, err = _run(capsys, "calibrate", "vehicles", empty, "--image-size", "640", "480")
    assert code == 2 and "no observations" in err
