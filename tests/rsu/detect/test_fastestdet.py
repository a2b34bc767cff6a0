from __future__ import annotations

import numpy as np
import pytest

from rsu.detect import create_detector
from rsu.detect.fastestdet import (
    COCO_TO_PROJECT,
    ENV_VAR,
    FastestDetDetector,
    decode_fastestdet,
    resolve_model_path,
)
from rsu.detections import CLASS_IDS, box_iou
from rsu.errors import ModelError

# Hand-drawn boxes (xyxy px) around clearly visible cars, checked on 4x zooms of the frames.
HAND_BOXES = [
    ("video03.avi", 100, [146, 48, 190, 90]),  # white van, upper middle
    ("video03.avi", 300, [20, 162, 100, 232]),  # silver car, lower left
    ("video02.avi", 100, [166, 152, 215, 194]),  # dark SUV, spare wheel on the back
    ("video02.avi", 300, [186, 141, 226, 177]),  # white hatchback, lower middle
]


@pytest.fixture(scope="module")
def detector(fastestdet_path):
    return FastestDetDetector(fastestdet_path, threads=1)


# --- decoding on a constructed output tensor ----------------------------------------
def _logit(p: float) -> float:
    return float(np.log(p / (1 - p)))


def test_decode_known_cell():
    """One cell (gx=11, gy=5) holding a car: box from the DESIGN.md formulas."""
    out = np.zeros((1, 85, 22, 22), np.float32)
    out[0, 5:, :, :] = 1 / 80  # uniform class scores elsewhere
    gx, gy = 11, 5
    out[0, 0, gy, gx] = 0.9
    out[0, 1, gy, gx] = np.arctanh(0.5)  # cx = (11 + 0.5) / 22
    out[0, 2, gy, gx] = np.arctanh(-0.25)  # cy = (5 - 0.25) / 22
    out[0, 3, gy, gx] = _logit(0.2)  # w = 0.2
    out[0, 4, gy, gx] = _logit(0.1)  # h = 0.1
    out[0, 5:, gy, gx] = 0.0
    out[0, 5 + 2, gy, gx] = 0.8  # COCO 2 = car
    det = decode_fastestdet(out, (640, 480), score_threshold=0.5)
    assert len(det) == 1
    cx, cy = 11.5 / 22 * 640, 4.75 / 22 * 480
    np.testing.assert_allclose(det.xyxy[0], [cx - 64, cy - 24, cx + 64, cy + 24], atol=1e-3)
    assert det.confidence[0] == pytest.approx(0.9**0.6 * 0.8**0.4, rel=1e-5)
    assert det.class_name.tolist() == ["car"]


def test_decode_drops_unmapped_classes_and_suppresses_duplicates():
    out = np.zeros((85, 22, 22), np.float32)
    for gx, cls, obj in ((3, 14, 0.95), (10, 2, 0.9), (11, 7, 0.8)):  # bird, car, truck
        out[0, 8, gx] = obj
        out[3:5, 8, gx] = 0.0  # w = h = 0.5: the car and truck boxes overlap heavily
        out[5 + cls, 8, gx] = 0.9
    det = decode_fastestdet(out, (352, 352), score_threshold=0.3)
    assert det.class_name.tolist() == ["car"]  # bird unmapped, truck suppressed (agnostic)
    both = decode_fastestdet(out, (352, 352), score_threshold=0.3, agnostic_nms=False)
    assert sorted(both.class_name.tolist()) == ["car", "truck"]


def test_decode_rejects_wrong_shape():
    with pytest.raises(ModelError, match=r"\(1, 5\+nc, G, G\)"):
        decode_fastestdet(np.zeros((1, 85, 22, 11)), (10, 10))


def test_class_map_targets_project_classes():
    assert set(COCO_TO_PROJECT.values()) <= set(CLASS_IDS)
    assert COCO_TO_PROJECT[2] == "car" and COCO_TO_PROJECT[0] == "pedestrian"


# --- model path ---------------------------------------------------------------------
def test_model_path_from_env_or_error(monkeypatch, tmp_path, fastestdet_path):
    monkeypatch.delenv(ENV_VAR, raising=False)
    with pytest.raises(ModelError, match=ENV_VAR):
        resolve_model_path()
    with pytest.raises(ModelError, match="not found"):
        resolve_model_path(tmp_path / "missing.onnx")
    monkeypatch.setenv(ENV_VAR, str(fastestdet_path))
    assert resolve_model_path() == fastestdet_path
    det = create_detector("fastestdet", threads=1)
    assert det.name == "fastestdet"
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot load"):
        FastestDetDetector(bad)


# --- the real model on real frames --------------------------------------------------
@pytest.mark.parametrize(("clip", "index", "box"), HAND_BOXES)
def test_real_frames_find_hand_labelled_cars(detector, clip_frames, clip, index, box):
    """Each hand-labelled car is found as a car, conf >= 0.5, IoU >= 0.6 with the label."""
    det = detector.detect(clip_frames[clip][index])
    cars = det[det.class_name == "car"]
    assert len(cars), f"no car in {clip} frame {index}"
    iou = box_iou([box], cars.xyxy)[0]
    best = int(np.argmax(iou))
    assert iou[best] >= 0.6, f"best IoU {iou[best]:.2f} with {cars.xyxy[best].tolist()}"
    assert cars.confidence[best] >= 0.5


@pytest.mark.parametrize("clip", ["video02.avi", "video03.avi"])
def test_real_clips_boxes_plausible(detector, clip_frames, clip):
    """Over every 20th of the first 400 frames (20 frames): a car in >= 90 % of them;
    car boxes inside the frame with a vehicle-like aspect (w/h in [0.4, 2.5]) for >= 95 %
    and smaller than 15 % of the frame for >= 90 %; the input frame is not modified."""
    n_with_car, aspects, areas = 0, [], []
    for i in range(0, 400, 20):
        frame = clip_frames[clip][i]
        before = frame.copy()
        det = detector.detect(frame)
        np.testing.assert_array_equal(frame, before)
        cars = det[det.class_name == "car"]
        n_with_car += len(cars) > 0
        xy = cars.xyxy
        assert np.all(xy[:, :2] >= 0) and np.all(xy[:, 2] <= 320) and np.all(xy[:, 3] <= 240)
        w, h = xy[:, 2] - xy[:, 0], xy[:, 3] - xy[:, 1]
        aspects += (w / h).tolist()
        areas += (w * h / (320 * 240)).tolist()
    assert n_with_car >= 18
    aspects, areas = np.array(aspects), np.array(areas)
    assert np.mean((aspects >= 0.4) & (aspects <= 2.5)) >= 0.95
    assert np.mean(areas < 0.15) >= 0.9


def test_large_frame_boxes_scale_with_the_frame(detector, clip_frames):
    """A 4x upscaled frame (1280x960) gives the same boxes x4 (within 4 px, i.e. 1 px at
    the original size): decoding uses fractions of the frame."""
    import cv2

    frame = clip_frames["video03.avi"][100]
    small = detector.detect(frame)
    big = detector.detect(cv2.resize(frame, (1280, 960), interpolation=cv2.INTER_LINEAR))
    top = small[small.confidence >= 0.6]
    assert len(top)
    iou = box_iou(top.xyxy * 4, big.xyxy)
    j = iou.argmax(axis=1)
    np.testing.assert_allclose(big.xyxy[j], top.xyxy * 4, atol=4.0)
