from __future__ import annotations

import numpy as np
import pytest

from rsu.detections import Detections
from rsu.errors import ConfigError
from rsu.track.bytetrack import BoxKalman, ByteTracker, TrackState
from rsu.track.metrics import FrameBoxes, clear_mot

N_FRAMES = 120


def _truth_box(obj: str, f: int) -> np.ndarray | None:
    """Ground-truth box of each synthetic object at frame ``f`` (None: not in view)."""
    if obj == "A":  # left -> right along y ≈ 100
        x, y, w, h = 20 + 3 * f, 100, 40, 30
    elif obj == "B":  # right -> left, crosses A at f = 60
        x, y, w, h = 380 - 3 * f, 108, 40, 30
    elif obj == "C":  # diagonal, hidden behind a pole for frames 40-59
        x, y, w, h = 50 + 2 * f, 250 + 1.5 * f, 50, 40
    else:  # D: enters at frame 30, low confidence (partly occluded) for frames 70-80
        if f < 30:
            return None
        x, y, w, h = 600 - 2.5 * (f - 30), 60, 36, 28
    return np.array([x, y, x + w, y + h], np.float64)


def _scenario(seed: int = 0, occluded_c: range = range(40, 60)):
    """Per frame: (Detections, truth FrameBoxes of the objects actually detected).

    The crossing: while A and B overlap (IoU > 0.05) B, being behind, is not detected.
    Noise: 0.5 px on box edges, confidences 0.6-0.95, plus two low-confidence (0.2-0.4)
    false boxes per frame at random places that must never start a track.
    """
    rng = np.random.default_rng(seed)
    frames = []
    ids = {"A": 1, "B": 2, "C": 3, "D": 4}
    for f in range(N_FRAMES):
        boxes, conf, truth_ids, truth_boxes = [], [], [], []
        a, b = _truth_box("A", f), _truth_box("B", f)
        inter = np.clip(np.minimum(a[2:], b[2:]) - np.maximum(a[:2], b[:2]), 0, None).prod()
        overlap = inter / (2 * 40 * 30 - inter)
        for obj in "ABCD":
            t = _truth_box(obj, f)
            if t is None or (obj == "B" and overlap > 0.05) or (obj == "C" and f in occluded_c):
                continue
            boxes.append(t + rng.normal(0, 0.5, 4))
            conf.append(0.3 if obj == "D" and 70 <= f <= 80 else rng.uniform(0.6, 0.95))
            truth_ids.append(ids[obj])
            truth_boxes.append(t)
        for _ in range(2):
            x, y = rng.uniform(0, 560), rng.uniform(0, 400)
            boxes.append([x, y, x + 30, y + 30])
            conf.append(rng.uniform(0.2, 0.4))
        det = Detections(np.array(boxes, np.float32), np.array(conf), np.zeros(len(conf)))
        frames.append((det, FrameBoxes(truth_ids, np.array(truth_boxes))))
    return frames


def _run(tracker: ByteTracker, frames):
    out = []
    for det, _ in frames:
        tr = tracker.update(det)
        out.append(FrameBoxes(tr.tracker_id, tr.xyxy))
    return clear_mot([t for _, t in frames], out), out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_crossing_and_occlusion_no_id_switch(seed):
    """Known answer: 4 objects, 4 ids, no switch through the crossing (B hidden while it
    overlaps A), the 20-frame occlusion of C and D's low-confidence stretch; the
    low-confidence clutter never becomes a track. Misses are only the frames before a
    track is confirmed (its first detection) — 4 in total."""
    metrics, out = _run(ByteTracker(), _scenario(seed))
    assert metrics.id_switches == 0
    assert metrics.false_positives == 0
    assert metrics.misses <= 4
    ids = set(np.concatenate([np.asarray(o.ids) for o in out]).tolist())
    assert ids == {1, 2, 3, 4}


