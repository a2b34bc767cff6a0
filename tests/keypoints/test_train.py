from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from keypoints.gnn import GraphConfig  # noqa: E402
from keypoints.hourglass import HourglassConfig  # noqa: E402
from keypoints.train import TrainConfig, load_trained, train  # noqa: E402


def _cfg(out, epochs, **kw):
    return TrainConfig(
        out=str(out),
        epochs=epochs,
        gnn_epochs=5,
        gnn_passes=1,
        batch=16,
        threads=1,
        hourglass=HourglassConfig(channels=16, order=2),
        graph=GraphConfig(32, 1, 4),
        **kw,
    )


def test_train_writes_model_checkpoint_and_resumes(tmp_path, fake_crops):
    tr, va = fake_crops[:64], fake_crops[150:182]
    s1 = train(_cfg(tmp_path, 1), progress=False, train_crops=tr, val_crops=va)
    assert (tmp_path / "checkpoint.pt").is_file() and (tmp_path / "model.pt").is_file()
    assert json.loads((tmp_path / "summary.json").read_text())["epochs"] == 1
    assert {"visible", "occluded", "by_invisible"} <= set(s1["val_graph"])
    s2 = train(_cfg(tmp_path, 2), resume=True, progress=False, train_crops=tr, val_crops=va)
    epochs = [h["epoch"] for h in s2["history"] if h["stage"] == "hourglass"]
    assert epochs == [1, 2]  # epoch 1 came from the checkpoint, not rerun
    hg, _, summary = load_trained(tmp_path / "model.pt")
    assert summary["epochs"] == 2
    out = hg(torch.zeros(1, 3, 64, 64))
    assert out["xy"].shape == (1, 12, 2)


@pytest.mark.slow
def test_training_learns_the_drawn_vehicles(tmp_path):
    from keypoints.data import LabeledCrop
    from tests.keypoints.synthetic import synthetic_crops

    tr = [LabeledCrop.from_sample(c) for c in synthetic_crops(1500, seed=11)]
    va = [LabeledCrop.from_sample(c) for c in synthetic_crops(150, seed=12)]
    cfg = TrainConfig(
        out=str(tmp_path),
        epochs=4,
        gnn_epochs=10,
        gnn_passes=1,
        threads=1,
        hourglass=HourglassConfig(channels=32, order=3),
    )
    s = train(cfg, progress=False, train_crops=tr, val_crops=va)
    # predicting the crop centre scores ~0.05 visible PCK@0.1 on these crops; this short
    # run reached 0.48 when written
    assert s["val_hourglass"]["visible"]["0.1"] > 0.3
    assert np.isfinite(s["val_graph"]["occluded"]["0.1"])
