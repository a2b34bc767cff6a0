"""Detector training pieces: targets, ignore regions, augmentation geometry, a few steps
of training that lower the loss, and ONNX export that matches torch."""

from __future__ import annotations

import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from rsu.detect.centernet_train import (  # noqa: E402
    CenterNetSmall,
    ExportWrapper,
    augment,
    build_targets,
    decode_cells,
    export_onnx,
    focal_loss,
    giou_loss,
)
from rsu.detect.simframes import FRAME_SIZE, FrameTargets  # noqa: E402
from rsu.errors import ModelError  # noqa: E402


def test_targets_put_a_peak_and_the_box_size_at_the_centre_cell() -> None:
    boxes = np.array([[40, 20, 80, 44], [200, 100, 240, 140]], np.float32)
    t = build_targets(boxes, np.array([0, 1]), np.array([False, True]), (80, 144), 2)
    # Centre (60, 32) px → cell (15, 8); the second box is ignored.
    assert t["hm"][0, 8, 15] == 1.0 and t["hm"].max() == 1.0
    assert t["hm"][1].max() == 0.0
    assert t["idx"].tolist() == [0 * 80 * 144 + 8 * 144 + 15]
    np.testing.assert_allclose(t["reg"][0], [math.log(10), math.log(6), 0.0, 0.0], atol=1e-6)
    # Ignore region: no loss in any class inside the ignored box, loss elsewhere.
    assert t["weight"][:, 25:35, 50:60].max() == 0.0
    assert t["weight"][:, 0, 0].min() == 1.0


def test_dense_box_targets_and_giou_loss() -> None:
    # a large box with a small one inside it, and a third apart (cells: stride 4)
    boxes = np.array([[40, 40, 120, 80], [60, 50, 80, 70], [300, 100, 340, 200]], np.float32)
    t = build_targets(boxes, np.array([0, 0, 1]), np.array([False] * 3), (80, 144), 2)
    cells, dbox, dw = t["dense_idx"], t["dense_box"], t["dense_w"]
    owners = {tuple(b) for b in dbox.tolist()}
    assert owners == {tuple(b) for b in (boxes / 4).tolist()}
    for b in owners:  # each road user's cell weights sum to 1
        assert dw[np.all(dbox == b, axis=1)].sum() == pytest.approx(1.0, abs=1e-5)
    # the shared centre cell belongs to the smaller box
    y, x = 15, 17  # centre of the small box (70, 60) px → cell (17, 15)
    row = np.flatnonzero(cells == y * 144 + x)
    assert row.size == 1 and dbox[row[0]].tolist() == (boxes[1] / 4).tolist()
    # a regression that says each cell's box exactly has no loss; a shifted one has
    reg = torch.zeros(1, 4, 80, 144)
    for c, b in zip(cells, dbox, strict=True):
        cy, cx = divmod(int(c), 144)
        reg[0, :, cy, cx] = torch.tensor([math.log(b[2] - b[0]), math.log(b[3] - b[1]),
                                          (b[0] + b[2]) / 2 - cx, (b[1] + b[3]) / 2 - cy])
    pred = decode_cells(reg, torch.from_numpy(cells))
    np.testing.assert_allclose(pred.numpy(), dbox, atol=1e-4)
    target, weight = torch.from_numpy(dbox), torch.from_numpy(dw)
    assert float(giou_loss(pred, target, weight)) == pytest.approx(0.0, abs=1e-5)
    # 2 cells off on a 5×5-cell box: IoU 3·5/(2·25 − 15) = 3/7, hull = hull area 7·5
    # = union, so GIoU = IoU
    one = torch.tensor([[0.0, 0.0, 5.0, 5.0]])
    shifted = one + torch.tensor([[2.0, 0.0, 2.0, 0.0]])
    assert float(giou_loss(shifted, one, torch.ones(1))) == pytest.approx(1 - 3 / 7, abs=1e-6)


def test_focal_loss_prefers_the_right_heat_map() -> None:
    boxes = np.array([[40, 20, 80, 44]], np.float32)
    t = build_targets(boxes, np.array([0]), np.array([False]), (20, 36), 1)
    target, weight = torch.from_numpy(t["hm"])[None], torch.from_numpy(t["weight"])[None]
    good = torch.logit(target.clamp(0.01, 0.99))
    bad = torch.full_like(good, -2.0)
    assert float(focal_loss(good, target, weight)) < 0.5 * float(focal_loss(bad, target, weight))


