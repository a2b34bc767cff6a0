"""Scene crops framed on detector boxes: geometry, re-cropping, determinism, round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.templates import VEHICLE_CLASSES
from keypoints.crop import crop_transform
from keypoints.data import LabeledCrop, load_crops_dir, make_example
from rsu.detect.simframes import randomised_clip
from rsu.detections import Detections, box_iou
from rsu.sim.scene_crops import (
    COUNTERS,
    _cut_region,
    iter_scene_crops,
    match_detections,
    pipeline_detector,
    pipeline_enhancer,
)

SEED, CLIP, FRAMES = 5, 1, 2  # clip 1: "highway", plenty of vehicles in two frames


@pytest.fixture(scope="module")
def detector():
    return pipeline_detector(threads=1)


@pytest.fixture(scope="module")
def run(detector):
    stats = dict.fromkeys(COUNTERS, 0)
    samples = list(iter_scene_crops(SEED, CLIP, frames_per_clip=FRAMES, detector=detector,
                                    stats=stats))
    return samples, stats


def test_samples_are_well_formed(run):
    samples, stats = run
    assert stats["frames"] == FRAMES
    assert len(samples) == stats["crops"] >= 4
    assert stats["matched"] == stats["crops"] + stats["no_visible"]
    assert stats["detections"] == stats["matched"] + stats["unmatched"]
    for s in samples:
        side = s.image.shape[0]
        assert s.image.shape == (side, side, 3) and s.image.dtype == np.uint8
        assert 16 <= side <= 192
        assert s.keypoints.shape == (12, 2) and s.keypoints.dtype == np.float32
        assert s.visibility.dtype == np.int8 and set(np.unique(s.visibility)) <= {0, 1, 2}
        assert s.cls in VEHICLE_CLASSES
        assert np.any(s.visibility > 0)
        shown = s.keypoints[s.visibility > 0]
        assert np.all((shown >= -0.5) & (shown <= side - 0.5))
        # the detector box is centred, and 1/(1.6 * 1.2) of the side along its longer axis
        b = s.box.astype(np.float64)
        assert np.all(b >= -0.5) and np.all(b <= side - 0.5)
        np.testing.assert_allclose((b[:2] + b[2:]) / 2, [(side - 1) / 2] * 2, atol=1e-3)
        np.testing.assert_allclose(max(b[2] - b[0], b[3] - b[1]), side / 1.92, rtol=1e-4)


def test_recrop_with_make_example_keeps_the_vehicle(run):
    samples, _ = run
    kept = total = 0
    for s in samples:
        _, kp, vis, box_side, _ = make_example(LabeledCrop.from_sample(s), 64)
        a = crop_transform(s.box, 64)
        want = s.keypoints.astype(np.float64) @ a[:, :2].T + a[:, 2]
        np.testing.assert_allclose(kp, want, atol=1e-3)
        np.testing.assert_allclose(box_side, 64 / 1.2, rtol=1e-3)
        was_visible = s.visibility == 2
        total += int(was_visible.sum())
        kept += int((vis[was_visible] == 2).sum())
    # The detector's boxes are loose but mostly right: nearly every visible keypoint stays
    # within the run-time crop (10 % margin).
    assert total > 0 and kept / total >= 0.85


def test_deterministic(run, detector):
    again = list(iter_scene_crops(SEED, CLIP, frames_per_clip=FRAMES, detector=detector))
    first, _ = run
    assert len(again) == len(first)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
        np.testing.assert_array_equal(a.visibility, b.visibility)
        np.testing.assert_array_equal(a.box, b.box)
        assert a.cls == b.cls


def test_write_round_trip(run, tmp_path):
    from rsu.sim.scene_crops import write_scene_crops

    samples, stats = run
    labels = write_scene_crops(1, tmp_path, seed=SEED, first_clip=CLIP, frames_per_clip=FRAMES)
    assert labels == tmp_path / "labels.jsonl"
    loaded = load_crops_dir(tmp_path)
    assert len(loaded) == len(samples)
    for s, c in zip(samples, loaded, strict=True):
        assert c.image.shape == s.image.shape and c.cls == s.cls
        np.testing.assert_allclose(c.keypoints, s.keypoints, atol=0.01)
        np.testing.assert_allclose(c.box, s.box, atol=0.01)
        np.testing.assert_array_equal(c.visibility, s.visibility)
        # JPEG quality 95: the pixels survive closely
        diff = np.abs(c.image.astype(int) - s.image.astype(int)).mean()
        assert diff < 4.0
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["seed"] == SEED and meta["clips"] == 1 and meta["frames_per_clip"] == FRAMES
    assert meta["counts"] == stats


class ShiftedTruth:
    """Returns the true vehicle boxes shifted by (dx, dy), each also as a pedestrian."""

    name = "shifted"

    def __init__(self, boxes: np.ndarray, dx: float, dy: float) -> None:
        self.boxes = boxes + np.array([dx, dy, dx, dy])

    def detect(self, image: np.ndarray) -> Detections:
        n = len(self.boxes)
        return Detections.from_names(np.vstack([self.boxes, self.boxes]), np.ones(2 * n),
                                     ["vehicle"] * n + ["pedestrian"] * n)


@pytest.mark.parametrize("max_side", [192, 40])  # 40: most regions shrunk
def test_fake_detector_boxes_and_keypoints_follow_the_transform(max_side):
    dx, dy = 3.0, -2.0
    sim, times, _ = randomised_clip(SEED, CLIP, 1)
    truth = sim.render_layers(times[0])[1]
    users = [u for u in truth.users if u.keypoints is not None and u.box is not None]
    boxes = np.array([u.box for u in users], np.float64)
    fake = ShiftedTruth(boxes, dx, dy)
    samples = list(iter_scene_crops(SEED, CLIP, frames_per_clip=1, detector=fake,
                                    max_side=max_side))
    # Expected: every vehicle big enough, its shifted box overlapping it enough, and with
    # a keypoint in view (the shifts are small, so nothing else claims a shifted box).
    shifted = fake.boxes
    long_side = np.maximum(shifted[:, 2] - shifted[:, 0], shifted[:, 3] - shifted[:, 1])
    own_iou = np.diag(box_iou(shifted, boxes))
    expect = [i for i, u in enumerate(users)
              if long_side[i] >= 16 and own_iou[i] >= 0.5 and np.any(u.visibility > 0)]
    assert len(expect) >= 3
    assert len(samples) == len(expect)
    sides = [s.image.shape[0] for s in samples]
    assert sides == [min(int(np.ceil(1.92 * long_side[i])), max_side) for i in sorted(
        expect, key=lambda i: -own_iou[i])]
    for s in samples:
        side = s.image.shape[0]
        hits = []
        for i in expect:
            c = (shifted[i, :2] + shifted[i, 2:]) / 2
            scale = side / (1.92 * long_side[i])
            box = (shifted[i].reshape(2, 2) - c) * scale + (side - 1) / 2
            if np.allclose(s.box, box.reshape(4), atol=0.05):
                hits.append((i, c, scale))
        assert len(hits) == 1, "sample box is no vehicle's shifted box in region px"
        i, c, scale = hits[0]
        u = users[i]
        assert s.cls == u.cls
        kp = (np.asarray(u.keypoints, np.float64) - c) * scale + (side - 1) / 2
        np.testing.assert_allclose(s.keypoints, kp, atol=0.05)
        inside = np.all((kp >= -0.5) & (kp <= side - 0.5), axis=1)
        np.testing.assert_array_equal(s.visibility, np.where(inside, u.visibility, 0))


@pytest.mark.parametrize("max_side", [192, 64])  # 192: native scale; 64: shrunk 3x
def test_region_pixels_follow_the_transform(max_side):
    image = np.zeros((400, 400, 3), np.uint8)
    image[176:185, 206:215] = 255  # a 9 px square centred on (210, 180)
    box = np.array([150.0, 120.0, 250.0, 220.0])  # region side 1.92 * 100 = 192 px
    region, a = _cut_region(image, box, 1.6, max_side)
    assert region.shape == (max_side, max_side, 3)
    want = a[:, :2] @ [210.0, 180.0] + a[:, 2]
    g = region[..., 0].astype(np.float64)
    ys, xs = np.mgrid[: g.shape[0], : g.shape[1]]
    got = np.array([(g * xs).sum(), (g * ys).sum()]) / g.sum()
    np.testing.assert_allclose(got, want, atol=0.2)
    np.testing.assert_allclose(g.sum() / 255, 81 * (max_side / 192) ** 2, rtol=0.05)


def test_match_detections_is_greedy_and_one_to_one():
    truth = np.array([[0, 0, 10, 10], [20, 0, 30, 10]], float)
    dets = np.array([[1, 0, 11, 10], [0, 0, 10, 10], [21, 0, 31, 10], [50, 50, 60, 60]], float)
    # det 1 is the exact box of truth 0 and wins it; det 0 is left; det 3 overlaps nothing
    assert sorted(match_detections(dets, truth, 0.5)) == [(1, 0), (2, 1)]
    assert match_detections(dets, truth, 0.99) == [(1, 0)]
    assert match_detections(np.zeros((0, 4)), truth, 0.5) == []


def test_enhancer_matches_the_pipeline_default():
    from rsu.config import RsuConfig

    c = RsuConfig()
    enh = pipeline_enhancer()
    assert enh.mode == c.preprocess.clahe
    assert enh.dark_threshold == c.preprocess.dark_luminance