@pytest.mark.parametrize(("buffer", "switches"), [(5, 2), (15, 1)])
def test_short_track_buffer_loses_occluded_objects(buffer, switches):
    """Known answers: B is hidden for 11 frames (55-65) at the crossing, C for 20. A track
    buffer shorter than a gap makes that object come back under a new id: 5 frames →
    both switch, 15 frames → only C. (So the metric and the tracker can fail.)"""
    metrics, _ = _run(ByteTracker(max_lost_frames=buffer), _scenario(0))
    assert metrics.id_switches == switches


@pytest.mark.parametrize(("fps", "max_lost_s", "switches"),
                         [(60, 0.5, 0), (60, 0.25, 1), (30, 0.5, 1), (30, 1.0, 0)])
def test_a_lost_track_lives_for_seconds_whatever_the_frame_rate(fps, max_lost_s, switches):
    """With frame times, the buffer is ``max_lost_s`` seconds: C's 20 hidden frames are
    0.33 s at 60 fps and 0.67 s at 30, B's 11 are 0.18 / 0.37 s. (The frame buffer is set
    to 15 frames, which alone would lose C.) Without times the frame count decides."""
    frames = _scenario(0)
    tracker = ByteTracker(max_lost_frames=15, max_lost_s=max_lost_s)
    out = []
    for k, (det, _) in enumerate(frames):
        tr = tracker.update(det, 1000.0 + k / fps)
        out.append(FrameBoxes(tr.tracker_id, tr.xyxy))
    assert clear_mot([t for _, t in frames], out).id_switches == switches
    untimed, _ = _run(ByteTracker(max_lost_frames=15, max_lost_s=max_lost_s), frames)
    assert untimed.id_switches == 1
    with pytest.raises(ConfigError, match="max_lost_s"):
        ByteTracker(max_lost_s=-1.0)


def test_second_stage_keeps_low_confidence_detections():
    """Without ByteTrack's low-confidence stage (low_threshold = high_threshold) D's 11
    low-confidence frames go unreported; with it they keep D's id."""
    frames = _scenario(0)
    with_low, _ = _run(ByteTracker(), frames)
    without, _ = _run(ByteTracker(low_threshold=0.5), frames)
    assert without.misses - with_low.misses == 11
    assert without.id_switches == 0


def test_metric_counts_a_deliberate_swap():
    truth = [FrameBoxes([1, 2], [[0, 0, 10, 10], [50, 0, 60, 10]])] * 3
    tracked = [
        FrameBoxes([7, 8], [[0, 0, 10, 10], [50, 0, 60, 10]]),
        FrameBoxes([8, 7], [[0, 0, 10, 10], [50, 0, 60, 10]]),  # swapped ids
        FrameBoxes([8], [[0, 0, 10, 10]]),
    ]
    m = clear_mot(truth, tracked)
    assert m.id_switches == 2 and m.matches == 5 and m.misses == 1 and m.false_positives == 0
    assert m.mota == pytest.approx(1 - 3 / 6)


def test_tracks_predict_through_gaps_and_expire():
    tracker = ByteTracker(max_lost_frames=3)
    box = np.array([[100, 100, 140, 130]], np.float32)
    for k in range(10):
        tracker.update(Detections(box + np.array([4 * k, 0, 4 * k, 0]), [0.9], [0]))
    (t,) = tracker.tracks
    assert t.state is TrackState.TRACKED and t.track_id == 1
    assert t.mean[4] == pytest.approx(4.0, abs=0.5)  # learnt 4 px/frame
    tracker.update(Detections.empty())
    assert tracker.tracks[0].state is TrackState.LOST
    # the lost track keeps moving
    assert tracker.tracks[0].xyxy[0] == pytest.approx(100 + 4 * 10, abs=1.5)
    for _ in range(3):
        tracker.update(Detections.empty())
    assert tracker.tracks == []


def test_output_preserves_detection_rows_and_classes():
    tracker = ByteTracker()
    det = Detections([[0, 0, 10, 10], [100, 100, 120, 120]], [0.9, 0.3], [4, 8])
    out = tracker.update(det)
    # frame 1: the confident box is confirmed at once, the 0.3 one never starts a track
    assert len(out) == 1 and out.class_name.tolist() == ["bus"]
    np.testing.assert_array_equal(out.xyxy, det.xyxy[:1])
    assert out.tracker_id.tolist() == [1]


