"""``rsu calibrate points``: Willson's reference data end to end, output contract, errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration.camera import Camera
from rsu.cli.main import main

CONTRACT_FIELDS = {
    "f_px",
    "sx",
    "k1",
    "cx",
    "cy",
    "R",
    "T",
    "camera_center",
    "reprojection_rmse_px",
    "n_points",
}


def run_cli(*args: str | Path) -> subprocess.CompletedProcess[str]:
    """The real entry point in a fresh interpreter (as a user would run it)."""
    cmd = [sys.executable, "-m", "rsu.cli.main", "calibrate", "points", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)


def write_input(tmp_path: Path, doc: object, name: str = "input.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


def willson_input(shared_data: Path, tmp_path: Path, name: str) -> Path:
    data = np.loadtxt(shared_data / "tsai" / f"{name}_cd.dat")
    doc = {"world": data[:, :3].tolist(), "image": data[:, 3:].tolist(), "image_size": [576, 480]}
    return write_input(tmp_path, doc, f"{name}.json")


def synthetic_doc() -> tuple[dict, Camera]:
    cam = Camera.from_pose(
        f=900.0, height=7.0, tilt=np.radians(18), roll=np.radians(-2), cx=320.0, cy=240.0
    )
    rng = np.random.default_rng(3)
    z = rng.uniform(10.0, 40.0, 30)
    pc = np.column_stack([rng.uniform(-0.3, 0.3, 30) * z, rng.uniform(-0.2, 0.2, 30) * z, z])
    world = (pc - cam.T) @ cam.R
    doc = {"world": world.tolist(), "image": cam.project(world).tolist(), "image_size": [640, 480]}
    return doc, cam


# --- Willson's data through the real command ---------------------------------------------
def test_willson_noncoplanar_through_the_cli(shared_data: Path, tmp_path: Path) -> None:
    path = willson_input(shared_data, tmp_path, "ncc")
    proc = run_cli(path, "--estimate-principal-point", "--estimate-distortion", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert CONTRACT_FIELDS <= out.keys()
    assert out["n_points"] == 300 and out["coplanar"] is False
    assert out["sse_px2"] <= 2.4012  # Willson's full optimisation: 2.401149 px²
    assert out["reprojection_rmse_px"] == pytest.approx(np.sqrt(out["sse_px2"] / 300))
    # Willson: f = 69.974574 mm, kappa1 = -6.067097e-4 /mm², T, Cx, Cy (nccal.log).
    assert out["f_px"] == pytest.approx(69.974574 / 0.023, rel=2e-3)
    assert out["k1"] == pytest.approx(-6.067097e-4 * 0.023**2, rel=0.02)
    np.testing.assert_allclose(out["T"], [-100.268888, -85.323235, 1999.761873], rtol=2e-3)
    assert out["cx"] == pytest.approx(262.410939, abs=0.5)
    assert out["cy"] == pytest.approx(212.453329, abs=0.5)
    R = np.array(out["R"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(-R.T @ np.array(out["T"]), out["camera_center"], atol=1e-9)


def test_willson_coplanar_through_the_cli(shared_data: Path, tmp_path: Path) -> None:
    path = willson_input(shared_data, tmp_path, "cc")
    proc = run_cli(path, "--estimate-principal-point", "--estimate-distortion", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["n_points"] == 100 and out["coplanar"] is True
    assert out["sse_px2"] <= 1.2138  # Willson: 1.213781 px²
    assert out["f_px"] == pytest.approx(257.133427 / 0.023, rel=0.01)
    np.testing.assert_allclose(out["T"], [149.904167, -74.849168, 6283.334305], rtol=0.01)
    assert out["sx"] == 1.0


def test_human_readable_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    doc, cam = synthetic_doc()
    assert main(["calibrate", "points", str(write_input(tmp_path, doc))]) == 0
    text = capsys.readouterr().out
    assert "non-coplanar (7-unknown)" in text
    assert f"{cam.f:.4f} px" in text  # exact data: f recovered to the printed digits
    assert "sse" in text and "rmse" in text


def test_principal_point_is_held_without_the_flag(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    doc, _ = synthetic_doc()
    doc["principal_point"] = [318.0, 243.0]
    assert main(["calibrate", "points", str(write_input(tmp_path, doc)), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["cx"], out["cy"]) == (318.0, 243.0)
    assert out["k1"] == 0.0
    assert out["estimated"] == ["f", "sx", "R", "T"]


# --- errors: exit code 2 and a message naming the bad input --------------------------------
def test_missing_world_key_exits_2_as_a_subprocess(tmp_path: Path) -> None:
    path = write_input(tmp_path, {"image": [[1.0, 2.0]], "image_size": [640, 480]})
    proc = run_cli(path, "--json")
    assert proc.returncode == 2
    assert "missing key 'world'" in proc.stderr and str(path) in proc.stderr
    assert proc.stdout == ""


def _bad_docs() -> list[tuple[str, object, str]]:
    doc, _ = synthetic_doc()
    short = dict(doc, image=doc["image"][:-1])
    ragged = dict(doc, world=[*doc["world"][:3], [1.0, 2.0], *doc["world"][4:]])
    collinear = dict(doc, world=[[float(k), 2.0 * k, 0.0] for k in range(30)])
    return [
        ("lengths", short, "'world' and 'image' have different lengths (30 vs 29)"),
        ("ragged row", ragged, "'world' row 3 must be 3 numbers"),
        ("not an object", [1, 2, 3], "expected a JSON object"),
        ("no size", {k: v for k, v in doc.items() if k != "image_size"}, "'image_size'"),
        ("bad size", dict(doc, image_size=[640, -1]), "'image_size' must be two positive"),
        ("bad pp", dict(doc, principal_point=[1.0]), "'principal_point' must be two numbers"),
        ("collinear", collinear, "world: points are collinear"),
        ("too few", dict(doc, world=doc["world"][:6], image=doc["image"][:6]), "at least 7"),
    ]


@pytest.mark.parametrize("case", _bad_docs(), ids=lambda c: c[0])
def test_bad_input_exits_2_naming_it(
    case: tuple[str, object, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, doc, message = case
    path = write_input(tmp_path, doc)
    assert main(["calibrate", "points", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    assert message in captured.err
    assert str(path) in captured.err
    assert captured.out == ""


def test_missing_and_invalid_files_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["calibrate", "points", str(tmp_path / "nope.json")]) == 2
    assert "no such file" in capsys.readouterr().err
    broken = tmp_path / "broken.json"
    broken.write_text('{"world": [')
    assert main(["calibrate", "points", str(broken)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