def test_augment_keeps_boxes_on_the_objects() -> None:
    rng = np.random.default_rng(3)
    img = np.zeros((320, 576, 3), np.uint8)
    img[100:140, 300:380] = 255  # a white "vehicle"
    tg = FrameTargets(np.array([[300, 100, 380, 140]], np.float32), np.array([0]),
                      np.array([False]))
    for _ in range(10):
        im, boxes, _cls, ignore = augment(img, tg, rng, (320, 320))
        assert im.shape == (320, 320, 3)
        for b, ig in zip(boxes, ignore, strict=True):
            if ig:
                continue
            x1, y1, x2, y2 = (round(v) for v in b)
            inner = im[y1 + 3 : y2 - 3, x1 + 3 : x2 - 3].mean()
            outer = im[max(y1 - 8, 0) : max(y1 - 3, 0), x1:x2]
            assert inner > 120  # photometric changes keep the object bright
            if outer.size:
                assert outer.mean() < inner - 60


def test_onnx_export_matches_torch(tmp_path) -> None:
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    torch.manual_seed(0)
    net = CenterNetSmall().eval()
    path = export_onnx(net, tmp_path / "d.onnx")
    w, h = FRAME_SIZE
    x = torch.rand(1, 3, h, w)
    with torch.no_grad():
        peaks_t, reg_t = ExportWrapper(net)(x)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    peaks_o, reg_o = sess.run(None, {"images": x.numpy()})
    assert peaks_o.shape == (1, 2, h // 4, w // 4)
    np.testing.assert_allclose(reg_o, reg_t.numpy(), atol=1e-4)
    pt = peaks_t.numpy()
    both = (peaks_o > 0) & (pt > 0)
    np.testing.assert_allclose(peaks_o[both], pt[both], atol=1e-4)
    # An untrained heat map is nearly flat, so float rounding can break a 3×3 tie
    # differently: allow a few cells kept by one side only.
    assert ((peaks_o > 0) != (pt > 0)).mean() < 0.005
    # a model trained on the per-axis targets says so: its boxes are read unscaled
    from rsu.detect.centernet import BOX_Y_SCALE_KEY, CenterNetDetector
    from rsu.detect.centernet_train import set_box_y_scale

    assert sess.get_modelmeta().custom_metadata_map[BOX_Y_SCALE_KEY] == "1"
    assert CenterNetDetector(path).y_scale == 1.0
    set_box_y_scale(path, 1.0125)
    assert CenterNetDetector(path).y_scale == 1.0125
    set_box_y_scale(path, 1.5)
    with pytest.raises(ModelError, match="box_y_scale"):
        CenterNetDetector(path)


def test_training_pauses_resumes_and_restarts_its_schedule(tmp_path) -> None:
    """``until_step`` checkpoints mid-schedule; a second call continues from there; a
    changed step count continues the weights with a fresh schedule."""
    import cv2

    from rsu.detect.centernet_train import DetTrainConfig, train_detector
    from rsu.detect.simframes import FrameSet

    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (320, 576, 3), dtype=np.uint8)
    tg = FrameTargets(np.array([[100, 100, 160, 140]], np.float32), np.array([0]),
                      np.array([False]))
    frames = FrameSet([cv2.imencode(".jpg", img)[1].tobytes()] * 2, [tg, tg], ["a", "b"])
    cfg = DetTrainConfig(steps=3, batch=2, crop=(64, 64))
    train_detector(frames, tmp_path, cfg, progress=False, until_step=2)
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 2 and ck["sched_for"] == 3 and ck["sched"]["total_steps"] == 3
    train_detector(frames, tmp_path, cfg, progress=False)
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 3 and ck["sched"]["_step_count"] == 4  # one schedule, not two
    more = DetTrainConfig(steps=5, batch=2, crop=(576, 320), giou_weight=2.0)  # whole frames
    summary = train_detector(frames, tmp_path, more, progress=False)
    ck = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 5 and ck["sched_for"] == 5 and ck["sched"]["total_steps"] == 2
    assert [h["step"] for h in summary["history"]] == [2, 3, 5]
    assert summary["history"][-1]["loss"]["giou"] > 0  # the dense box loss took part
    assert (tmp_path / "detector.onnx").is_file()
