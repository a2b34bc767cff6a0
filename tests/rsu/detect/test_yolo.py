from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from rsu.detect.yolo import (
    COCO_TO_PROJECT,
    PAD_VALUE,
    YoloDetector,
    decode_yolo,
    letterbox,
    letterbox_geometry,
)
from rsu.errors import ConfigError, ModelError

# Known objects in a 1280x720 frame: (xyxy px, COCO class, score)
FRAME_W, FRAME_H = 1280, 720
OBJECTS = [
    ([100.0, 200.0, 300.0, 350.0], 2, 0.91),  # car
    ([600.0, 100.0, 660.0, 300.0], 0, 0.80),  # person
    ([900.0, 400.0, 1250.0, 700.0], 7, 0.75),  # truck
    ([400.0, 500.0, 470.0, 560.0], 3, 0.60),  # motorcycle
    ([700.0, 500.0, 900.0, 650.0], 5, 0.55),  # bus
]


def _synthetic_output(lb, n_anchors: int = 8400, nc: int = 80) -> np.ndarray:
    """(1, 4+nc, N) as ultralytics exports it, for OBJECTS seen through letterbox ``lb``."""
    out = np.zeros((1, 4 + nc, n_anchors), np.float32)
    rng = np.random.default_rng(0)
    out[0, 4:, :] = rng.random((nc, n_anchors)) * 0.05  # background clutter below threshold
    out[0, :4, :] = rng.random((4, n_anchors)) * 50 + 10

    def put(j, xyxy, cls, score):
        x1, y1, x2, y2 = np.asarray(xyxy) * lb.scale + [lb.pad_x, lb.pad_y, lb.pad_x, lb.pad_y]
        out[0, :4, j] = [(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1]
        out[0, 4:, j] = 0.0
        out[0, 4 + cls, j] = score

    for k, (xyxy, cls, score) in enumerate(OBJECTS):
        put(100 + 37 * k, xyxy, cls, score)
        # a weaker duplicate shifted by 4 px, for NMS to remove
        dup = np.asarray(xyxy) + np.array([4, 2, 4, 2])
        put(5000 + 11 * k, dup, cls, score - 0.2)
    put(7000, [10, 10, 90, 90], 14, 0.95)  # a bird: not a project class
    put(7001, [500, 300, 560, 360], 2, 0.2)  # a car below the threshold
    return out


def test_letterbox_geometry_matches_ultralytics():
    lb = letterbox_geometry((1280, 720), (640, 640))
    assert lb.scale == pytest.approx(0.5)
    assert (lb.pad_x, lb.pad_y) == (0, 140)
    lb2 = letterbox_geometry((320, 240), (640, 640))
    assert lb2.scale == pytest.approx(2.0) and (lb2.pad_x, lb2.pad_y) == (0, 80)


def test_decode_recovers_known_boxes_after_letterbox_inversion():
    lb = letterbox_geometry((FRAME_W, FRAME_H), (640, 640))
    det = decode_yolo(_synthetic_output(lb), lb, score_threshold=0.35)
    assert len(det) == len(OBJECTS)  # duplicates suppressed, bird and weak car dropped
    order = np.argsort([-s for _, _, s in OBJECTS])
    for row, k in zip(det, order, strict=True):
        xyxy, cls, score = OBJECTS[k]
        np.testing.assert_allclose(row.xyxy, xyxy, atol=1e-3)
        assert row.class_name == COCO_TO_PROJECT[cls]
        assert row.confidence == pytest.approx(score, abs=1e-6)


def test_decode_custom_class_map_and_bad_shape():
    lb = letterbox_geometry((FRAME_W, FRAME_H), (640, 640))
    only_cars = decode_yolo(_synthetic_output(lb), lb, class_map={2: "car"})
    assert only_cars.class_name.tolist() == ["car"]
    with pytest.raises(ModelError, match=r"\(1, 4\+nc, N\)"):
        decode_yolo(np.zeros((1, 3, 10)), lb)


def test_letterbox_image_layout():
    frame = np.full((720, 1280, 3), (10, 20, 30), np.uint8)
    img, _ = letterbox(frame, (640, 640))
    assert img.shape == (640, 640, 3)
    assert (img[:140] == PAD_VALUE).all() and (img[500:] == PAD_VALUE).all()
    assert (img[140:500] == (10, 20, 30)).all()


class FakeSession:
    """Stands in for onnxruntime: fixed input spec, returns a prepared output."""

    def __init__(self, output, shape=(1, 3, 640, 640)):
        self.output = output
        self.shape = shape
        self.inputs: list[np.ndarray] = []

    def get_inputs(self):
        return [SimpleNamespace(name="images", shape=list(self.shape))]

    def run(self, names, feeds):
        self.inputs.append(feeds["images"])
        return [self.output]


def test_detector_end_to_end_with_fake_session():
    lb = letterbox_geometry((FRAME_W, FRAME_H), (640, 640))
    sess = FakeSession(_synthetic_output(lb))
    det = YoloDetector(session=sess, score_threshold=0.35)
    frame = np.full((FRAME_H, FRAME_W, 3), (10, 20, 30), np.uint8)
    out = det.detect(frame)
    blob = sess.inputs[0]
    assert blob.shape == (1, 3, 640, 640) and blob.dtype == np.float32
    # RGB order, /255, grey padding above the picture
    np.testing.assert_allclose(blob[0, :, 320, 320], [30 / 255, 20 / 255, 10 / 255], atol=1e-6)
    np.testing.assert_allclose(blob[0, :, 10, 320], [PAD_VALUE / 255] * 3, atol=1e-6)
    assert len(out) == len(OBJECTS)
    np.testing.assert_allclose(out.xyxy[0], OBJECTS[0][0], atol=1e-3)


def test_dynamic_input_uses_configured_size_and_errors():
    sess = FakeSession(np.zeros((1, 84, 10), np.float32), shape=(1, 3, "h", "w"))
    det = YoloDetector(session=sess, input_size=(320, 320))
    assert det.input_size == (320, 320)
    assert len(det.detect(np.zeros((240, 320, 3), np.uint8))) == 0
    with pytest.raises(ConfigError, match="needs a model"):
        YoloDetector()
    with pytest.raises(ConfigError, match="unknown classes"):
        YoloDetector(session=sess, class_map={2: "spaceship"})
    with pytest.raises(ModelError, match=r"\(1, 3, H, W\)"):
        YoloDetector(session=FakeSession(None, shape=(1, 640, 640, 3)))
