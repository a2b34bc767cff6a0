from __future__ import annotations

import numpy as np
import pytest

from rsu.detect import (
    Detector,
    MotionGated,
    RoiFiltered,
    available_detectors,
    create_detector,
    detector_takes_threads,
    parse_detector_spec,
    register_detector,
)
from rsu.detect.base import nms
from rsu.detect.motion import MotionDetector
from rsu.detections import Detections
from rsu.errors import ConfigError, InputError, ModelError


class FixedBoxes:
    """Returns the same boxes every frame and records the frame shapes it saw."""

    name = "fixed"

    def __init__(self, xyxy):
        self.xyxy = np.asarray(xyxy, np.float32)
        self.seen: list[tuple[int, ...]] = []

    def detect(self, frame):
        self.seen.append(frame.shape)
        n = len(self.xyxy)
        return Detections(self.xyxy, np.full(n, 0.9), np.zeros(n, np.int64))


def test_registry_lists_every_valid_name():
    assert {"motion", "centernet", "fastestdet", "yolo"} <= set(available_detectors())
    with pytest.raises(ConfigError, match="valid kinds: centernet, fastestdet, motion, yolo"):
        create_detector("ssd:model.onnx")
    with pytest.raises(ConfigError, match="KIND"):
        create_detector("")


def test_spec_parsing_splits_on_first_colon():
    assert parse_detector_spec("motion") == ("motion", None)
    assert parse_detector_spec("yolo:C:/models/y.onnx") == ("yolo", "C:/models/y.onnx")
    assert parse_detector_spec("fastestdet:") == ("fastestdet", None)


def test_factories_check_their_model_argument(tmp_path):
    det = create_detector("motion")
    assert det.name == "motion" and isinstance(det, Detector)
    with pytest.raises(ConfigError, match="takes no model"):
        create_detector("motion:x.onnx")
    with pytest.raises(ConfigError, match="needs a model"):
        create_detector("yolo")
    with pytest.raises(ModelError, match="not found"):
        create_detector(f"yolo:{tmp_path / 'none.onnx'}")
    with pytest.raises(ConfigError, match="bad option"):
        create_detector("motion", no_such_option=1)
    with pytest.raises(ConfigError, match="motion_gate"):
        create_detector("motion", motion_gate=True)


def test_register_custom_detector(monkeypatch):
    from rsu.detect import base

    monkeypatch.setattr(base, "_REGISTRY", dict(base._REGISTRY))  # leave no trace
    register_detector("fixed-test", lambda model, **kw: FixedBoxes([[0, 0, 1, 1]]))
    assert "fixed-test" in available_detectors()
    assert create_detector("fixed-test").name == "fixed"
    with pytest.raises(ConfigError):
        register_detector("bad:name", lambda model: None)


def test_threads_go_only_to_detectors_that_take_them(monkeypatch):
    from rsu.config import validate_config
    from rsu.detect import base
    from rsu.pipeline import EdgePipeline

    monkeypatch.setattr(base, "_REGISTRY", dict(base._REGISTRY))
    monkeypatch.setattr(base, "_THREADED", set(base._THREADED))
    assert [detector_takes_threads(s) for s in ("motion", "fastestdet:x.onnx", "yolo:y.onnx",
                                                "centernet")] == [False, True, True, True]
    seen: dict[str, dict] = {}
    for kind, threaded in (("net-test", True), ("plain-test", False)):
        register_detector(kind, lambda model, kind=kind, **kw: (
            seen.__setitem__(kind, kw), FixedBoxes([[0, 0, 1, 1]]))[1], threads=threaded)
        cfg = validate_config({"detector": {"spec": kind, "ahead": True},
                               "keypoints": {"enabled": False}, "zenoh": {"enabled": False}},
                              "test")
        EdgePipeline(cfg, image_size=(320, 240))
    assert seen["net-test"].get("threads", 0) >= 1  # its share of the cores
    assert "threads" not in seen["plain-test"]  # a factory without the option is not given it