def test_tentative_track_needs_a_second_hit():
    tracker = ByteTracker()
    tracker.update(Detections.empty())
    box = Detections([[0, 0, 10, 10]], [0.9], [0])
    assert len(tracker.update(box)) == 0  # tentative
    assert tracker.update(box).tracker_id.tolist() == [1]


def _with_neighbour(shift_px: float, tracker: ByteTracker, frames: int = 20,
                    scores: tuple[float, float] = (0.9, 0.8)) -> list[int]:
    """A 40x30 px vehicle moving 3 px/frame, tracked from frame 0; from frame 5 on a second
    confident box ``shift_px`` to its right in every frame (``scores``: the vehicle's and
    the second box's). The number of ids reported per frame."""
    counts = []
    for f in range(frames):
        x = 100 + 3 * f
        boxes, conf = [[x, 100, x + 40, 130]], [scores[0]]
        if f >= 5:
            boxes.append([x + shift_px, 100, x + shift_px + 40, 130])
            conf.append(scores[1])
        out = tracker.update(Detections(np.array(boxes, np.float32), conf, [0] * len(conf)))
        counts.append(len(set(out.tracker_id.tolist())))
    return counts


def test_second_peak_on_a_tracked_vehicle_starts_no_track():
    """A ghost box 12 px off a tracked 40 px vehicle (IoU 0.54 with it, what a centre
    heat-map detector puts between two overlapping cars) became a duplicate track; with
    the birth rule it never starts one, while a neighbour 28 px off (IoU 0.18, a distinct
    vehicle in a queue) still gets its own track."""
    assert max(_with_neighbour(12, ByteTracker())) == 2
    assert max(_with_neighbour(12, ByteTracker(new_track_max_iou=0.3))) == 1
    counts = _with_neighbour(28, ByteTracker(new_track_max_iou=0.3))
    assert counts[:6] == [1] * 6 and counts[7:] == [2] * (len(counts) - 7)


@pytest.mark.parametrize(("second", "tracked"), [(0.8, True), (0.7, False)])
def test_a_box_that_outscores_the_tracked_one_it_overlaps_starts_a_track(second, tracked):
    """The same 12 px overlap (IoU 0.54), but the tracked box scores 0.6: a second box
    scoring 0.8 (1.33 times it; a car stopped in front of the tracked one, less hidden)
    gets a track of its own with ``new_track_outscore=1.2``, one scoring 0.7 (1.17 times)
    is taken for a second peak and does not; without the exception neither does."""
    def counts(outscore: float | None) -> list[int]:
        return _with_neighbour(12, ByteTracker(new_track_max_iou=0.3,
                                               new_track_outscore=outscore),
                               scores=(0.6, second))
    with_rule = counts(1.2)
    assert with_rule[:6] == [1] * 6
    assert with_rule[7:] == [2 if tracked else 1] * (len(with_rule) - 7)
    assert max(counts(None)) == 1


def _bus_leaves(tracker: ByteTracker) -> tuple[int, list[int]]:
    """A stopped bus (240x60 px) for 10 frames, then no detection for 3 frames (it pulls
    away and the detector loses it), then a car (90x30 px) standing where the bus's box
    was. The bus's id and the ids the car gets."""
    bus = Detections(np.array([[100, 100, 340, 160]], np.float32), [0.9], [4])
    car = Detections(np.array([[200, 128, 290, 158]], np.float32), [0.9], [0])
    bus_id = [tracker.update(bus).tracker_id.tolist() for _ in range(10)][-1][0]
    for _ in range(3):
        tracker.update(Detections.empty())
    return bus_id, [tid for _ in range(5) for tid in tracker.update(car).tracker_id.tolist()]


