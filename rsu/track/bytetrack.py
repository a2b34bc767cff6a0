"""Image-space multi-object tracking, ByteTrack-style (Zhang et al., ECCV 2022).

Written here rather than taken from a library: ``trackers`` (Roboflow's maintained
ByteTrack) requires the non-headless ``opencv-python`` wheel, which clashes with the
project's ``opencv-python-headless``, and ``supervision`` 0.31 no longer ships a tracker.

Algorithm per frame:

1. Every track's image-space Kalman filter (state ``cx, cy, w, h`` and their rates,
   constant velocity, noise proportional to box size) predicts the box.
2. High-confidence detections (``conf >= high_threshold``) are matched to all tracks,
   confirmed and lost, by IoU (fused with the detection score) and
   ``scipy.optimize.linear_sum_assignment``.
3. Low-confidence detections (``low_threshold <= conf < high_threshold``) — often
   partly occluded vehicles — are matched to the confirmed tracks still unmatched, by
   plain IoU. They keep tracks alive but never start one: this second stage is
   ByteTrack's contribution.
4. Tentative tracks (seen once) are matched to the remaining high detections; unmatched
   ones are dropped. Remaining high detections above ``new_track_threshold`` start
   tentative tracks — unless one overlaps a box a confirmed track claimed this frame by
   ``new_track_max_iou`` or more: a second peak on a vehicle already tracked (a centre-heat
   detector's ghost between two overlapping cars, or on a long truck) would otherwise
   become a duplicate track that steals the vehicle's detection every other frame. Such
   a peak is weaker than the vehicle's own, so a detection that outscores every box it
   overlaps by ``new_track_outscore`` still starts one: a car stopped in front of a
   tracked one, less hidden than it, that the rule alone would never let be tracked. A
   track is confirmed on its second consecutive hit.
5. Unmatched confirmed tracks become *lost* and keep predicting for ``max_lost_frames``
   frames, so a vehicle reappearing after an occlusion gets its old id back — but only a
   detection whose box area is within ``lost_max_area_ratio`` of the lost track's
   predicted box can be that vehicle: when a bus pulls away from a queue, the detector
   loses it for a moment and its lost track, left where it stood, would otherwise take
   the car behind (a 12 m "bus" in the car's place, and the car's id on the bus).

The output is the input :class:`Detections` rows claimed by confirmed tracks, with
``tracker_id`` set (boxes are the detector's, not the filter's).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from rsu.detections import Detections, box_iou
from rsu.errors import ConfigError, InputError

log = logging.getLogger(__name__)


class TrackState(Enum):
    TENTATIVE = "tentative"
    TRACKED = "tracked"
    LOST = "lost"
    REMOVED = "removed"


# ---------------------------------------------------------------------------------------
# image-space Kalman filter
# ---------------------------------------------------------------------------------------
class BoxKalman:
    """Constant-velocity Kalman filter on a box ``(cx, cy, w, h)`` in pixels per frame.

    Noise standard deviations scale with the box size (as in ByteTrack / BoT-SORT): a
    40 px car jitters by about 2 px, a 200 px bus by about 10.
    """

    def __init__(self, std_pos: float = 1 / 20, std_vel: float = 1 / 160) -> None:
        self.std_pos = std_pos
        self.std_vel = std_vel
        self.F = np.eye(8)
        self.F[:4, 4:] = np.eye(4)
        self.H = np.eye(4, 8)

    def initiate(self, z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """State and covariance from the first box ``z`` = (cx, cy, w, h)."""
        mean = np.r_[z, np.zeros(4)]
        s = np.r_[z[2], z[3], z[2], z[3]]
        std = np.r_[2 * self.std_pos * s, 10 * self.std_vel * s]
        return mean, np.diag(std**2)

    def predict(self, mean: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One frame ahead, for one track ((8,), (8, 8)) or a batch ((M, 8), (M, 8, 8))."""
        m, c = np.atleast_2d(mean), cov.reshape(-1, 8, 8)
        size = m[:, [2, 3, 2, 3]]
        q = np.concatenate([self.std_pos * size, self.std_vel * size], axis=1) ** 2
        m = m @ self.F.T
        c = self.F @ c @ self.F.T
        c[:, np.arange(8), np.arange(8)] += q
        return (m[0], c[0]) if mean.ndim == 1 else (m, c)

    def update(
        self, mean: np.ndarray, cov: np.ndarray, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Fuse boxes ``z`` (cx, cy, w, h): one track or a batch, like :meth:`predict`."""
        m, c, zz = np.atleast_2d(mean), cov.reshape(-1, 8, 8), np.atleast_2d(z)
        r = (self.std_pos * m[:, [2, 3, 2, 3]]) ** 2
        s = c[:, :4, :4].copy()
        s[:, np.arange(4), np.arange(4)] += r
        k = c[:, :, :4] @ np.linalg.inv(s)  # P Hᵀ S⁻¹, (M, 8, 4)
        m = m + (k @ (zz - m[:, :4])[:, :, None])[:, :, 0]
        c = c - k @ s @ k.transpose(0, 2, 1)
        return (m[0], c[0]) if mean.ndim == 1 else (m, c)


def _xyxy_to_cxcywh(b: np.ndarray) -> np.ndarray:
    return np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2, b[2] - b[0], b[3] - b[1]], np.float64)


def _cxcywh_to_xyxy(s: np.ndarray) -> np.ndarray:
    w, h = max(s[2], 1e-3), max(s[3], 1e-3)
    return np.array([s[0] - w / 2, s[1] - h / 2, s[0] + w / 2, s[1] + h / 2])


@dataclass(eq=False)
class Track:
    """One image-space track (mutable tracker state; read it, don't change it).

    Attributes:
        track_id: 1, 2, ... in order of confirmation; 0 while tentative.
        state: see :class:`TrackState`.
        mean, cov: Kalman state (cx, cy, w, h, rates) px and px/frame, and (8, 8) covariance.
        class_id: project class of the last matched detection.
        score: confidence of the last matched detection.
        hits: matched frames; start_frame / last_frame: frame indices.
        last_t: the time of the last matched frame, s (None: frames without times).
    """

    track_id: int
    state: TrackState
    mean: NDArray[np.float64]
    cov: NDArray[np.float64]
    class_id: int
    score: float
    hits: int
    start_frame: int
    last_frame: int
    last_t: float | None = None

    @property
    def xyxy(self) -> NDArray[np.float64]:
        """Current filtered / predicted box (4,), px."""
        return _cxcywh_to_xyxy(self.mean)


def _match(cost: np.ndarray, max_cost: float) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """Hungarian assignment on ``cost`` (N, M); pairs costing more than ``max_cost`` rejected."""
    n, m = cost.shape
    if n == 0 or m == 0:
        return [], list(range(n)), list(range(m))
    rows, cols = linear_sum_assignment(cost)
    ok = cost[rows, cols] <= max_cost
    pairs = [(int(r), int(c)) for r, c in zip(rows[ok], cols[ok], strict=True)]
    mr = {r for r, _ in pairs}
    mc = {c for _, c in pairs}
    return pairs, [i for i in range(n) if i not in mr], [j for j in range(m) if j not in mc]


class ByteTracker:
    """ByteTrack association over :class:`Detections`, one :meth:`update` per frame.

    Args:
        high_threshold: detections at or above start the first association stage.
        low_threshold: detections below are ignored; between the two go to stage two.
        new_track_threshold: a new track needs a detection at least this confident.
        match_iou: minimum (score-fused) IoU in stage one and for tentative tracks.
        low_match_iou: minimum IoU in stage two.
        max_lost_frames: frames a lost track keeps predicting before it is removed
            (ByteTrack's track buffer; ~1 s at 30 fps) ...
        max_lost_s: ... or, when set and :meth:`update` is given the frame times, this
            many seconds whatever the frame rate (a 60 fps camera would otherwise keep a
            lost track half as long as a 30 fps one).
        fuse_score: multiply IoU by detection confidence in stage one (ByteTrack default).
        new_track_max_iou: an unmatched detection overlapping a box claimed by a confirmed
            track this frame by this IoU or more starts no track (None: no such rule) ...
        new_track_outscore: ... unless its score is at least this many times that box's
            (None: no exception).
        lost_max_area_ratio: a lost track matches only detections whose box area is
            within this factor (either way) of its predicted box (None: any size).
    """

    def __init__(
        self,
        *,
        high_threshold: float = 0.5,
        low_threshold: float = 0.1,
        new_track_threshold: float | None = None,
        match_iou: float = 0.2,
        low_match_iou: float = 0.5,
        max_lost_frames: int = 30,
        max_lost_s: float | None = None,
        fuse_score: bool = True,
        new_track_max_iou: float | None = None,
        lost_max_area_ratio: float | None = None,
        new_track_outscore: float | None = None,
    ) -> None:
        if not 0.0 <= low_threshold <= high_threshold <= 1.0:
            raise ConfigError(
                f"need 0 <= low_threshold <= high_threshold <= 1, got {low_threshold}, "
                f"{high_threshold}"
            )
        for name, v in (("match_iou", match_iou), ("low_match_iou", low_match_iou)):
            if not 0.0 < v <= 1.0:
                raise ConfigError(f"{name} must be in (0, 1], got {v}")
        if max_lost_frames < 0:
            raise ConfigError(f"max_lost_frames must be >= 0, got {max_lost_frames}")
        if max_lost_s is not None and not (math.isfinite(max_lost_s) and max_lost_s >= 0):
            raise ConfigError(f"max_lost_s must be finite and >= 0 or None, got {max_lost_s}")
        if new_track_max_iou is not None and not 0.0 < new_track_max_iou <= 1.0:
            raise ConfigError(f"new_track_max_iou must be in (0, 1] or None, got "
                              f"{new_track_max_iou}")
        if new_track_outscore is not None and not new_track_outscore > 0:
            raise ConfigError(f"new_track_outscore must be > 0 or None, got "
                              f"{new_track_outscore}")
        if lost_max_area_ratio is not None and not lost_max_area_ratio > 1.0:
            raise ConfigError(f"lost_max_area_ratio must be > 1 or None, got "
                              f"{lost_max_area_ratio}")
        self.high_threshold = float(high_threshold)
        self.low_threshold = float(low_threshold)
        self.new_track_threshold = float(
            min(high_threshold + 0.1, 1.0) if new_track_threshold is None else new_track_threshold
        )
        self.match_iou = float(match_iou)
        self.low_match_iou = float(low_match_iou)
        self.max_lost_frames = int(max_lost_frames)
        self.max_lost_s = None if max_lost_s is None else float(max_lost_s)
        #: the time of the frame being associated, s (None: no time or no ``max_lost_s``)
        self._now: float | None = None
        self.fuse_score = bool(fuse_score)
        self.new_track_max_iou = new_track_max_iou
        self.lost_max_area_ratio = lost_max_area_ratio
        self.new_track_outscore = new_track_outscore
        self.kf = BoxKalman()
        self.frame_id = 0
        self._next_id = 1
        self._tracks: list[Track] = []

    @property
    def tracks(self) -> list[Track]:
        """Live tracks: tentative, tracked and lost."""
        return [t for t in self._tracks if t.state is not TrackState.REMOVED]

    @property
    def active_tracks(self) -> list[Track]:
        """Confirmed tracks matched in the last frame."""
        return [t for t in self._tracks if t.state is TrackState.TRACKED]

    def reset(self) -> None:
        """Forget all tracks (ids keep counting up)."""
        self._tracks = []
        self.frame_id = 0

    def _cost(
        self, tracks: list[Track], boxes: np.ndarray, scores: np.ndarray | None
    ) -> np.ndarray:
        if not tracks or not len(boxes):
            return np.ones((len(tracks), len(boxes)))
        track_boxes = np.array([t.xyxy for t in tracks])
        iou = box_iou(track_boxes, boxes)
        if scores is not None:
            iou = iou * scores[None, :]
        r = self.lost_max_area_ratio
        lost = np.array([t.state is TrackState.LOST for t in tracks]) if r is not None else None
        if lost is not None and lost.any():
            def area(b: np.ndarray) -> np.ndarray:
                return np.prod(np.maximum(b[:, 2:] - b[:, :2], 1e-6), axis=1)
            ratio = area(track_boxes)[:, None] / area(boxes)[None, :]
            iou[lost[:, None] & ((ratio > r) | (ratio < 1.0 / r))] = 0.0
        return 1.0 - iou

    def _apply(
        self,
        pairs: list[tuple[Track, int]],
        boxes: np.ndarray,
        conf: np.ndarray,
        classes: np.ndarray,
    ) -> None:
        """Kalman-update each (track, detection index) pair, in one batch."""
        if not pairs:
            return
        z = np.array([_xyxy_to_cxcywh(boxes[d]) for _, d in pairs])
        means, covs = self.kf.update(
            np.array([t.mean for t, _ in pairs]), np.array([t.cov for t, _ in pairs]), z
        )
        for (t, d), m, c in zip(pairs, means, covs, strict=True):
            t.mean, t.cov = m, c
            t.score, t.class_id = float(conf[d]), int(classes[d])
            t.hits += 1
            t.last_frame = self.frame_id
            t.last_t = self._now

    def update(self, detections: Detections, time_s: float | None = None) -> Detections:
        """Associate one frame's ``detections``; the rows claimed by confirmed tracks.
        ``time_s``: the frame's time (with ``max_lost_s``, lost tracks expire by it).

        Returns:
            :class:`Detections` (a subset of the input rows, in input order) with
            ``tracker_id`` set.
        """
        self.frame_id += 1
        self._now = None
        if time_s is not None and self.max_lost_s is not None:
            if not math.isfinite(time_s):
                raise InputError(f"ByteTracker.update: frame time must be finite, got {time_s}")
            self._now = float(time_s)
        boxes = detections.xyxy.astype(np.float64)
        conf = detections.confidence.astype(np.float64)
        classes = detections.class_id
        assigned = np.full(len(detections), -1, np.int64)

        if self._tracks:
            for t in self._tracks:
                if t.state is TrackState.LOST:
                    t.mean[6:] = 0.0  # lost boxes keep moving but stop changing size
            means, covs = self.kf.predict(
                np.array([t.mean for t in self._tracks]), np.array([t.cov for t in self._tracks])
            )
            for t, m, c in zip(self._tracks, means, covs, strict=True):
                t.mean, t.cov = m, c

        high = np.flatnonzero(conf >= self.high_threshold)
        low = np.flatnonzero((conf >= self.low_threshold) & (conf < self.high_threshold))
        confirmed = [t for t in self._tracks if t.state in (TrackState.TRACKED, TrackState.LOST)]
        tentative = [t for t in self._tracks if t.state is TrackState.TENTATIVE]

        # stage 1: high detections vs confirmed (tracked + lost) tracks
        cost = self._cost(confirmed, boxes[high], conf[high] if self.fuse_score else None)
        pairs, un_trk, un_high = _match(cost, 1.0 - self.match_iou)
        self._apply([(confirmed[ti], high[di]) for ti, di in pairs], boxes, conf, classes)
        for ti, di in pairs:
            confirmed[ti].state = TrackState.TRACKED
            assigned[high[di]] = confirmed[ti].track_id

        # stage 2: low detections vs tracks that were tracked last frame and are unmatched
        rest = [confirmed[i] for i in un_trk if confirmed[i].state is TrackState.TRACKED]
        cost = self._cost(rest, boxes[low], None)
        pairs, un_rest, _ = _match(cost, 1.0 - self.low_match_iou)
        self._apply([(rest[ti], low[di]) for ti, di in pairs], boxes, conf, classes)
        for ti, di in pairs:
            assigned[low[di]] = rest[ti].track_id
        for i in un_rest:
            rest[i].state = TrackState.LOST

        # tentative tracks get the remaining high detections
        left = high[un_high]
        cost = self._cost(tentative, boxes[left], conf[left] if self.fuse_score else None)
        pairs, un_tent, un_left = _match(cost, 1.0 - self.match_iou)
        self._apply([(tentative[ti], left[di]) for ti, di in pairs], boxes, conf, classes)
        for ti, di in pairs:
            t = tentative[ti]
            t.state = TrackState.TRACKED
            t.track_id = self._next_id
            self._next_id += 1
            assigned[left[di]] = t.track_id
        for i in un_tent:
            tentative[i].state = TrackState.REMOVED

        # new tentative tracks, not on a vehicle a confirmed track already holds
        births = [left[di] for di in un_left if conf[left[di]] >= self.new_track_threshold]
        if births and self.new_track_max_iou is not None and (assigned > 0).any():
            held = np.flatnonzero(assigned > 0)
            iou = box_iou(boxes[births], boxes[held])
            blocked = iou >= self.new_track_max_iou
            if self.new_track_outscore is not None:
                # a second peak is weaker than the vehicle's own; a vehicle in front of
                # the held one, less hidden, usually scores higher than it
                blocked &= conf[births][:, None] < self.new_track_outscore * conf[held][None, :]
            births = [d for d, b in zip(births, blocked.any(axis=1), strict=True) if not b]
        for d in births:
            mean, cov = self.kf.initiate(_xyxy_to_cxcywh(boxes[d]))
            t = Track(
                0,
                TrackState.TENTATIVE,
                mean,
                cov,
                int(classes[d]),
                float(conf[d]),
                1,
                self.frame_id,
                self.frame_id,
                self._now,
            )
            if self.frame_id == 1:
                # nothing to confirm against on the first frame (as ByteTrack does)
                t.state, t.track_id = TrackState.TRACKED, self._next_id
                self._next_id += 1
                assigned[d] = t.track_id
            self._tracks.append(t)

        for tr in self._tracks:
            if tr.state is not TrackState.LOST:
                continue
            if self._now is not None and tr.last_t is not None:
                assert self.max_lost_s is not None  # frame times are kept only with it
                # (a millisecond's slack: a buffer of 1 s at 30 fps ends where 30 frames do)
                gone = self._now - tr.last_t > self.max_lost_s + 1e-3
            else:
                gone = self.frame_id - tr.last_frame > self.max_lost_frames
            if gone:
                tr.state = TrackState.REMOVED
        self._tracks = [tr for tr in self._tracks if tr.state is not TrackState.REMOVED]

        claimed = assigned > 0
        return detections[claimed].with_tracker_id(assigned[claimed])
