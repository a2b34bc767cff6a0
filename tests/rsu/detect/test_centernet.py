"""The CenterNet detector: decoding, frame sets, targets, and the shipped model on a
simulated frame it never saw."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rsu.detect.centernet import DEFAULT_MODEL, CenterNetDetector, decode_centernet
from rsu.detect.simframes import DET_CLASSES, FRAME_SIZE, FrameSet, FrameTargets
from rsu.detections import CLASS_IDS, box_iou
from rsu.errors import ConfigError, InputError, ModelError

W, H = FRAME_SIZE
GH, GW = H // 4, W // 4


def _outputs(objs: list[tuple[int, float, float, float, float, float]]) -> tuple[np.ndarray, ...]:
    """Network outputs encoding (class, score, cx, cy, w, h) objects in input pixels."""
    peaks = np.zeros((1, len(DET_CLASSES), GH, GW), np.float32)
    reg = np.zeros((1, 4, GH, GW), np.float32)
    for c, s, cx, cy, w, h in objs:
        ix, iy = int(cx / 4), int(cy / 4)
        peaks[0, c, iy, ix] = s
        reg[0, :, iy, ix] = [math.log(w / 4), math.log(h / 4), cx / 4 - ix, cy / 4 - iy]
    return peaks, reg


def test_decode_recovers_boxes_in_frame_pixels() -> None:
    peaks, reg = _outputs([(0, 0.9, 100.5, 200.25, 40, 24), (1, 0.6, 300, 80, 8, 20),
                           (0, 0.1, 500, 100, 30, 30)])
    d = decode_centernet(peaks, reg, (1280, 720), score_threshold=0.3)
    assert len(d) == 2  # the 0.1 peak is below the threshold
    sx, sy = 1280 / W, 720 / H
    want = np.array([[80.5 * sx, 188.25 * sy, 120.5 * sx, 212.25 * sy],
                     [296 * sx, 70 * sy, 304 * sx, 90 * sy]])
    np.testing.assert_allclose(d.xyxy, want, atol=1e-3)
    assert list(d.class_id) == [CLASS_IDS["vehicle"], CLASS_IDS["pedestrian"]]
    np.testing.assert_allclose(d.confidence, [0.9, 0.6], atol=1e-6)


def test_decode_divides_rows_and_heights_by_the_model_y_scale() -> None:
    peaks, reg = _outputs([(0, 0.9, 100.5, 200.25, 40, 24)])
    plain = decode_centernet(peaks, reg, (1280, 720)).xyxy[0]
    scaled = decode_centernet(peaks, reg, (1280, 720), y_scale=1.0125).xyxy[0]
    np.testing.assert_allclose(scaled[[0, 2]], plain[[0, 2]], atol=1e-4)
    np.testing.assert_allclose(scaled[[1, 3]], plain[[1, 3]] / 1.0125, atol=1e-3)


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="shipped detector model not built")
def test_shipped_model_boxes_sit_on_the_true_rows(held_out_frames) -> None:
    """The shipped model was trained on targets scaled by 0.45 in both axes while its
    frames shrink by 0.444 in y: its metadata says 1.0125 and the decoder divides it out.
    Read without it, its boxes sit 1.8 px (top) and 2.5 px (bottom) low; with it, 0.4 /
    0.2 px (medians over the 34 held-out vehicles matched at IoU ≥ 0.5; 2.6 / 4.1 px
    against 0.2 / 1.2 px over 55 s of the intersection at traffic seed 2)."""
    from rsu.detect.simframes import frame_targets

    det = CenterNetDetector()
    assert det.y_scale == pytest.approx(1.0125)
    off = {1.0125: [], 1.0: []}
    for img, truth, depth in held_out_frames:
        tg = frame_targets(truth, depth, 1.0)
        want = tg.boxes[~tg.ignore & (tg.cls == 0)]
        for ys in off:
            det.y_scale = ys
            got = det.detect(img).xyxy
            if not len(got) or not len(want):
                continue
            iou = box_iou(got, want)
            for k in range(len(got)):
                j = int(np.argmax(iou[k]))
                if iou[k, j] >= 0.5:
                    off[ys].append(got[k] - want[j])
    fixed, raw = np.median(off[1.0125], axis=0), np.median(off[1.0], axis=0)
    assert len(off[1.0125]) >= 20
    assert abs(fixed[1]) < 1.0 and abs(fixed[3]) < 1.0, fixed
    assert raw[3] > fixed[3] + 1.5, (raw, fixed)


def test_decode_suppresses_double_peaks_and_clips() -> None:
    peaks, reg = _outputs([(0, 0.9, 100, 100, 60, 40), (0, 0.8, 104, 100, 60, 40),
                           (0, 0.7, 570, 310, 40, 40)])
    d = decode_centernet(peaks, reg, (W, H))
    assert len(d) == 2
    assert d.xyxy[:, 2].max() <= W and d.xyxy[:, 3].max() <= H


def test_decode_drops_a_part_lying_inside_the_whole() -> None:
    # a truck (0.6) with peaks on its cab (0.7, wholly inside) and on its rear half (0.4,
    # 80 % inside): the IoU of a part with the whole (0.25, 0.4) passes the IoU
    # suppression; the containment rule keeps only the truck. A car beside it overlapping
    # the truck by a third of its area stays.
    truck = (0, 0.6, 200, 100, 120, 40)
    cab = (0, 0.7, 245, 100, 30, 40)
    rear = (0, 0.4, 160, 100, 50, 40)  # x 135..185: 45 of its 50 px inside 140..260
    car = (0, 0.5, 275, 110, 60, 30)  # x 245..305: 15 of 60 px inside
    peaks, reg = _outputs([truck, cab, rear, car])
    kept = decode_centernet(peaks, reg, (W, H), contained_threshold=None)
    assert len(kept) == 4
    d = decode_centernet(peaks, reg, (W, H))  # default: contained_threshold 0.7
    np.testing.assert_allclose(d.xyxy, [[140, 80, 260, 120], [245, 95, 305, 125]], atol=1e-3)
    # a part far surer than the whole (0.9 against 0.4) is kept: the whole may be the
    # stray box then
    peaks, reg = _outputs([(0, 0.4, 200, 100, 120, 40), (0, 0.9, 245, 100, 30, 40)])
    assert len(decode_centernet(peaks, reg, (W, H))) == 2
    with pytest.raises(ConfigError, match="contained_threshold"):
        CenterNetDetector(contained_threshold=1.5)


def test_decode_rejects_wrong_shapes() -> None:
    with pytest.raises(ModelError, match="CenterNet outputs"):
        decode_centernet(np.zeros((1, 3, 8, 8)), np.zeros((1, 4, 8, 8)), (W, H))


def test_frame_set_round_trip_and_corrupt_file(tmp_path) -> None:
    rng = np.random.default_rng(0)
    import cv2

    imgs = [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(2)]
    fs = FrameSet(
        [cv2.imencode(".jpg", im)[1].tobytes() for im in imgs],
        [FrameTargets(np.array([[1, 2, 30, 40]], np.float32), np.array([0]), np.array([False])),
         FrameTargets(np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros(0, bool))],
        ["highway", "curve"],
    )
    fs.save(tmp_path / "f.npz")
    back = FrameSet.load(tmp_path / "f.npz")
    assert len(back) == 2 and back.scenario == ["highway", "curve"]
    np.testing.assert_array_equal(back.targets[0].boxes, fs.targets[0].boxes)
    assert back.image(1).shape == (H, W, 3)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a frame set"):
        FrameSet.load(tmp_path / "bad.npz")


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="shipped detector model not built")
def test_track_thresholds_follow_the_score_scale() -> None:
    # a track starts on a peak of 0.45 (README, duplicate tracks), never below the
    # detector's own threshold
    assert CenterNetDetector().track_thresholds["new_track_threshold"] == 0.45
    sure = CenterNetDetector(score_threshold=0.6).track_thresholds
    assert sure["new_track_threshold"] == sure["low_threshold"] == 0.6


def test_missing_or_corrupt_model_names_the_file(tmp_path) -> None:
    with pytest.raises(ModelError, match="not found"):
        CenterNetDetector(tmp_path / "none.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x00garbage")
    with pytest.raises(ModelError, match=r"bad\.onnx"):
        CenterNetDetector(bad)
    with pytest.raises(ConfigError, match="score_threshold"):
        CenterNetDetector(score_threshold=1.5)


@pytest.fixture(scope="module")
def held_out_frames():
    """Intersection frames at the scenario's own camera, traffic seed 0 (training used
    other seeds and randomised cameras)."""
    from rsu.sim.simulation import Simulation

    sim = Simulation("intersection", seed=0, with_conflicts=False)
    return [sim.render_layers(t) for t in (30.0, 40.0, 50.0)]


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="shipped detector model not built")
def test_shipped_model_finds_the_visible_road_users(held_out_frames) -> None:
    from rsu.detect.simframes import frame_targets

    det = CenterNetDetector(score_threshold=0.3)
    hits = n = stray = 0
    for img, truth, depth in held_out_frames:
        tg = frame_targets(truth, depth, 1.0)
        side = np.maximum(tg.boxes[:, 2] - tg.boxes[:, 0], tg.boxes[:, 3] - tg.boxes[:, 1])
        want = tg.boxes[~tg.ignore & (tg.cls == 0) & (side >= 40)]
        d = det.detect(img)
        veh = d.xyxy[d.class_id == CLASS_IDS["vehicle"]]
        n += len(want)
        if len(veh) and len(want):
            hits += int((box_iou(want, veh).max(axis=1) >= 0.5).sum())
        if len(veh):
            stray += int((box_iou(veh, tg.boxes).max(axis=1) < 0.3).sum())
    assert n >= 20
    # Regression figure: the shipped model finds 22 of these 34 (0.65; queued, partly
    # hidden vehicles are most of the misses, DETECTOR_CARD.md); a worse model fails.
    assert hits / n >= 0.55, f"found {hits} of {n} vehicles"
    assert stray <= 2 * len(held_out_frames)


def test_randomised_clip_frames_have_targets_inside_the_frame() -> None:
    from rsu.detect.simframes import iter_clip_frames

    # Clip 1 cycles to the highway scenario (cheapest to simulate).
    img, tg, name = next(iter_clip_frames(5, 1, frames_per_clip=1))
    assert name == "highway" and img.shape == (H, W, 3)
    assert len(tg.cls) >= 1 and set(tg.cls.tolist()) <= {0, 1}
    b = tg.boxes
    assert np.all((b[:, 0] >= 0) & (b[:, 2] <= W + 1e-3) & (b[:, 1] >= 0) & (b[:, 3] <= H + 1e-3))
    assert np.all((b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1]))


@pytest.mark.skipif(not DEFAULT_MODEL.is_file(), reason="shipped detector model not built")
def test_detector_eval_cli_on_canonical_frames(tmp_path, capsys) -> None:
    """``rsu detector frames --canonical`` output scored by ``rsu detector eval --json``."""
    import json

    from rsu.cli.main import main
    from rsu.detect.simframes import generate_frames

    # Clip 1 is the highway at its built-in camera (canonical: nothing randomised).
    fs = generate_frames(1, 0, first_clip=1, frames_per_clip=2, randomise=False)
    assert fs.scenario == ["highway", "highway"]
    fs.save(tmp_path / "t.npz")
    assert main(["detector", "eval", "--frames", str(tmp_path / "t.npz"), "--score", "0.3",
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    veh = res["vehicle"]
    assert veh["targets"] == sum(int((~t.ignore & (t.cls == 0)).sum()) for t in fs.targets)
    assert veh["targets"] >= 2 and veh["recall"] >= 0.5