def test_a_lost_track_is_not_taken_up_by_a_much_smaller_box():
    # the car's box lies inside the bus's: IoU 0.19, area ratio 5.3. Fused with the score
    # (0.17) that is below the default match_iou (0.2); at 0.1 the lost bus track takes the
    # car (in the demo the bus's last boxes had shrunk towards the queue behind it first)
    bus_id, ids = _bus_leaves(ByteTracker(match_iou=0.1))
    assert set(ids) == {bus_id}  # the car carries the bus's id: the hijack
    bus_id, ids = _bus_leaves(ByteTracker(match_iou=0.1, lost_max_area_ratio=2.0))
    assert bus_id not in ids and len(set(ids)) == 1  # a track of its own
    # a vehicle reappearing after an occlusion with a similar box keeps its id
    tracker = ByteTracker(lost_max_area_ratio=2.0)
    box = np.array([[100, 100, 140, 130]], np.float32)
    first = [tracker.update(Detections(box, [0.9], [0])).tracker_id.tolist() for _ in range(5)]
    for _ in range(3):
        tracker.update(Detections.empty())
    again = tracker.update(Detections(box * np.float32(1.1), [0.9], [0])).tracker_id.tolist()
    assert again == first[-1]


def test_config_errors():
    with pytest.raises(ConfigError, match="lost_max_area_ratio"):
        ByteTracker(lost_max_area_ratio=1.0)
    with pytest.raises(ConfigError, match="new_track_max_iou"):
        ByteTracker(new_track_max_iou=0.0)
    with pytest.raises(ConfigError, match="new_track_outscore"):
        ByteTracker(new_track_outscore=0.0)
    with pytest.raises(ConfigError, match="low_threshold"):
        ByteTracker(low_threshold=0.6, high_threshold=0.5)
    with pytest.raises(ConfigError, match="match_iou"):
        ByteTracker(match_iou=0)


def test_box_kalman_converges_on_constant_velocity():
    kf = BoxKalman()
    mean, cov = kf.initiate(np.array([0.0, 0.0, 40.0, 30.0]))
    for k in range(1, 30):
        mean, cov = kf.predict(mean, cov)
        mean, cov = kf.update(mean, cov, np.array([2.0 * k, -1.0 * k, 40.0, 30.0]))
    np.testing.assert_allclose(mean[4:6], [2.0, -1.0], atol=0.05)
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_real_clip_vehicles_keep_one_id(shared_data):
    """FastestDet (score >= 0.3) + ByteTrack on the first 320 frames of video03 (60 fps).
    Two hand-labelled vehicles (the white van at frame 100, the silver car at frame 300,
    see tests/rsu/detect/test_fastestdet.py) each carry a single id: the id on the labelled
    box is reported in >= 90 % of the 120 frames around the label, and its box moves down
    the frame (towards the camera) the whole time, i.e. the id never jumps to another car."""
    import cv2

    from rsu.detect.fastestdet import FastestDetDetector
    from rsu.detections import box_iou

    model = shared_data / "models" / "FastestDet.onnx"
    detector = FastestDetDetector(model, score_threshold=0.3, threads=1)
    tracker = ByteTracker(max_lost_frames=60)
    cap = cv2.VideoCapture(str(shared_data / "clips" / "video03.avi"))
    outputs = []
    for _ in range(320):
        ok, frame = cap.read()
        assert ok
        outputs.append(tracker.update(detector.detect(frame)))
    cap.release()
    for index, label in ((100, [146, 48, 190, 90]), (300, [20, 162, 100, 232])):
        out = outputs[index]
        iou = box_iou([label], out.xyxy)[0]
        assert iou.max() >= 0.6
        tid = int(out.tracker_id[iou.argmax()])
        window = range(max(0, index - 60), min(320, index + 60))
        bottoms = []
        for i in window:
            rows = outputs[i][outputs[i].tracker_id == tid]
            if len(rows):
                bottoms.append(float(rows.xyxy[0, 3]))
        assert len(bottoms) >= 0.9 * len(window)
        # bottom edge moves down (or holds once clipped at the frame edge), never jumps up
        assert np.all(np.diff(bottoms) > -3.0)
        assert bottoms[-1] - bottoms[0] > 30
