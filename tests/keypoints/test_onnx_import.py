"""Rebuilding trainable torch networks from an exported keypoint model (fine-tuning)."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from keypoints.errors import ModelError  # noqa: E402
from keypoints.export import export_onnx, parity  # noqa: E402
from keypoints.gnn import GraphConfig, KeypointGraph  # noqa: E402
from keypoints.hourglass import HourglassConfig, KeypointHourglass  # noqa: E402
from keypoints.onnx_import import import_onnx, save_checkpoint  # noqa: E402
from keypoints.train import TrainConfig, load_trained, train  # noqa: E402

SMALL_HG = HourglassConfig(channels=16, order=2)
SMALL_GRAPH = GraphConfig(32, 1, 4)


def _trained_like(seed: int, images: np.ndarray) -> tuple[KeypointHourglass, KeypointGraph]:
    """Random networks whose batch norms hold non-trivial statistics, as after training,
    and whose heat maps peak near 1 on ``images`` as a trained model's do (far larger
    peaks make the soft-argmax a hard argmax that float rounding can flip)."""
    gen = torch.Generator().manual_seed(seed)
    hg, graph = KeypointHourglass(SMALL_HG), KeypointGraph(SMALL_GRAPH)
    with torch.no_grad():
        for p in list(hg.parameters()) + list(graph.parameters()):
            p.add_(0.3 * torch.randn(p.shape, generator=gen))
        for m in hg.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.randn(m.num_features, generator=gen))
                m.running_var.copy_(0.2 + torch.rand(m.num_features, generator=gen))
        x = torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2), np.float32))
        peak = hg.eval()(x)["heatmaps"][-1].abs().amax()
        hg.heads[0].weight.div_(peak)
        hg.heads[0].bias.div_(peak)
    return hg.eval(), graph.eval()


def _images(fake_crops, n: int = 48) -> np.ndarray:
    import cv2

    return np.stack([cv2.resize(c.image, (64, 64), interpolation=cv2.INTER_AREA)
                     for c in fake_crops[:n]])


@pytest.mark.parametrize("flip_test", [False, True])
def test_the_imported_networks_compute_what_the_onnx_file_computes(tmp_path, fake_crops,
                                                                   flip_test):
    hg, graph = _trained_like(3, _images(fake_crops))
    path = export_onnx(hg, graph, tmp_path / "m.onnx", flip_test=flip_test)
    imgs = _images(fake_crops)
    ihg, igraph, flip = import_onnx(path, imgs, SMALL_HG, SMALL_GRAPH)
    assert flip is flip_test
    diff = parity(ihg, igraph, path, imgs, flip_test=flip_test)
    # float32 folding and re-splitting of the batch norms: well under 1e-3 px
    assert diff["xy"] < 1e-3 and diff["xy_hourglass"] < 1e-3
    assert diff["class_prob"] < 1e-4 and diff["vis_prob"] < 1e-4
    # the graph network's weights come back exactly (no folding there)
    for (k, a), b in zip(graph.state_dict().items(), igraph.state_dict().values(), strict=True):
        assert torch.allclose(a, b, atol=1e-6), k


def test_imported_batch_norms_hold_the_data_statistics(tmp_path, fake_crops):
    """Train mode must normalise by statistics close to the stored ones: the running
    mean of the stem's batch norm is the mean of its convolution's output on the crops."""
    hg, graph = _trained_like(4, _images(fake_crops))
    path = export_onnx(hg, graph, tmp_path / "m.onnx")
    imgs = _images(fake_crops)
    ihg, _, _ = import_onnx(path, imgs, SMALL_HG, SMALL_GRAPH)
    conv, bn = ihg.stem[0][0], ihg.stem[0][1]
    x = torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 3, 1, 2), np.float32))
    with torch.no_grad():
        z = conv(x * (1.0 / 255.0) - 0.5)
    assert torch.allclose(bn.running_mean, z.mean(dim=(0, 2, 3)), atol=1e-4)
    assert torch.allclose(bn.running_var, z.var(dim=(0, 2, 3), unbiased=False), rtol=1e-3)


def test_a_model_of_another_architecture_is_refused(tmp_path, fake_crops):
    hg, graph = _trained_like(5, _images(fake_crops))
    path = export_onnx(hg, graph, tmp_path / "m.onnx")
    with pytest.raises(ModelError, match="graph differs"):
        import_onnx(path, _images(fake_crops, 8), HourglassConfig(channels=16, order=1),
                    SMALL_GRAPH)


def test_a_corrupt_file_is_refused(tmp_path, fake_crops):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelError, match=r"bad\.onnx: not a readable"):
        import_onnx(bad, _images(fake_crops, 8), SMALL_HG, SMALL_GRAPH)
    with pytest.raises(ModelError, match="not found"):
        import_onnx(tmp_path / "missing.onnx", _images(fake_crops, 8), SMALL_HG, SMALL_GRAPH)


def test_a_fine_tune_starts_from_the_imported_weights(tmp_path, fake_crops):
    hg, graph = _trained_like(6, _images(fake_crops))
    path = export_onnx(hg, graph, tmp_path / "m.onnx")
    ihg, igraph, _ = import_onnx(path, _images(fake_crops), SMALL_HG, SMALL_GRAPH)
    init = save_checkpoint(ihg, igraph, tmp_path / "init.pt", str(path))
    cfg = TrainConfig(out=str(tmp_path / "run"), epochs=1, gnn_epochs=1, gnn_passes=1,
                      batch=16, threads=1, lr=1e-12, gnn_lr=1e-12, hourglass=SMALL_HG,
                      graph=SMALL_GRAPH, init=str(init))
    train(cfg, progress=False, train_crops=fake_crops[:32], val_crops=fake_crops[150:166])
    thg, tgraph, _ = load_trained(tmp_path / "run" / "model.pt")
    # at a vanishing learning rate the weights stay those of the init (random weights
    # would differ by O(0.1)); only the batch norms' running statistics move
    for k, v in ihg.state_dict().items():
        if "running" not in k and "num_batches" not in k:
            assert torch.allclose(v, thg.state_dict()[k], atol=1e-6), k
    for k, v in igraph.state_dict().items():
        assert torch.allclose(v, tgraph.state_dict()[k], atol=1e-6), k


def test_an_init_of_another_architecture_is_refused(tmp_path, fake_crops):
    hg, graph = _trained_like(7, _images(fake_crops))
    init = save_checkpoint(hg, graph, tmp_path / "init.pt", "test")
    cfg = TrainConfig(out=str(tmp_path / "run"), epochs=1, gnn_epochs=1, batch=16,
                      threads=1, hourglass=HourglassConfig(channels=32, order=2),
                      graph=SMALL_GRAPH, init=str(init))
    with pytest.raises(ModelError, match="init"):
        train(cfg, progress=False, train_crops=fake_crops[:16], val_crops=fake_crops[150:158])


def test_the_shipped_model_can_be_fine_tuned(fake_crops):
    """The shipped file maps onto today's architecture code (``rsu keypoints train --init
    keypoints/models/keypoints.onnx`` depends on it) and computes the same keypoints."""
    from keypoints.infer import DEFAULT_MODEL

    imgs = _images(fake_crops, 64)
    hg, graph, flip = import_onnx(DEFAULT_MODEL, imgs)
    assert flip  # shipped with the flip test built in (MODEL_CARD.md)
    assert parity(hg, graph, DEFAULT_MODEL, imgs, flip_test=flip)["xy"] < 1e-3
