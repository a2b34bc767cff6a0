from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from keypoints.infer import DEFAULT_MODEL

RSU = [sys.executable, "-m", "rsu.cli.main"]


def _rsu(*args, check=True):
    return subprocess.run([*RSU, *args], capture_output=True, text=True, check=check)


@pytest.fixture
def frame_file(tmp_path):
    from tests.keypoints.synthetic import synthetic_crops

    frame = np.full((240, 320, 3), 100, np.uint8)
    crop = synthetic_crops(1, seed=3)[0]
    frame[50:146, 60:156] = crop.image
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), frame)
    box = crop.box + np.array([60, 50, 60, 50])
    return path, box


def test_predict_json_follows_the_contract(frame_file):
    path, box = frame_file
    out = _rsu(
        "keypoints",
        "predict",
        "--image",
        str(path),
        "--box",
        *map(str, box),
        "--box",
        "10",
        "10",
        "60",
        "40",
        "--json",
    )
    doc = json.loads(out.stdout)
    assert isinstance(doc, list) and len(doc) == 2
    v = doc[0]
    assert v["box"] == pytest.approx(list(box), abs=1e-3)
    assert v["class"] in ("car", "suv", "van", "pickup", "bus", "truck")
    assert len(v["keypoints"]) == 12 and all(len(k) == 3 for k in v["keypoints"])
    assert all(0.0 <= k[2] <= 1.0 for k in v["keypoints"])


def test_predict_errors_exit_2_and_name_the_input(tmp_path, frame_file):
    path, _ = frame_file
    r = _rsu(
        "keypoints",
        "predict",
        "--image",
        str(tmp_path / "nope.png"),
        "--box",
        "0",
        "0",
        "10",
        "10",
        check=False,
    )
    assert r.returncode == 2 and "nope.png" in r.stderr
    r = _rsu(
        "keypoints",
        "predict",
        "--image",
        str(path),
        "--box",
        "0",
        "0",
        "10",
        "10",
        "--model",
        str(tmp_path / "missing.onnx"),
        check=False,
    )
    assert r.returncode == 2 and "missing.onnx" in r.stderr
    r = _rsu(
        "keypoints", "predict", "--image", str(path), "--box", "5", "5", "1", "20", check=False
    )
    assert r.returncode == 2 and "box" in r.stderr


def test_eval_on_a_crops_folder_prints_pck_and_writes_the_curve(tmp_path):
    from tests.keypoints.synthetic import synthetic_crops

    (tmp_path / "images").mkdir()
    with (tmp_path / "labels.jsonl").open("w") as fh:
        for i, c in enumerate(synthetic_crops(12, seed=4)):
            name = f"images/{i:06d}.jpg"
            cv2.imwrite(str(tmp_path / name), c.image)
            kp = [
                [float(u), float(v), int(s)]
                for (u, v), s in zip(c.keypoints, c.visibility, strict=True)
            ]
            fh.write(
                json.dumps({"file": name, "class": c.cls, "box": c.box.tolist(), "keypoints": kp})
                + "\n"
            )
    png = tmp_path / "curve.png"
    out = _rsu("keypoints", "eval", str(tmp_path), "--plot", str(png), "--json")
    doc = json.loads(out.stdout)
    assert set(doc["graph"]["visible"]) == {"0.05", "0.1", "0.15"}
    assert doc["graph"]["n_vehicles"] == 12
    assert len(doc["graph"]["by_invisible"]) == 5
    assert png.stat().st_size > 1000


def test_shipped_model_exists():
    assert DEFAULT_MODEL.is_file(), "keypoints/models/keypoints.onnx must ship with the code"


def test_overlay_on_the_real_clip_writes_a_png(shared_data, tmp_path):
    out = tmp_path / "overlay.png"
    r = _rsu(
        "keypoints",
        "overlay",
        str(shared_data / "clips" / "video03.avi"),
        "--frames",
        "200",
        "--detector",
        f"fastestdet:{shared_data / 'models' / 'FastestDet.onnx'}",
        "--out",
        str(out),
    )
    assert "vehicles on 1 frames" in r.stdout
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] >= 200 and img.shape[1] >= 200


def _tiny_checkpoint(path):
    """A small random model.pt in the layout ``rsu keypoints train`` writes."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from keypoints.gnn import GraphConfig, KeypointGraph
    from keypoints.hourglass import HourglassConfig, KeypointHourglass

    torch.manual_seed(0)
    hc, gc = HourglassConfig(channels=16, order=2), GraphConfig(hidden=32, layers=2, heads=4)
    torch.save({"hourglass": KeypointHourglass(hc).state_dict(),
                "graph": KeypointGraph(gc).state_dict(),
                "hourglass_config": hc.to_dict(), "graph_config": gc.to_dict(),
                "summary": {}}, path)
    return path


@pytest.mark.parametrize("flip", [False, True])
def test_export_writes_a_loadable_model_and_checks_parity(tmp_path, frame_file, flip):
    ck = _tiny_checkpoint(tmp_path / "model.pt")
    onnx_path = tmp_path / "k.onnx"
    out = _rsu("keypoints", "export", str(ck), "--out", str(onnx_path), "--parity", "8",
               *(["--flip-test"] if flip else []))
    assert f"flip test {'on' if flip else 'off'}" in out.stdout
    # parity line: every output within a thousandth (xy in px)
    line = next(x for x in out.stdout.splitlines() if x.startswith("max |torch"))
    diffs = [float(tok.rstrip(",")) for tok in line.split(":")[1].split()[1::2]]
    assert diffs and max(diffs) <= 1e-3
    image, box = frame_file
    doc = json.loads(_rsu("keypoints", "predict", "--image", str(image), "--box",
                          *map(str, box), "--model", str(onnx_path), "--json").stdout)
    assert len(doc) == 1 and len(doc[0]["keypoints"]) == 12


def test_export_of_a_missing_checkpoint_exits_2_naming_it(tmp_path):
    pytest.importorskip("torch")
    r = _rsu("keypoints", "export", str(tmp_path / "nope.pt"), "--out", str(tmp_path / "x.onnx"),
             check=False)
    assert r.returncode == 2 and "nope.pt" in r.stderr


def test_train_init_from_the_shipped_onnx_writes_a_checkpoint_that_reproduces_it(tmp_path):
    """``rsu keypoints train --init keypoints/models/keypoints.onnx`` starts from the
    networks rebuilt out of the ONNX file (OUT/init.pt); a .pt is taken as it is."""
    pytest.importorskip("torch")
    from keypoints.export import parity
    from keypoints.train import load_trained
    from rsu.cli.keypoints import _init_checkpoint
    from rsu.errors import InputError
    from rsu.sim.crops import iter_crops

    init = _init_checkpoint(DEFAULT_MODEL, tmp_path, 64)
    assert init == tmp_path / "init.pt"
    hg, graph, summary = load_trained(init)
    assert summary["imported_from"] == str(DEFAULT_MODEL)
    imgs = np.stack([cv2.resize(c.image, (64, 64), interpolation=cv2.INTER_AREA)
                     for c in iter_crops(16, seed=5, size=96)])  # not the import's crops
    assert parity(hg, graph, DEFAULT_MODEL, imgs, flip_test=True)["xy"] < 1e-3
    assert _init_checkpoint(init, tmp_path / "other", 64) == init
    with pytest.raises(InputError, match=r"missing\.onnx not found"):
        _init_checkpoint(tmp_path / "missing.onnx", tmp_path, 64)