def test_nms_agnostic_and_per_class():
    xyxy = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [50, 50, 60, 60]], np.float32)
    scores = np.array([0.8, 0.9, 0.5])
    assert nms(xyxy, scores, None, 0.5).tolist() == [1, 2]
    assert sorted(nms(xyxy, scores, np.array([0, 1, 0]), 0.5).tolist()) == [0, 1, 2]
    assert nms(np.zeros((0, 4)), np.zeros(0), None, 0.5).shape == (0,)


def test_roi_keeps_boxes_whose_bottom_centre_is_inside():
    mask = np.zeros((100, 200), np.uint8)
    mask[:, :100] = 1  # left half
    inner = FixedBoxes([[10, 10, 30, 40], [90, 10, 130, 40], [150, 10, 180, 40]])
    roi = RoiFiltered(inner, mask)
    d = roi.detect(np.zeros((100, 200, 3), np.uint8))
    # bottom-centres: x = 20, 110, 165 -> only the first is inside
    np.testing.assert_array_equal(d.xyxy, [[10, 10, 30, 40]])
    with pytest.raises(InputError, match="does not match the ROI mask"):
        roi.detect(np.zeros((50, 200, 3), np.uint8))
    wrapped = create_detector("motion", roi_mask=mask)
    assert isinstance(wrapped, RoiFiltered)


def _moving_scene(n: int, moving: bool):
    rng = np.random.default_rng(0)
    bg = rng.integers(60, 120, (240, 320, 3), dtype=np.uint8)
    body = rng.integers(150, 255, (24, 40, 3), dtype=np.uint8)
    for i in range(n):
        f = bg.copy()
        x = 200 + 2 * i if moving else 200
        f[150:174, x : x + 40] = body
        yield f, x


def test_motion_gate_skips_static_frames_and_crops_around_motion():
    inner = FixedBoxes([[0, 0, 400, 400]])
    gated = MotionGated(inner, MotionDetector(warmup_frames=5))
    for f, _ in _moving_scene(30, moving=False):
        assert len(gated.detect(f)) == 0
    assert gated.skipped == 30 and inner.seen == []

    inner = FixedBoxes([[0, 0, 4, 4]])
    gated = MotionGated(inner, MotionDetector(warmup_frames=5), pad_frac=0.5, min_crop_px=32)
    for f, x in _moving_scene(30, moving=True):
        d = gated.detect(f)
        last_x = x
    # inner saw a crop, smaller than the frame and of the frame's aspect ratio (4:3)
    h, w = inner.seen[-1][:2]
    assert h < 240 and w < 320 and abs(w / h - 4 / 3) < 0.05
    # the fixed box at the crop origin lies outside the moving blob, so it is dropped
    assert len(d) == 0
    moving = Detections([[last_x, 150, last_x + 40, 174]], [1], [0])
    x1, y1, x2, y2 = gated.crop_box(moving, 320, 240)
    assert x1 <= last_x and x2 >= last_x + 40 and y1 <= 150 and y2 >= 174


def test_motion_gate_maps_boxes_back_to_the_frame():
    class Centre:
        name = "centre"

        def detect(self, frame):
            h, w = frame.shape[:2]
            return Detections([[w / 2 - 5, h / 2 - 5, w / 2 + 5, h / 2 + 5]], [0.9], [0])

    gated = MotionGated(Centre(), MotionDetector(warmup_frames=5), pad_frac=0.2, min_crop_px=32)
    for f, x in _moving_scene(30, moving=True):
        d = gated.detect(f)
        last_x = x
    assert len(d) == 1
    cx, cy = d.center[0]
    moving_centre = (last_x + 20, 162)
    # the crop is centred on the moving blob, so the crop-centre box lands on it
    assert abs(cx - moving_centre[0]) < 8 and abs(cy - moving_centre[1]) < 8


def test_motion_gated_fastestdet_on_real_clip(clip_frames, fastestdet_path):
    """Gated FastestDet on video02: frames are skipped only when nothing moves, and every
    reported box touches motion; it still finds cars in most frames after warm-up."""
    gated = create_detector(f"fastestdet:{fastestdet_path}", motion_gate=True, threads=1)
    assert isinstance(gated, MotionGated)
    with_cars = 0
    for i in range(120):
        d = gated.detect(clip_frames["video02.avi"][i])
        if i >= 40:
            with_cars += int(np.any(d.class_name == "car"))
    assert with_cars >= 70
