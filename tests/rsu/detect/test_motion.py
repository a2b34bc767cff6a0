from __future__ import annotations

import numpy as np
import pytest

from rsu.detect.fastestdet import FastestDetDetector
from rsu.detect.motion import MotionDetector
from rsu.detections import box_iou
from rsu.errors import ConfigError, InputError


def _scene(n: int, seed: int = 0, box: bool = True) -> list[tuple[np.ndarray, list[int]]]:
    """Static textured background with sensor noise; a textured 40x24 'vehicle' moving
    3 px/frame (a flat-coloured block would be learnt into the background where it
    overlaps itself from frame to frame)."""
    rng = np.random.default_rng(seed)
    bg = rng.integers(60, 120, (240, 320, 3), dtype=np.uint8)
    body = rng.integers(150, 255, (24, 40, 3), dtype=np.uint8)
    frames = []
    for i in range(n):
        f = np.clip(bg.astype(int) + rng.normal(0, 2, bg.shape), 0, 255).astype(np.uint8)
        x = 20 + 3 * i
        if box:
            f[100:124, x : x + 40] = body
        frames.append((f, [x, 100, x + 40, 124]))
    return frames


@pytest.mark.parametrize("method", ["mog2", "knn"])
def test_moving_block_found_with_tight_box(method):
    det = MotionDetector(method=method, warmup_frames=10)
    hits = 0
    for i, (frame, truth) in enumerate(_scene(70)):
        d = det.detect(frame)
        if i < 10:
            assert len(d) == 0  # still learning the background
            continue
        if i >= 30:
            assert len(d) == 1, f"frame {i}: {d.xyxy.tolist()}"
            np.testing.assert_allclose(d.xyxy[0], truth, atol=3.0)
            assert d.class_name.tolist() == ["vehicle"] and d.confidence[0] > 0.8
            hits += 1
    assert hits == 40


def test_static_scene_gives_nothing():
    det = MotionDetector(warmup_frames=10)
    found = [len(det.detect(f)) for f, _ in _scene(60, box=False)]
    assert sum(found[10:]) == 0


def test_large_frames_processed_downscaled_boxes_full_size():
    import cv2

    det = MotionDetector(warmup_frames=10, max_side=320)
    last = None
    for frame, truth in _scene(50):
        last = det.detect(cv2.resize(frame, (1280, 960), interpolation=cv2.INTER_NEAREST))
        last_truth = np.array(truth) * 4
    assert last is not None and len(last) == 1
    np.testing.assert_allclose(last.xyxy[0], last_truth, atol=12.0)  # 3 px at 320 wide


def test_config_and_input_errors():
    with pytest.raises(ConfigError, match="method"):
        MotionDetector(method="median")
    with pytest.raises(ConfigError, match="min_area_frac"):
        MotionDetector(min_area_frac=0.5, max_area_frac=0.4)
    with pytest.raises(ConfigError, match="class_name"):
        MotionDetector(class_name="ufo")
    det = MotionDetector()
    with pytest.raises(InputError, match="uint8 BGR"):
        det.detect(np.zeros((10, 10), np.uint8))
    det.detect(np.zeros((40, 40, 3), np.uint8))
    with pytest.raises(ConfigError, match="frame size changed"):
        det.detect(np.zeros((50, 40, 3), np.uint8))


@pytest.mark.parametrize("clip", ["video02.avi", "video03.avi"])
def test_real_clips_moving_vehicles_found(clip, clip_frames, fastestdet_path):
    """Reference: FastestDet cars with conf >= 0.6 and box height > 12 px (near enough to
    be well seen; every vehicle in these clips is moving) on every 10th frame from 60 to
    390. The motion detector must overlap at least 70 % of them with IoU >= 0.3 (blobs
    include shadows and merge neighbours, so the IoU bar is loose). Measured when written:
    recall 0.77 on video03, 0.89 on video02."""
    ref_det = FastestDetDetector(fastestdet_path, score_threshold=0.6, threads=1)
    motion = MotionDetector()
    found = total = 0
    for i in range(400):
        moving = motion.detect(clip_frames[clip][i])
        if i < 60 or i % 10:
            continue
        ref = ref_det.detect(clip_frames[clip][i])
        ref = ref[(ref.class_name == "car") & (ref.xyxy[:, 3] - ref.xyxy[:, 1] > 12)]
        total += len(ref)
        if len(ref) and len(moving):
            found += int(np.sum(box_iou(ref.xyxy, moving.xyxy).max(axis=1) >= 0.3))
    assert total >= 50
    assert found / total >= 0.7, f"recall {found / total:.2f} of {total}"
