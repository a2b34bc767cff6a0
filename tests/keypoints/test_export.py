from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from keypoints.data import stack_examples  # noqa: E402
from keypoints.export import export_onnx, parity  # noqa: E402
from keypoints.gnn import GraphConfig, KeypointGraph  # noqa: E402
from keypoints.hourglass import HourglassConfig, KeypointHourglass  # noqa: E402
from keypoints.infer import KeypointPredictor  # noqa: E402


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    torch.manual_seed(0)
    hg = KeypointHourglass(HourglassConfig(channels=16, order=2)).eval()
    for head in hg.heads:  # random, peaky heat maps so decoding is exercised
        torch.nn.init.normal_(head.weight, std=0.5)
    g = KeypointGraph(GraphConfig(hidden=32, layers=2, heads=4)).eval()
    torch.nn.init.normal_(g.loc_head.weight, std=0.1)
    path = export_onnx(hg, g, tmp_path_factory.mktemp("m") / "tiny.onnx")
    return hg, g, path


def test_onnx_matches_torch_within_a_thousandth_of_a_pixel(tiny, fake_crops):
    hg, g, path = tiny
    images = stack_examples(fake_crops[:16], 64)["image"]
    diff = parity(hg, g, path, images)
    assert diff["xy"] <= 1e-3 and diff["xy_hourglass"] <= 1e-3
    assert diff["vis_prob"] <= 1e-4 and diff["class_prob"] <= 1e-4


def test_metadata_and_dynamic_batch(tiny):
    _, _, path = tiny
    pred = KeypointPredictor(path)
    assert pred.input_size == 64 and pred.margin == pytest.approx(0.1)
    assert json.loads(pred.metadata["classes"])[0] == "car"
    for n in (1, 5):
        out = pred.run_crops(np.zeros((n, 64, 64, 3), np.uint8))
        assert out["xy"].shape == (n, 12, 2) and out["class_prob"].shape == (n, 6)
        np.testing.assert_allclose(out["class_prob"].sum(1), 1.0, atol=1e-5)


def test_flip_test_export_is_mirror_equivariant(tiny, fake_crops, tmp_path):
    """With flip test-time augmentation the hourglass answer for a mirrored crop is the
    mirrored answer with left and right swapped, and the class does not change."""
    from keypoints.schema import flip_permutation

    hg, g, _ = tiny
    path = export_onnx(hg, g, tmp_path / "flip.onnx", flip_test=True)
    pred = KeypointPredictor(path)
    assert pred.metadata["flip_test"] == "true"
    images = stack_examples(fake_crops[:6], 64)["image"]
    a = pred.run_crops(images)
    b = pred.run_crops(np.ascontiguousarray(images[:, :, ::-1]))
    mirrored = a["xy_hourglass"][:, list(flip_permutation())].copy()
    mirrored[..., 0] = 63.0 - mirrored[..., 0]
    np.testing.assert_allclose(b["xy_hourglass"], mirrored, atol=1e-3)
    np.testing.assert_allclose(b["class_prob"], a["class_prob"], atol=1e-5)
    diff = parity(hg, g, path, images, flip_test=True)
    assert diff["xy"] <= 1e-3 and diff["class_prob"] <= 1e-4
