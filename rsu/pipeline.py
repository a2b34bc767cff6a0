"""The edge pipeline: one frame in, objects and warnings out.

Per frame (DESIGN.md "Data flow per frame"): preprocess → detect → track (image space) →
keypoints (one batch) → localisation with the current camera → ground filter per track →
safety → messages. Keypoint observations of well-seen vehicles also go to the
self-calibrator, which runs in a background thread (:class:`SelfCalWorker`) and hands a new
camera version back when it is better supported than the last one.

Before the first camera exists the pipeline still detects and tracks; its objects
messages say ``"calibrated": false`` and carry image boxes instead of ground positions.
A fixed camera from the configuration overrides self-calibration.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from typing import Any

import cv2
import numpy as np

from calibration.camera import Camera
from calibration.errors import CalibrationError
from calibration.geo import GeoReference
from calibration.selfcal import SelfCalConfig, SelfCalibrator, VehicleObservation
from calibration.templates import TEMPLATES, VEHICLE_CLASSES, load_templates
from rsu.config import RsuConfig
from rsu.detections import Detections, box_iou
from rsu.localize import (
    HIDDEN_FOOT_ABOVE_FRACTION,
    MIN_SCORE,
    box_agreement,
    box_ground_points,
    box_top_fix,
    hidden_feet,
    implied_box,
    in_front_of,
    localize_with_class_fits,
)
from rsu.messages import (
    CalibrationMessage,
    Message,
    ObjectsMessage,
    Sequencer,
    StatusMessage,
    WarningsMessage,
)
from rsu.preprocess import ContrastEnhancer, Stabilizer, apply_transform
from rsu.safety.engine import SafetyEngine
from rsu.safety.state import ROAD_USER_CLASSES, RoadUsers
from rsu.sources import Frame
from rsu.track import ByteTracker, GroundKalman, GroundState, create_motion_filter
from rsu.track.still import PatchStillness

log = logging.getLogger(__name__)

#: A top fix stands only if the other class templates that fit the box place the vehicle
#: within this distance of its own class's fix, m.
_TOP_FIX_AGREE_M = 2.5

#: Classes that get keypoints and a template fit (the detectors' generic "vehicle" too).
KEYPOINT_CLASSES = frozenset(VEHICLE_CLASSES) | {"vehicle"}
#: Footprint (length, width, height) of classes without a template, m.
_DEFAULT_DIMS = {
    "pedestrian": (0.5, 0.5, 1.7),
    "bicycle": (1.8, 0.6, 1.7),
    "motorcycle": (2.1, 0.8, 1.4),
}
_FILTERS = {"cv": "kalman-cv", "ca": "kalman-ca", "imm": "kalman-imm", "baseline": "seed003"}
#: Ground positions farther than this from the camera are not reported, m.
MAX_RANGE_M = 1000.0
#: A track's class is the keypoint network's vote once it is this sure on average.
_CLASS_VOTE_MIN = 0.5
#: Detector class names the keypoint network's class (and the fits' shape evidence)
#: replaces: class-agnostic detectors and COCO's "car"; bus and truck from COCO stand.
_REFINED_NAMES = ("vehicle", "car")
#: Class checks by template fits: at most one per track this often, s; each class's
#: log-likelihood relative to the best fit is tempered by this weight and capped at this
#: many nats per check; the checks count up to this many (see TrackInfo.voted_class); a
#: class the network never voted for has this share.
_CLASS_CHECK_S = 0.5
_CLASS_FIT_WEIGHT = 0.25
_CLASS_FIT_CAP = 6.0
_CLASS_FIT_CHECKS = 2
_CLASS_SHARE_FLOOR = 0.02
#: σ of a template fit's heading as a measurement of the direction of travel, rad
#: (GroundKalman.align_with_body after each keypoint fix of a moving vehicle; the cv and
#: ca filters, not imm or the seed-003 baseline). Fixed true
#: camera, CenterNet, 60 s of the intersection, seeds 0 / 1 / 2, against none: heading
#: MAE above 3 m/s 7.4 → 6.8° (seed 0, σ 5°); with 10°: speed MAE 1.65 / 2.01 / 1.34 →
#: 1.61 / 1.99 / 1.32 km/h, positions 1.061 / 1.064 / 0.969 → 1.046 / 1.077 / 0.966 m,
#: conflicts found 12 / 25 / 22 → 12 / 25 / 23 from 203 → 189 warned pairs (precision
#: 0.35 / 0.60 / 0.47 → 0.32 / 0.61 / 0.49); 2.5° and 5° cost positions. None: off.
_BODY_HEADING_STD: float | None = math.radians(10.0)
#: A track's heading is remembered (and used as the localisation prior) while its filter
#: moves at least this fast (m/s) with at most this heading σ (rad).
_HEADING_MIN_SPEED = 3.0
_HEADING_MAX_STD = math.radians(10.0)
#: A track without a ground fix in a frame reports its filter's prediction for this long
#: after its last fix, s.
_COAST_S = 0.5
#: The appearance test of standing still (``tracking.still_patch``) is skipped for a track
#: whose filter moves faster than this, m/s (a stopped vehicle's noisy filter rarely
#: does; the correlation costs 0.15-0.24 ms a track).
_PATCH_TEST_MAX_SPEED = 4.0
#: The picture's velocity (``tracking.patch_velocity_max_mps``): the image displacement of
#: a vehicle's texture over this span, s ...
_PATCH_VELOCITY_LAG_S = 0.4
#: ... carried to the ground through the plane at this share of the vehicle's height
#: (the texture's edges spread over the body; the box's centre is about half-way up) ...
_PATCH_VELOCITY_HEIGHT = 0.45
#: ... measured to this σ per axis and end, px (phase correlation of a still patch: 0.1-0.3),
#: with a further σ of this share of the speed for the plane's height being a guess.
_PATCH_VELOCITY_PX_STD = 0.3
_PATCH_VELOCITY_REL = 0.05
#: ... and only for boxes up to this size, px (longer side): a near vehicle's picture
#: changes scale as it moves, and the box's centre drifts over it (without this limit a
#: bus pulling away below the camera, seed 1, kept a speed of 0-0.6 m/s at 4-5.5 m/s and
#: ended 12 m off); its keypoint fixes are precise anyway.
_PATCH_VELOCITY_MAX_BOX_PX = 160.0
#: ... and only for tracks this old, s: a young filter's wide covariance takes any reading,
#: and on the real clip (320×240, FastestDet) young tracks' readings pulled the speeds'
#: 10th percentile from 41 to 31 km/h.
_PATCH_VELOCITY_MIN_AGE_S = 1.0
#: Innovation gate of the per-track Kalman filters, σ.
_FILTER_GATE = 3.0


class CameraState:
    """The current camera, its version and where it came from (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.camera: Camera | None = None
        self.version = 0
        self.source = "none"
        self.info: dict[str, Any] = {}

    def set(self, camera: Camera, version: int, source: str, info: dict[str, Any]) -> None:
        with self._lock:
            self.camera, self.version, self.source, self.info = camera, version, source, info

    def get(self) -> tuple[Camera | None, int]:
        with self._lock:
            return self.camera, self.version

    @property
    def calibrated(self) -> bool:
        return self.camera is not None


class SelfCalWorker:
    """Feeds observations to a :class:`SelfCalibrator` and refines off the hot path.

    ``on_version(estimate)`` is called from the worker thread with each newly published
    estimate. The queue is bounded: when full, observations are dropped and counted
    (the calibrator needs many vehicles, not every frame of each).

    ``inline``: no thread; observations are taken at once and :meth:`tick` refines every
    ``refine_every_s`` of frame time on the caller's thread. A file replayed faster than
    real time then gives the same cameras on every run, whatever the machine's load (in
    the background, how many frames pass during a solve depends on the CPU).
    """

    def __init__(
        self,
        calibrator: SelfCalibrator,
        on_version: Callable[[Any], None],
        *,
        refine_every_s: float = 2.0,
        maxsize: int = 2000,
        inline: bool = False,
    ) -> None:
        self.calibrator = calibrator
        self._on_version = on_version
        self._refine_every = refine_every_s
        self._q: queue.Queue[VehicleObservation | None] = queue.Queue(maxsize)
        self.dropped = 0
        self.refinements = 0
        self.errors = 0
        self.inline = inline
        self._next_refine_ts: float | None = None
        self._idle = threading.Event()
        self._idle.set()
        self._thread: threading.Thread | None = None
        if not inline:
            self._thread = threading.Thread(target=self._run, name="selfcal", daemon=True)
            self._thread.start()

    def submit(self, obs: VehicleObservation) -> None:
        if self.inline:
            self._update(obs)
            return
        try:
            self._q.put_nowait(obs)
            self._idle.clear()
        except queue.Full:
            self.dropped += 1

    def _refine(self) -> None:
        before = self.calibrator.version
        try:
            self.calibrator.refine()
        except (CalibrationError, np.linalg.LinAlgError, ValueError) as exc:
            self.errors += 1
            log.warning("self-calibration refinement failed: %s", exc)
            return
        self.refinements += 1
        if self.calibrator.version != before and self.calibrator.published is not None:
            self._on_version(self.calibrator.published)

    def _update(self, obs: VehicleObservation) -> None:
        try:
            self.calibrator.update(obs)
        except CalibrationError as exc:
            self.errors += 1
            log.debug("observation rejected: %s", exc)

    def tick(self, ts: float) -> None:
        """Inline mode: refine when ``refine_every_s`` of frame time has passed since the
        last refinement (the first one that long after the first frame). A no-op in the
        background, where the worker keeps its own clock."""
        if not self.inline:
            return
        if self._next_refine_ts is None:
            self._next_refine_ts = ts + self._refine_every
        elif ts >= self._next_refine_ts:
            if self.calibrator.pending:
                self._refine()
            self._next_refine_ts = ts + self._refine_every

    def _run(self) -> None:
        next_refine = time.monotonic() + self._refine_every
        while True:
            timeout = max(0.0, next_refine - time.monotonic())
            try:
                obs = self._q.get(timeout=timeout)
            except queue.Empty:
                obs = False  # type: ignore[assignment]
            if obs is None:
                return
            if obs is not False:
                self._update(obs)
            if time.monotonic() >= next_refine:
                if self.calibrator.pending:
                    self._refine()
                next_refine = time.monotonic() + self._refine_every
            if self._q.empty():
                self._idle.set()

    def drain(self, timeout: float = 30.0) -> None:
        """Wait until every submitted observation was taken, then refine once (tests,
        the end of a file source)."""
        end = time.monotonic() + timeout
        while not self._q.empty() and time.monotonic() < end:
            time.sleep(0.01)
        self._idle.wait(max(0.0, end - time.monotonic()))
        if self.calibrator.pending:
            self._refine()

    def close(self) -> None:
        if self._thread is not None:
            self._q.put(None)
            self._thread.join(5.0)


@dataclass
class TrackInfo:
    """What the pipeline remembers of one image-space track."""

    motion: Any
    first_t: float
    last_t: float
    class_votes: dict[str, float] = field(default_factory=dict)
    n_votes: int = 0
    #: per class, the sum over class checks of the (capped) log-likelihood of the
    #: vehicle's keypoints under its template relative to the best-fitting template
    fit_ll: dict[str, float] = field(default_factory=dict)
    n_fit_checks: int = 0
    #: time of the last class check by template fits, s
    last_class_t: float = -math.inf
    last_obs_t: float = -math.inf
    state: GroundState | None = None
    dims: tuple[float, float, float] | None = None
    scale: float = 1.0
    #: the ground filter's heading when the track last moved clearly, rad (NaN: never)
    heading: float = math.nan
    #: the heading of the track's last kept template fit (keypoint fix), rad (NaN: none)
    body_heading: float = math.nan
    #: time of the last ground fix fed to the filter, s
    last_fix_t: float = -math.inf
    #: time the keypoint network last saw this track, s
    last_kp_t: float = -math.inf
    #: time of this track's last re-cropped keypoint passes, s
    last_refine_t: float = -math.inf
    #: (t, u, v) of the box's bottom-centre in stabilised pixels over the still window
    #: (bounded by time in :meth:`standing_still`, whatever the frame rate)
    foot: deque[tuple[float, float, float]] = field(default_factory=deque)
    #: the appearance test of standing still (``tracking.still_patch``), made on first use
    patch: PatchStillness | None = None

    def standing_still(self, t: float, u: float, v: float, window_s: float,
                       tol_px: float, inlier_fraction: float = 1.0) -> bool:
        """Record the box's bottom-centre (u, v) at ``t``; True when it has stayed within
        ``tol_px`` over the last ``window_s`` (a track seen that long, without a gap of
        more than a quarter of the window). With ``inlier_fraction`` < 1 that share of the
        window's points must lie within ``tol_px / 2`` of their median instead: a detector
        box that jumps for a frame or two does not make a parked bus move."""
        foot = self.foot
        if foot and t - foot[-1][0] > window_s / 4:
            foot.clear()  # a gap (lost, coasting): the box may have moved meanwhile
        foot.append((t, u, v))
        while len(foot) > 1 and foot[1][0] <= t - window_s:
            foot.popleft()
        if t - foot[0][0] < window_s - 1e-6:
            return False
        us = [a for _, a, _ in foot]
        vs = [b for _, _, b in foot]
        if inlier_fraction >= 1.0:
            return math.hypot(max(us) - min(us), max(vs) - min(vs)) <= tol_px
        mu, mv = float(np.median(us)), float(np.median(vs))
        near = sum(math.hypot(a - mu, b - mv) <= tol_px / 2 for a, b in zip(us, vs, strict=True))
        return near >= inlier_fraction * len(us)

    def vote(self, cls: str, score: float) -> None:
        self.class_votes[cls] = self.class_votes.get(cls, 0.0) + score
        self.n_votes += 1

    def add_fit_check(self, loglik: dict[str, float]) -> None:
        """One class check: per class, the log-likelihood of the keypoints under its
        template relative to the best one (≤ 0)."""
        for c, v in loglik.items():
            self.fit_ll[c] = self.fit_ll.get(c, 0.0) + v
        self.n_fit_checks += 1

    def voted_class(self, shape: bool = True) -> str | None:
        """The track's class: the network's votes (each frame's most likely class and its
        probability), and — once the template fits were compared — their shape evidence.
        None while the winner's share (with fit checks: its posterior) is below one half.

        With fit checks, each class scores the log of its vote share (floored) plus the
        mean fit log-likelihood times the number of checks, counted up to
        ``_CLASS_FIT_CHECKS``: shape evidence can overrule a class head that sees a far bus
        as a car, but a bias of the fits cannot outgrow the network's votes without bound.
        ``shape=False``: the votes alone."""
        if not self.class_votes:
            return None
        if not self.fit_ll or not shape:
            cls, total = max(self.class_votes.items(), key=lambda kv: kv[1])
            return cls if total / max(self.n_votes, 1) >= _CLASS_VOTE_MIN else None
        names = sorted(set(self.class_votes) | set(self.fit_ll))
        weight = min(self.n_fit_checks, _CLASS_FIT_CHECKS) / self.n_fit_checks
        score = np.array([
            math.log(max(self.class_votes.get(c, 0.0) / max(self.n_votes, 1),
                         _CLASS_SHARE_FLOOR))
            + weight * self.fit_ll.get(c, 0.0) for c in names])
        post = np.exp(score - score.max())
        post /= post.sum()
        best = int(np.argmax(post))
        return names[best] if post[best] >= _CLASS_VOTE_MIN else None


@dataclass
class DetectedFrame:
    """A frame after preprocessing and detection (the hand-over to tracking onwards)."""

    frame: Frame
    image: np.ndarray  # the preprocessed image (the detector's and keypoints' input)
    to_ref: np.ndarray | None  # stabilisation: this frame's pixels → reference frame
    detections: Detections
    t_start: float  # time.perf_counter() when preprocessing began
    timings_ms: dict[str, float]


@dataclass
class FrameResult:
    """Everything the pipeline produced for one frame."""

    frame: Frame
    detections: Detections
    keypoints: Any
    classes: list[str]
    ground_xy: np.ndarray  # (N, 2) m, NaN where not localised
    states: list[GroundState | None]
    objects: ObjectsMessage
    warnings: WarningsMessage | None
    timings_ms: dict[str, float]
    messages: list[Message]


def _track_thresholds(detector: Any, tracking: Any) -> dict[str, Any]:
    """ByteTrack score thresholds: the config's, else the detector's ``track_thresholds``
    (``{"high_threshold": ..., ...}``, through wrappers), else ByteTrack's defaults.

    Score scales differ between detectors (a CenterNet peak of 0.35 is a sure vehicle, a
    FastestDet score of 0.35 is not), so the detector recommends its own."""
    rec: dict[str, float] = {}
    d = detector
    for _ in range(4):  # RoiFiltered / MotionGated wrap the real detector
        if isinstance(getattr(d, "track_thresholds", None), dict):
            rec = dict(d.track_thresholds)
            break
        d = getattr(d, "detector", None)
        if d is None:
            break
    out: dict[str, Any] = {k: float(v) for k, v in rec.items()
                           if k in ("high_threshold", "low_threshold", "new_track_threshold")}
    if "fuse_score" in rec:  # IoU × score only suits detectors whose sure boxes score ~1
        out["fuse_score"] = bool(rec["fuse_score"])
    for k in ("high_threshold", "low_threshold", "new_track_threshold"):
        v = getattr(tracking, k)
        if v is not None:
            out[k] = float(v)
    return out


def keypoint_model(config: RsuConfig) -> str | None:
    """The keypoint model ``config`` asks for: ``keypoints.model`` when set; else, with the
    shipped simulator-trained CenterNet detector, the keypoint model fine-tuned on its
    boxes in simulated scenes (``keypoints.infer.SIM_MODEL``); else None, the shipped
    model for any camera. (On the simulated intersection the fine-tuned model gave
    self-calibrated positions 1.12-1.38 m against 1.42-2.00 m; on the real clip video03 it
    kept the self-calibration in the wrong f / tilt branch: MODEL_CARD.md, step 5.)"""
    if config.keypoints.model is not None:
        return config.keypoints.model
    from rsu.detect import parse_detector_spec

    kind, model = parse_detector_spec(config.detector.spec)
    if kind == "centernet" and model is None:
        from keypoints.infer import SIM_MODEL

        return str(SIM_MODEL)
    return None


def _half_cores() -> int:
    """Threads for each of the two busy threads with detect-ahead: half the cores this
    process may use (measured on 2 cores: 42.7 fps against 38.4 with both networks on
    2 threads, and the latency beyond inference p99 22 ms against 58 ms)."""
    import os

    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        n = os.cpu_count() or 2
    return max(1, n // 2)


#: A box within this fraction of its longer side (or the floor below) of the image border is
#: cut by it: the learned detector's boxes of a vehicle running out of the frame stop a
#: few px short of the border (CenterNet: 1-14 px for a near truck 300 px long, 8 px for
#: an SUV 164 px long). 0.03 missed those: their box fixes put vehicles leaving below the
#: picture metres too far (fixed true camera, seed 0's 60 s: position RMSE 10-20 m from
#: the camera 1.23 → 0.70 m with 0.06).
BORDER_FRACTION = 0.06
#: ... or within this fraction of the image's height, whichever is more: a small vehicle
#: driving in from below the camera has a box a few dozen px tall that stops a heat-map
#: cell or two short of the border (CenterNet, 8.9 full-frame px a cell at 1280 × 720:
#: 8-19 px, 8-25 % of the box's height), its box fix 2-5 m too far. Fixed true camera,
#: seeds 0 / 1 / 2 of the demo: position RMSE 0.89 / 0.80 / 0.98 → 0.84 / 0.73 / 0.91 m,
#: 1 % of the samples left without a position (their RMSE was 2.8-4.8 m).
BORDER_FLOOR_FRACTION = 0.025
#: Keypoints this near (fraction of the box's longer side, 4 px at least) an image edge
#: that cuts their box are dropped (:func:`_at_cut_edge`; unchanged when the cut test
#: above widened: the zone was twice the old 0.03 margin).
EDGE_KEYPOINT_FRACTION = 0.06


def _border_margin(boxes: np.ndarray, fraction: float = BORDER_FRACTION,
                   floor_px: float = 2.0) -> np.ndarray:
    """(N,) px: how near the image border a box (N, 4) must come to count as cut by it
    (``fraction`` of its longer side, ``floor_px`` at least)."""
    side = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    return np.maximum(floor_px, fraction * side)


def _cut_sides(boxes: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N, 4) bool: box (N, 4) cut by the left, top, right, bottom image border."""
    w, h = size
    m = _border_margin(boxes, BORDER_FRACTION, max(2.0, BORDER_FLOOR_FRACTION * h))
    return np.column_stack([boxes[:, 0] <= m, boxes[:, 1] <= m, boxes[:, 2] >= w - m,
                            boxes[:, 3] >= h - m])


def _touches_border(boxes: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(N,) True where a box (N, 4) px is cut by the image border (:func:`_cut_sides`)."""
    return np.any(_cut_sides(boxes, size), axis=1)


def _ground_per_pixel(camera: Camera, boxes: np.ndarray) -> np.ndarray:
    """(N,) metres of ground one image pixel spans at the bottom-centre of boxes (N, 4),
    the larger of a step down and a step across (inf above the horizon)."""
    u = (boxes[:, 0] + boxes[:, 2]) / 2
    v = boxes[:, 3]
    pts = np.concatenate([np.column_stack([u, v]), np.column_stack([u, v + 1.0]),
                          np.column_stack([u + 1.0, v])])
    g = camera.intersect_plane(pts, 0.0)[:, :2].reshape(3, -1, 2)
    step = np.maximum(np.linalg.norm(g[1] - g[0], axis=1), np.linalg.norm(g[2] - g[0], axis=1))
    return np.where(np.isfinite(step), step, np.inf)


def _at_cut_edge(keypoints_px: np.ndarray, boxes: np.ndarray,
                 size: tuple[int, int]) -> np.ndarray:
    """(N, 12) True where a keypoint lies within the edge zone (``EDGE_KEYPOINT_FRACTION``)
    of an image edge its box is cut by. The network puts the keypoints of a vehicle's part
    outside the frame (the rear lights of a truck driving in from below) on the frame's
    edge, called visible: the template fit then fails or, worse, holds the vehicle there."""
    w, h = size
    cut = _cut_sides(boxes, size)
    m = _border_margin(boxes, EDGE_KEYPOINT_FRACTION, 4.0)[:, None]
    x, y = keypoints_px[..., 0], keypoints_px[..., 1]
    with np.errstate(invalid="ignore"):
        return ((cut[:, :1] & (x <= m)) | (cut[:, 1:2] & (y <= m))
                | (cut[:, 2:3] & (x >= w - m)) | (cut[:, 3:] & (y >= h - m)))


def _bearings_deg(geo: GeoReference | None, heading_rad: np.ndarray,
                  xy: np.ndarray) -> np.ndarray:
    """(N,) headings (rad) at ground points ``xy`` (N, 2) as compass bearings (clockwise
    from north) in [0, 360)."""
    h = np.asarray(heading_rad, np.float64).reshape(-1)
    if geo is not None:
        b = np.asarray(geo.heading_to_bearing(h, np.asarray(xy, np.float64).reshape(-1, 2)),
                       np.float64).reshape(-1)
    else:  # scene frame: +y along the optical axis, treat it as north
        b = np.degrees(math.pi / 2 - h)
    return b % 360.0


class EdgePipeline:
    """The per-frame edge processing, with the state it keeps across frames.

    Args:
        config: the validated configuration.
        detector: a :class:`rsu.detect.base.Detector` (built from the config if None).
        keypoints: a :class:`keypoints.infer.KeypointPredictor`, None to build one from the
            config, or False to run without keypoints.
        image_size: (W, H) of the source, needed by the self-calibrator.
        initial_camera: a camera to start from (e.g. persisted by an earlier run); one
            for frames of another size is ignored (with a warning), its version kept.
        on_camera: called with each new calibration message (persistence).
    """

    def __init__(
        self,
        config: RsuConfig,
        *,
        image_size: tuple[int, int],
        detector: Any = None,
        keypoints: Any = None,
        initial_camera: tuple[Camera, int, dict[str, Any]] | None = None,
        on_camera: Callable[[CalibrationMessage], None] | None = None,
        replay: bool = False,
    ) -> None:
        """``replay``: the frames come from a file faster than real time; with
        ``calibration.inline`` unset the self-calibration then runs inline (reproducible)."""
        self.config = config
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.sequencer = Sequencer()
        self._on_camera = on_camera
        self._pending: list[Message] = []
        self._pending_lock = threading.Lock()
        c = config
        if detector is None:
            from rsu.detect import create_detector, detector_takes_threads

            opts: dict[str, Any] = {}
            if c.detector.conf_threshold is not None:
                opts["conf_threshold"] = c.detector.conf_threshold
            threads = c.detector.threads or (_half_cores() if c.detector.ahead else None)
            if threads is not None and detector_takes_threads(c.detector.spec):
                opts["threads"] = threads
            detector = create_detector(c.detector.spec, motion_gate=c.detector.motion_gate,
                                       roi_mask=self._roi_mask(), **opts)
        self.detector = detector
        if keypoints is None and c.keypoints.enabled:
            from keypoints.infer import KeypointPredictor

            threads = c.keypoints.threads or (_half_cores() if c.detector.ahead else 2)
            keypoints = KeypointPredictor(keypoint_model(c), threads=threads)
        self.keypoints = keypoints or None
        self.enhancer = ContrastEnhancer(c.preprocess.clahe,
                                         dark_threshold=c.preprocess.dark_luminance)
        self.stabilizer = Stabilizer() if c.preprocess.stabilize else None
        self.tracker = ByteTracker(**_track_thresholds(detector, c.tracking),
                                   max_lost_s=c.tracking.max_age_s,
                                   new_track_max_iou=c.tracking.new_track_max_iou,
                                   lost_max_area_ratio=c.tracking.lost_max_area_ratio,
                                   new_track_outscore=c.tracking.new_track_outscore)
        self.tracks: dict[int, TrackInfo] = {}
        self.templates = (
            load_templates(c.calibration.template) if c.calibration.template else TEMPLATES
        )
        self.camera = CameraState()
        self.geo = (
            GeoReference.from_camera_position(c.geo.lat, c.geo.lon, c.geo.azimuth_deg,
                                              c.geo.alt_m)
            if c.geo.lat is not None and c.geo.lon is not None else None
        )
        self.safety = SafetyEngine(
            c.safety, geo=(lambda xy: self.geo.to_latlon(xy)) if self.geo else None
        )
        self.selfcal: SelfCalWorker | None = None
        if c.calibration.mode == "fixed":
            fc = c.calibration.fixed
            assert fc is not None  # validated by the config
            cam = Camera.from_pose(
                fc.f_px, fc.height_m, math.radians(fc.tilt_deg), math.radians(fc.roll_deg),
                cx=fc.cx if fc.cx is not None else self.image_size[0] / 2,
                cy=fc.cy if fc.cy is not None else self.image_size[1] / 2,
                k1=fc.k1, image_size=self.image_size,
            )
            self.camera.set(cam, 1, "fixed", {"f_px": fc.f_px, "camera_height_m": fc.height_m,
                                              "tilt_deg": fc.tilt_deg, "roll_deg": fc.roll_deg})
        else:
            if initial_camera is not None:
                cam, version, info = initial_camera
                if cam.image_size is not None and tuple(cam.image_size) != self.image_size:
                    # another camera or resolution behind the same store: not this camera;
                    # only its version is kept, so the new cameras' versions come after it
                    log.warning("ignoring the persisted calibration (version %d): it is for "
                                "%dx%d frames, this source gives %dx%d; self-calibrating "
                                "from zero", version, *cam.image_size, *self.image_size)
                    self.camera.version = version
                else:
                    self.camera.set(cam, version, "persisted", info)
            self.selfcal = SelfCalWorker(
                SelfCalibrator(self.image_size, templates=dict(self.templates),
                               config=SelfCalConfig(
                                   sigma_fraction=c.calibration.keypoint_noise_fraction,
                                   moved_ratio=c.calibration.moved_residual_ratio,
                                   moved_scale=c.calibration.moved_size_change,
                                   moved_confirm=c.calibration.moved_confirm)),
                self._on_selfcal_version,
                refine_every_s=c.calibration.refine_every_s,
                inline=replay if c.calibration.inline is None else c.calibration.inline,
            )
        self.frames = 0
        self.stage_ms: dict[str, float] = {}

    # --- calibration --------------------------------------------------------------------
    def _roi_mask(self) -> np.ndarray | None:
        poly = self.config.detector.roi_polygon
        if not poly:
            return None
        import cv2

        mask = np.zeros((self.image_size[1], self.image_size[0]), np.uint8)
        cv2.fillPoly(mask, [np.round(np.asarray(poly)).astype(np.int32)], 255)
        return mask

    def _on_selfcal_version(self, est: Any) -> None:
        _, current_version = self.camera.get()
        persisted_n = self.camera.info.get("n_vehicles", 0) if self.camera.source == "persisted" \
            else 0
        if est.n_vehicles < persisted_n:
            return  # a restart: keep the better-supported persisted camera until overtaken
        version = max(current_version, 0) + 1
        info = est.to_json()
        info["history"] = list(self.selfcal.calibrator.history) if self.selfcal else []
        self.camera.set(est.camera, version, "self", info)
        msg = self._calibration_message(time.time())
        with self._pending_lock:
            self._pending.append(msg)
        if self._on_camera is not None:
            self._on_camera(msg)
        log.info("camera version %d: f=%.1f px h=%.2f m tilt=%.2f° from %d vehicles",
                 version, est.f, est.height, math.degrees(est.tilt), est.n_vehicles)

    def _calibration_message(self, ts: float) -> CalibrationMessage:
        cam, version = self.camera.get()
        assert cam is not None
        pose = cam.pose()
        doc = {
            "f_px": cam.f, "camera_height_m": pose.height,
            "tilt_deg": math.degrees(pose.tilt), "roll_deg": math.degrees(pose.roll),
            "R": cam.R.tolist(), "T": cam.T.tolist(),
            "n_vehicles": 0, "n_observations": 0, "history": [],
        }
        doc.update({k: v for k, v in self.camera.info.items() if k in doc or k in (
            "reprojection_rmse_px", "uncertainty", "cx", "cy", "k1")})
        doc.update({"type": "calibration", "rsu_id": self.config.rsu_id,
                    "seq": self.sequencer.next("calibration"), "ts": ts,
                    "calib_version": version, "source": self.camera.source})
        return CalibrationMessage.model_validate(json.loads(json.dumps(doc)))

    # --- per frame ------------------------------------------------------------------------
    def process(self, frame: Frame) -> FrameResult:
        """Run every stage on ``frame``; returns the messages to publish."""
        return self.process_detected(self.detect_frame(frame))

    def detect_frame(self, frame: Frame) -> DetectedFrame:
        """The first two stages, preprocessing and detection: they keep no state that the
        later stages touch, so the service can run them one frame ahead in a worker
        thread (``detector.ahead``) while :meth:`process_detected` works on the last."""
        t_start = time.perf_counter()
        enhanced = self.enhancer.apply(frame.image)
        image = enhanced.image
        to_ref = None
        if self.stabilizer is not None:
            stab = self.stabilizer.register(image)
            to_ref = stab.transform
        t1 = time.perf_counter()
        dets = self.detector.detect(image)
        t2 = time.perf_counter()
        return DetectedFrame(frame, image, to_ref, dets, t_start,
                             {"preprocess": (t1 - t_start) * 1e3, "detect": (t2 - t1) * 1e3})

    def process_detected(self, detected: DetectedFrame) -> FrameResult:
        """Every stage after detection (tracking onwards) on a :meth:`detect_frame` result."""
        t_all = time.perf_counter()
        frame, image, to_ref, dets = (detected.frame, detected.image, detected.to_ref,
                                      detected.detections)
        timings: dict[str, float] = dict(detected.timings_ms)

        def lap(name: str, t0: float) -> float:
            now = time.perf_counter()
            timings[name] = (now - t0) * 1e3
            return now

        t0 = t_all
        tracked = self.tracker.update(dets, frame.ts)
        t0 = lap("track", t0)

        n = len(tracked)
        names = [str(s) for s in tracked.class_name] if n else []
        tids = tracked.tracker_id if n else np.zeros(0, int)
        boxes = np.asarray(tracked.xyxy, np.float64).reshape(-1, 4)
        is_kp = np.array([c in KEYPOINT_CLASSES for c in names], bool)
        kp_xy = np.full((n, 12, 2), np.nan)
        kp_score = np.zeros((n, 12))
        kps = None
        agree = np.zeros(n)
        deferred = np.zeros(n, bool)  # keypoints left to a later frame (budget)
        if self.keypoints is not None and np.any(is_kp):
            bw = boxes[:, 2] - boxes[:, 0]
            bh = boxes[:, 3] - boxes[:, 1]
            big = is_kp & (np.maximum(bw, bh) >= self.config.keypoints.min_box_px)
            budget = self.config.keypoints.max_per_frame
            if budget is not None and np.count_nonzero(big) > budget:
                deferred = self._over_budget(big, tids, np.maximum(bw, bh), budget, frame.ts)
                big &= ~deferred
            if np.any(big):
                mode = self.config.keypoints.refine
                due = np.zeros(n, bool)
                if mode == "all":
                    due = big.copy()
                elif mode == "calibration" and self.selfcal is not None:
                    # at most once per observation period per track, fed or not, and not
                    # for a track the calibrator holds all the observations it keeps of
                    every = self.config.calibration.observe_every_s
                    wants = self.selfcal.calibrator.wants
                    due = big & np.array([
                        frame.ts - self._track(int(t), frame.ts).last_refine_t >= every
                        and wants(int(t)) for t in tids], bool)
                kps, crop_boxes = self._keypoints(image, boxes[big], due[big])
                for row in np.flatnonzero(due):
                    self._track(int(tids[row]), frame.ts).last_refine_t = frame.ts
                kp_xy[big] = kps.xy
                kp_score[big] = kps.score
                agree[big] = box_agreement(kps.xy, crop_boxes)
                for row, k in zip(np.flatnonzero(big), range(len(kps)), strict=True):
                    info = self._track(int(tids[row]), frame.ts)
                    info.last_kp_t = frame.ts
                    info.vote(VEHICLE_CLASSES[int(kps.class_id[k])], float(kps.class_score[k]))
        if kps is not None and self.config.keypoints.occluded != "keep":
            hidden = in_front_of(kp_xy, boxes) | _at_cut_edge(kp_xy, boxes, self.image_size)
            if self.config.keypoints.occluded == "drop_visible":
                hidden &= kp_score >= MIN_SCORE
            kp_xy[hidden] = np.nan
            kp_score[hidden] = 0.0
        t0 = lap("keypoints", t0)
        raw_boxes = boxes
        if to_ref is not None and n:
            boxes = np.column_stack([apply_transform(boxes[:, :2], to_ref),
                                     apply_transform(boxes[:, 2:], to_ref)])
            ok = np.isfinite(kp_xy[..., 0])
            flat = kp_xy.reshape(-1, 2).copy()
            flat[ok.reshape(-1)] = apply_transform(flat[ok.reshape(-1)], to_ref)
            kp_xy = flat.reshape(n, 12, 2)

        # A detector that only says "vehicle" (motion) or "car" (COCO) learns the finer
        # class from the keypoint network (and the template fits' shape evidence);
        # bus/truck from COCO detectors stand. The self-calibration takes the network's
        # votes alone: the shape evidence is weighed with the current camera, which must
        # not choose the templates its own next estimate is fitted to.
        classes, cal_classes = [], []
        class_sure = np.ones(n, bool)
        for i in range(n):
            info = self._track(int(tids[i]), frame.ts)
            if names[i] not in _REFINED_NAMES:
                classes.append(names[i])
                cal_classes.append(names[i])
                continue
            voted = info.voted_class() if is_kp[i] else None
            net = info.voted_class(shape=False) if is_kp[i] else None
            classes.append(voted or "car")
            cal_classes.append(net or "car")
            class_sure[i] = net is not None  # "car" until the network's votes say otherwise

        # Only vehicles whose keypoints frame the same vehicle as their box, and whose
        # class (so template) is settled, teach the camera: a bus fitted as a car until
        # its votes add up would bias the size and so the focal length.
        well_seen = is_kp & class_sure & (agree >= self.config.calibration.min_box_agreement)
        self._feed_selfcal(frame.ts, tids, cal_classes, kp_xy, kp_score, well_seen)
        if self.selfcal is not None:
            self.selfcal.tick(frame.ts)
        t0 = lap("selfcal_feed", t0)

        camera, version = self.camera.get()
        ground = np.full((n, 2), np.nan)
        pos_std = np.full(n, np.nan)
        pos_cov: dict[int, np.ndarray] = {}  # row → (2, 2) m², for the Kalman filters
        body = np.full(n, np.nan)  # the template fit's heading (keypoint fixes), rad
        foot_hidden = np.zeros(n, bool)  # box fixes whose bottom a nearer user hides
        if camera is not None and n:
            # The heading a track last showed while clearly moving: a car stopped at a
            # light keeps it, where its filter's velocity heading is noise.
            prior = np.array([self.tracks[int(tids[i])].heading for i in range(n)])
            # A vehicle whose keypoints were deferred coasts on its filter this frame
            # rather than take a box-only fix (10x less precise).
            veh = np.flatnonzero(is_kp & ~deferred)
            if len(veh):
                # Class checks ride in the same batch as the fits (one batch costs little
                # more than its rows; a second one for a vehicle or two cost as much).
                cands = [c for c in VEHICLE_CLASSES if c in self.templates]
                check = np.zeros(0, np.intp)  # positions in veh due a class check
                if self.config.keypoints.class_from_fit and len(cands) >= 2:
                    check = np.array([
                        k for k, i in enumerate(veh) if names[i] in _REFINED_NAMES
                        and frame.ts - self.tracks[int(tids[i])].last_class_t
                        >= _CLASS_CHECK_S], np.intp)
                loc, check_cost, check_kept = localize_with_class_fits(
                    camera, kp_xy[veh], kp_score[veh],
                    [classes[i] if classes[i] in self.templates else "car" for i in veh],
                    boxes[veh], check, cands or ["car"], heading_prior=prior[veh],
                    templates=dict(self.templates))
                ground[veh] = loc.xy
                pos_std[veh] = loc.pos_std
                body[veh[loc.from_keypoints]] = loc.heading[loc.from_keypoints]
                if loc.cov is not None:
                    pos_cov.update(zip(veh.tolist(), loc.cov, strict=True))
                # A box cut by the image border says nothing about where the vehicle
                # touches the ground: without a keypoint fit, leave it unlocalised —
                # unless the bottom border alone cuts it, when its top edge places it.
                sides = _cut_sides(boxes[veh], self.image_size)
                cut = np.any(sides, axis=1) & ~loc.from_keypoints
                ground[veh[cut]] = np.nan
                below = np.flatnonzero(cut & sides[:, 3] & ~np.any(sides[:, :3], axis=1))
                if len(below):
                    ground[veh[below]] = self._top_fixes(
                        camera, boxes[veh[below]], [classes[i] for i in veh[below]],
                        prior[veh[below]])
                # A box whose bottom a nearer road user hides says as little: its bottom
                # edge is the nearer one's outline (tracking.hidden_foot)
                if self.config.tracking.hidden_foot == "drop":
                    on_top = hidden_feet(
                        boxes, above_px=HIDDEN_FOOT_ABOVE_FRACTION * self.image_size[1])
                    hid = veh[~loc.from_keypoints & ~cut & on_top[veh]]
                    ground[hid] = np.nan
                    foot_hidden[hid] = True
                for k, i in enumerate(veh):
                    info = self.tracks[int(tids[i])]
                    t = self.templates.get(classes[i]) or self.templates["car"]
                    s = float(np.clip(loc.scale[k], 0.8, 1.25)) if loc.from_keypoints[k] else 1.0
                    info.scale = 0.9 * info.scale + 0.1 * s
                    info.dims = (t.length_m * info.scale, t.width_m * info.scale,
                                 t.height_m * info.scale)
                    if loc.from_keypoints[k]:
                        info.body_heading = float(loc.heading[k])
                if len(check):
                    # every vehicle with keypoints enough for a fit, whether the fit of
                    # its current class was kept or fell back to the box: no car template
                    # accepts a far bus's keypoints, and a check only of the kept fits
                    # never heard the bus template that does
                    assert loc.cost is not None  # localize always reports its fits' costs
                    fitted = np.isfinite(loc.cost[check])
                    self._record_class_checks(frame.ts, tids[veh[check[fitted]]], cands,
                                              check_cost[fitted], check_kept[fitted],
                                              loc.from_keypoints[check[fitted]])
            other = np.flatnonzero(~is_kp & ~_touches_border(boxes, self.image_size))
            if len(other):
                ground[other] = box_ground_points(camera, boxes[other])
                pos_std[other] = 0.5
        # Rays grazing the horizon land absurdly far away: beyond the useful range of a
        # roadside camera a position is noise, so the object stays unlocalised.
        far = np.hypot(ground[:, 0], ground[:, 1]) > MAX_RANGE_M
        ground[far] = np.nan
        t0 = lap("localize", t0)

        states: list[GroundState | None] = []
        tcfg = self.config.tracking
        gray = None
        if (tcfg.still_patch is not None or tcfg.patch_velocity_max_mps is not None) and n:
            gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        # A box cut by the image border shows part of its vehicle: the part changes as the
        # vehicle moves, and the box's centre is not the picture's
        cut_rows = (_touches_border(raw_boxes, self.image_size)
                    if n and tcfg.patch_velocity_max_mps is not None else np.zeros(n, bool))
        foot_mpp = (_ground_per_pixel(camera, boxes)
                    if n and camera is not None and tcfg.still_max_m is not None
                    else np.zeros(n))
        for i in range(n):
            info = self.tracks[int(tids[i])]
            # Standing still in the image: the ground fixes' jitter (metres at 50 m) must
            # not become a speed, nor a queue of stopped cars a set of TTC conflicts.
            # (not by a box whose bottom edge is a nearer user's outline: that edge stands
            # still while the vehicle behind drives up to it)
            still = tcfg.still_px is not None and not foot_hidden[i] and info.standing_still(
                frame.ts, float(boxes[i, 0] + boxes[i, 2]) / 2, float(boxes[i, 3]),
                tcfg.still_window_s, tcfg.still_px, tcfg.still_inlier_fraction)
            if tcfg.still_max_m is not None and tcfg.still_px is not None:
                still &= bool(tcfg.still_px * foot_mpp[i] <= tcfg.still_max_m)
            if gray is not None:
                # ... or by the pixels under its box, whatever its box does (the
                # snapshots also serve the picture's velocity below)
                if info.patch is None:
                    info.patch = PatchStillness(window_s=tcfg.still_window_s,
                                                tol_px=tcfg.still_patch or 1.0)
                fast = (info.state is not None
                        and info.state.speed_mps > _PATCH_TEST_MAX_SPEED)
                compare = tcfg.still_patch is not None and not (still or fast)
                if compare and tcfg.still_max_m is not None:
                    compare = bool(tcfg.still_patch * foot_mpp[i] <= tcfg.still_max_m)
                still = info.patch.observe(frame.ts, gray, raw_boxes[i], to_ref,
                                           compare=compare) or still
            if np.all(np.isfinite(ground[i])):
                try:
                    meas = pos_cov.get(i) if isinstance(info.motion, GroundKalman) else None
                    info.state = info.motion.update(
                        frame.ts, ground[i], float(pos_std[i]) if meas is None else meas)
                    if still and isinstance(info.motion, GroundKalman):
                        info.state = info.motion.hold_still()
                    else:
                        if (_BODY_HEADING_STD is not None and np.isfinite(body[i])
                                and isinstance(info.motion, GroundKalman)):
                            info.state = info.motion.align_with_body(float(body[i]),
                                                                     _BODY_HEADING_STD)
                        if (tcfg.patch_velocity_max_mps is not None and gray is not None
                                and camera is not None and not cut_rows[i]
                                and max(raw_boxes[i, 2] - raw_boxes[i, 0],
                                        raw_boxes[i, 3] - raw_boxes[i, 1])
                                <= _PATCH_VELOCITY_MAX_BOX_PX
                                and frame.ts - info.first_t >= _PATCH_VELOCITY_MIN_AGE_S
                                and isinstance(info.motion, GroundKalman)
                                and info.state is not None
                                and info.state.speed_mps < tcfg.patch_velocity_max_mps):
                            self._patch_velocity(info, frame.ts, gray, raw_boxes[i], to_ref,
                                                 camera)
                except Exception as exc:  # a filter must never take the frame down
                    log.warning("ground filter of track %d failed: %s", tids[i], exc)
                info.last_fix_t = frame.ts
                s = info.state
                if (s is not None and s.speed_mps >= _HEADING_MIN_SPEED
                        and s.heading_std_rad <= _HEADING_MAX_STD):
                    info.heading = s.heading_rad
                states.append(info.state)
            elif info.state is not None and 0.0 < frame.ts - info.last_fix_t <= _COAST_S:
                # No usable fix this frame (keypoints rejected on a box cut by the image
                # border, typically a vehicle leaving the view): coast on the filter's
                # prediction for a short while rather than drop a well-tracked vehicle.
                try:
                    info.state = info.motion.predict(frame.ts)
                except Exception as exc:
                    log.warning("ground filter of track %d failed: %s", tids[i], exc)
                states.append(info.state)
            else:
                states.append(None)
        t0 = lap("filter", t0)

        warnings_msg = None
        warn_list = []
        if camera is not None:
            users = self._road_users(tids, classes, states)
            if len(users):
                warn_list = self.safety.step(users, frame.ts)
        t0 = lap("safety", t0)

        objects = self._objects_message(frame, tids, classes, tracked, boxes, states,
                                        pos_std, camera is not None, version,
                                        coasting_hidden=foot_hidden)
        messages: list[Message] = [objects]
        if warn_list:
            warnings_msg = WarningsMessage.model_validate({
                "type": "warnings", "rsu_id": self.config.rsu_id,
                "seq": self.sequencer.next("warnings"), "ts": frame.ts,
                "warnings": [self._warning_record(w) for w in warn_list],
            })
            messages.append(warnings_msg)
        with self._pending_lock:
            messages = self._pending + messages
            self._pending = []
        self._expire_tracks(frame.ts)
        lap("messages", t0)
        timings["total"] = (time.perf_counter() - t_all) * 1e3 + timings["preprocess"] \
            + timings["detect"]
        for k, v in timings.items():
            self.stage_ms[k] = 0.9 * self.stage_ms.get(k, v) + 0.1 * v
        self.frames += 1
        return FrameResult(frame, tracked, kps, classes, ground, states, objects,
                           warnings_msg, timings, messages)

    # --- helpers --------------------------------------------------------------------------
    def _track(self, tid: int, t: float) -> TrackInfo:
        info = self.tracks.get(tid)
        if info is None:
            name = _FILTERS.get(self.config.tracking.ground_model,
                                self.config.tracking.ground_model)
            # Kalman filters gate their innovations: one bad template fit must not throw
            # a track's position, speed and heading
            tcfg = self.config.tracking
            opts = ({"gate": _FILTER_GATE, "reset_after_s": tcfg.filter_reset_s,
                     "q": tcfg.process_noise}
                    if name.startswith("kalman") else {})
            info = TrackInfo(create_motion_filter(name, **opts), first_t=t, last_t=t)
            self.tracks[tid] = info
        info.last_t = t
        return info

    def _keypoints(self, image: np.ndarray, boxes: np.ndarray,
                   refine: np.ndarray) -> tuple[Any, np.ndarray]:
        """Keypoints of the vehicles in ``boxes`` (M, 4); those flagged in ``refine`` (M,)
        get ``keypoints.refine_passes`` more passes, each re-cropped on the box the last
        pass's keypoints imply. Returns (keypoints, the boxes of the last crops). A vehicle
        whose implied box drifted off its detection (IoU < 0.3: onto a neighbour,
        typically) keeps its last pass before the drift."""
        kps = self.keypoints.predict(image, boxes)
        det = np.asarray(boxes, np.float64)
        crop = det.copy()
        ok = np.asarray(refine, bool).copy()
        for _ in range(self.config.keypoints.refine_passes):
            if not np.any(ok):
                break
            hb = implied_box(np.asarray(kps.xy, np.float64))
            ok &= np.all(np.isfinite(hb), axis=1)
            ok[ok] = (hb[ok, 2] - hb[ok, 0] >= 2) & (hb[ok, 3] - hb[ok, 1] >= 2)
            ok[ok] = np.diag(box_iou(hb[ok], det[ok])) >= 0.3
            if not np.any(ok):
                break
            again = self.keypoints.predict(image, hb[ok])
            rows = np.flatnonzero(ok)
            merged = {f.name: np.array(getattr(kps, f.name), copy=True)
                      for f in fields(kps)}
            for name, arr in merged.items():
                arr[rows] = getattr(again, name)
            crop[rows] = hb[rows]
            kps = replace(kps, **merged)
        return kps, crop

    def _patch_velocity(self, info: TrackInfo, t: float, gray: np.ndarray, box: np.ndarray,
                        to_ref: np.ndarray | None, camera: Camera) -> None:
        """Fuse the velocity the picture of a slow vehicle shows over the last 0.4 s: its
        texture's image displacement, carried to the ground through the plane at about
        half the vehicle's height."""
        assert info.patch is not None
        got = info.patch.displacement(t, gray, box, to_ref, lag_s=_PATCH_VELOCITY_LAG_S)
        if got is None:
            return
        p_then, p_now, dt = got
        z = _PATCH_VELOCITY_HEIGHT * (info.dims[2] if info.dims is not None else 1.5)
        pts = np.vstack([p_then, p_now, p_now + np.eye(2)])  # + 1 px in u, in v
        w = camera.intersect_plane(pts, z)[:, :2]
        if not np.all(np.isfinite(w)):
            return
        v = (w[1] - w[0]) / dt
        jac = np.column_stack([w[2] - w[1], w[3] - w[1]])  # m per px
        sigma_px = _PATCH_VELOCITY_PX_STD
        cov = 2.0 * sigma_px**2 * (jac @ jac.T) / dt**2
        cov += ((_PATCH_VELOCITY_REL * float(np.hypot(*v))) ** 2 + 0.05**2) * np.eye(2)
        info.state = info.motion.observe_velocity(v, cov, lag_s=dt / 2)

    def _top_fixes(self, camera: Camera, boxes: np.ndarray, classes: list[str],
                   heading: np.ndarray) -> np.ndarray:
        """(K, 2) ground positions of K vehicles whose boxes the bottom border alone cuts
        and whose keypoints gave no fit, from their boxes' top edges
        (:func:`box_top_fix`); NaN where that is not plausible. The fix rests on the
        class's height, and a vehicle cut in half is easily misnamed (a bus's rear looks
        like a car's): it is placed only if every class template that fits its box puts
        it within ``_TOP_FIX_AGREE_M`` of its own class's fix."""
        names = [c for c in VEHICLE_CLASSES if c in self.templates] or ["car"]
        own = [c if c in self.templates else "car" for c in classes]
        k, m = len(boxes), len(names)
        rows = np.r_[np.arange(k), np.repeat(np.arange(k), m)]
        dims = np.array([(self.templates[c].length_m, self.templates[c].width_m,
                          self.templates[c].height_m) for c in own + names * k]).reshape(-1, 3)
        xy, ok = box_top_fix(camera, boxes[rows], dims[:, 0], dims[:, 1], dims[:, 2],
                             heading[rows], self.image_size[1])
        alt_xy = xy[k:].reshape(k, m, 2)
        spread = np.linalg.norm(alt_xy - xy[:k, None, :], axis=2)
        agree = ~np.any(ok[k:].reshape(k, m) & ~(spread <= _TOP_FIX_AGREE_M), axis=1)
        return np.where((ok[:k] & agree)[:, None], xy[:k], np.nan)

    def _over_budget(self, big: np.ndarray, tids: np.ndarray, side: np.ndarray, budget: int,
                     t: float) -> np.ndarray:
        """(N,) True for the rows of ``big`` whose keypoints wait for a later frame: all but
        the ``budget`` tracks longest without keypoints (ties: the larger box first)."""
        rows = np.flatnonzero(big)
        last = np.array([self._track(int(tids[r]), t).last_kp_t for r in rows])
        order = np.lexsort((-side[rows], last))
        deferred = np.zeros(len(big), bool)
        deferred[rows[order[budget:]]] = True
        return deferred

    def _expire_tracks(self, t: float) -> None:
        ttl = self.config.tracking.max_age_s
        for tid in [k for k, v in self.tracks.items() if t - v.last_t > ttl]:
            del self.tracks[tid]

    def _feed_selfcal(self, ts: float, tids: np.ndarray, classes: list[str], kp_xy: np.ndarray,
                      kp_score: np.ndarray, is_kp: np.ndarray) -> None:
        if self.selfcal is None:
            return
        cfg = self.config.calibration
        wants = self.selfcal.calibrator.wants
        for i in np.flatnonzero(is_kp):
            info = self.tracks[int(tids[i])]
            if ts - info.last_obs_t < cfg.observe_every_s or classes[i] not in self.templates \
                    or not wants(int(tids[i])):
                continue
            score = np.where(np.isfinite(kp_xy[i, :, 0]), kp_score[i], 0.0)
            score = np.where(score >= 0.5, score, 0.0)
            if np.count_nonzero(score) < cfg.min_keypoints:
                continue
            uv = np.nan_to_num(kp_xy[i])
            self.selfcal.submit(VehicleObservation(ts, int(tids[i]), classes[i],
                                                   np.column_stack([uv, score])))
            info.last_obs_t = ts

    def _record_class_checks(self, ts: float, tids: np.ndarray, cands: list[str],
                             cost: np.ndarray, kept: np.ndarray,
                             own_kept: np.ndarray) -> None:
        """Record each class's shape log-likelihood for the tracks ``tids`` due a class
        check (those whose class comes from the keypoint network, at most every
        ``_CLASS_CHECK_S`` per track; each with keypoints enough for a fit), from the
        (len(tids), K) ``cost`` and ``kept`` of :func:`rsu.localize.class_fits` over the
        K ``cands``. ``own_kept`` (one per track): whether the fit with its current class
        was kept. Where it was not, the check counts only if some template's fit is
        kept: keypoints no template explains (a motion blob over two queued cars) would
        otherwise make it a bus."""
        for k, tid in enumerate(np.asarray(tids).tolist()):
            info = self.tracks[int(tid)]
            info.last_class_t = ts
            c = cost[k]
            if not np.all(np.isfinite(c)):
                continue  # too few keypoints for any fit
            if not own_kept[k] and not kept[k].any():
                continue  # no template explains these keypoints
            ll = -_CLASS_FIT_WEIGHT * (c - c.min())
            info.add_fit_check({n: float(max(v, -_CLASS_FIT_CAP))
                                for n, v in zip(cands, ll, strict=True)})

    def _road_users(self, tids: np.ndarray, classes: list[str],
                    states: list[GroundState | None]) -> RoadUsers:
        rows = [i for i, s in enumerate(states) if s is not None]
        if not rows:
            return RoadUsers.empty()
        ids, cls, xy, v, a, hd, ln, wd, sd = [], [], [], [], [], [], [], [], []
        for i in rows:
            s = states[i]
            info = self.tracks[int(tids[i])]
            c = classes[i] if classes[i] in ROAD_USER_CLASSES else "car"
            dims = info.dims or _DEFAULT_DIMS.get(c) or (
                TEMPLATES[c].length_m, TEMPLATES[c].width_m, TEMPLATES[c].height_m)
            ids.append(int(tids[i]))
            cls.append(c)
            xy.append((s.x, s.y))
            v.append((s.vx, s.vy))
            a.append((s.ax, s.ay) if np.isfinite(s.ax) and np.isfinite(s.ay) else (0.0, 0.0))
            hd.append(self._safety_heading(info, s))
            ln.append(dims[0])
            wd.append(dims[1])
            # NaN: the motion model gives no σ (the seed-003 baseline): taken as exact
            sd.append(0.0 if math.isnan(s.speed_std_mps) else s.speed_std_mps)
        return RoadUsers(np.array(ids), np.array(cls), np.array(xy), np.array(v), np.array(a),
                         np.array(hd), np.array(ln), np.array(wd), np.array(sd))

    def _safety_heading(self, info: TrackInfo, s: GroundState) -> float:
        """The heading a road user's box takes in the safety stage, rad.

        A moving user's is its filter's. Below the safety stage's heading-hold speed the
        velocity's direction is noise, and a stopped 12-m bus turned by it reaches across
        the next lane: the heading the track last had while clearly moving, else its
        last template fit's (a vehicle standing since before the service started), else
        the filter's. (The safety stage's own memory holds a heading only from frames in
        which it saw the user at or above that speed.)
        """
        if s.speed_mps < self.config.safety.heading_hold_speed_mps:
            for h in (info.heading, info.body_heading):
                if math.isfinite(h):
                    return h
        return s.heading_rad if math.isfinite(s.heading_rad) else 0.0

    def _warning_record(self, w: Any) -> dict[str, Any]:
        d = w.to_dict(extras=False)
        return {k: d.get(k) for k in ("kind", "severity", "objects", "ttc_s", "pet_s", "lat",
                                      "lon", "valid_until")}

    def _objects_message(self, frame: Frame, tids: np.ndarray, classes: list[str],
                         tracked: Detections, boxes: np.ndarray,
                         states: list[GroundState | None], pos_std: np.ndarray,
                         calibrated: bool, version: int,
                         coasting_hidden: np.ndarray | None = None) -> ObjectsMessage:
        """``coasting_hidden`` (N,): rows coasting because a nearer road user hides their
        wheels (``tracking.hidden_foot``), sent with their predicted position but no speed:
        a track that slid from a moving vehicle onto a stopped one behind another would
        coast on the first one's velocity."""
        objs = []
        conf = np.asarray(tracked.confidence) if len(tracked) else np.zeros(0)
        # GPS positions and compass bearings of all localised objects in one call each
        # (pyproj per object costs a third of a millisecond)
        located = [i for i, s in enumerate(states) if s is not None]
        xy_all = np.array([(states[i].x, states[i].y) for i in located]).reshape(-1, 2)
        head_all = np.array([states[i].heading_rad for i in located])
        bearing = _bearings_deg(self.geo, np.nan_to_num(head_all), xy_all)
        latlon = (np.asarray(self.geo.to_latlon(xy_all))
                  if self.geo is not None and located else None)
        row_of = {i: k for k, i in enumerate(located)}
        max_std = self.config.tracking.report_speed_max_std_mps or math.inf
        send_disputed = self.config.tracking.report_disputed_speed
        for i in range(len(tids)):
            s = states[i]
            rec: dict[str, Any] = {"id": int(tids[i]), "class": classes[i],
                                   "conf": float(np.clip(conf[i], 0, 1)),
                                   "box_px": [float(v) for v in boxes[i]]}
            if s is not None:
                k = row_of[i]
                rec.update({"x_m": float(s.x), "y_m": float(s.y),
                            "pos_std_m": float(min(max(s.pos_std_m, float(pos_std[i])), 1e4))})
                # a speed the filter does not know (a track just taken up, a filter just
                # restarted on a jumped fix, one whose fixes it is gating) is not sent:
                # null, as DESIGN.md has a field the edge cannot fill yet (NaN σ: the
                # seed-003 baseline gives none). The safety stage still extrapolates a
                # gated filter's speed: an emergency brake is when fixes disagree most.
                known = not s.speed_std_mps > max_std
                if known and not send_disputed:
                    known = not getattr(self.tracks[int(tids[i])].motion, "disputed", False)
                if coasting_hidden is not None and coasting_hidden[i]:
                    known = False
                if known:
                    rec["speed_mps"] = float(min(s.speed_mps, 200.0))
                    if np.isfinite(s.accel_mps2):
                        rec["accel_mps2"] = float(np.clip(s.accel_mps2, -100, 100))
                    if s.speed_mps > 0.5 and np.isfinite(s.heading_rad):
                        rec["heading_deg"] = float(bearing[k])
                if latlon is not None:
                    rec.update({"lat": float(latlon[k, 0]), "lon": float(latlon[k, 1])})
                dims = self.tracks[int(tids[i])].dims or _DEFAULT_DIMS.get(classes[i])
                if dims:
                    rec.update({"length_m": float(dims[0]), "width_m": float(dims[1]),
                                "height_m": float(dims[2])})
            objs.append(rec)
        return ObjectsMessage.model_validate({
            "type": "objects", "rsu_id": self.config.rsu_id,
            "seq": self.sequencer.next("objects"), "ts": frame.ts, "frame": frame.index,
            "calib_version": version if calibrated else None,
            "calibrated": calibrated, "objects": objs,
        })

    def status_message(self, ts: float, **extra: Any) -> StatusMessage:
        """A ``status`` message: calibration state, fps, per-stage times, plus ``extra``."""
        cam, version = self.camera.get()
        doc = {"type": "status", "rsu_id": self.config.rsu_id,
               "seq": self.sequencer.next("status"), "ts": ts,
               "calibrated": cam is not None, "calib_version": version,
               "calibration_source": self.camera.source, "frames": self.frames,
               "stage_ms": {k: round(v, 3) for k, v in self.stage_ms.items()},
               "tracks": len(self.tracks)}
        if self.selfcal is not None:
            doc["selfcal"] = {"vehicles": self.selfcal.calibrator.n_vehicles,
                              "dropped": self.selfcal.dropped,
                              "refinements": self.selfcal.refinements}
        doc.update(extra)
        return StatusMessage.model_validate(doc)

    def calibration_message(self, ts: float) -> CalibrationMessage | None:
        """The current camera as a calibration message (None before the first)."""
        return self._calibration_message(ts) if self.camera.calibrated else None

    def close(self) -> None:
        if self.selfcal is not None:
            self.selfcal.close()


__all__ = ["CameraState", "DetectedFrame", "EdgePipeline", "FrameResult", "SelfCalWorker"]
