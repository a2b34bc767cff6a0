"""Detector protocol, name registry and the wrappers every detector can use.

A detector is anything with ``name`` and ``detect(frame) -> Detections``. Detectors are
created by name through :func:`create_detector` from a ``KIND[:MODEL]`` spec (the
``--detector`` CLI flag); an unknown kind raises :class:`ConfigError` listing every valid
one. Detector modules are imported only when chosen, so the weight-free ``motion``
detector never loads onnxruntime.

Two wrappers compose with any detector:

* :class:`RoiFiltered` — keeps detections whose bottom-centre lies inside a
  region-of-interest mask.
* :class:`MotionGated` — runs the wrapped detector only where there is motion (as NVRs
  such as Frigate do): no motion, no inference; otherwise it runs on the crop around the
  moving regions, which also gives small distant vehicles more of the network's input.
"""

from __future__ import annotations

import importlib
import logging
import os
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
from numpy.typing import NDArray

from rsu.detections import Detections, box_intersection
from rsu.errors import ConfigError, InputError, ModelError

log = logging.getLogger(__name__)


@runtime_checkable
class Detector(Protocol):
    """What the pipeline needs from a detector."""

    name: str

    def detect(self, frame: np.ndarray) -> Detections:
        """Boxes in ``frame`` ((H, W, 3) BGR uint8), in its pixel coordinates."""
        ...


DetectorFactory = Callable[..., Detector]

#: COCO-80 class index → project class (person, bicycle, car, motorcycle, bus, truck), for
#: the COCO-trained network detectors.
COCO_TO_PROJECT: dict[int, str] = {
    0: "pedestrian",
    1: "bicycle",
    2: "car",
    3: "motorcycle",
    5: "bus",
    7: "truck",
}

# kind -> factory, or "module:function" imported on first use.
_REGISTRY: dict[str, DetectorFactory | str] = {
    "motion": "rsu.detect.motion:create",
    "fastestdet": "rsu.detect.fastestdet:create",
    "yolo": "rsu.detect.yolo:create",
    "centernet": "rsu.detect.centernet:create",
}


#: kinds whose factory takes ``threads`` (onnxruntime intra-op threads of their network)
_THREADED: set[str] = {"fastestdet", "yolo", "centernet"}


def register_detector(kind: str, factory: DetectorFactory | str, *,
                      threads: bool = False) -> None:
    """Add (or replace) a detector kind; ``factory(model: str | None, **options)``.

    Args:
        threads: the factory takes a ``threads`` option (CPU threads of its inference),
            which the pipeline then sets to its share of the cores.
    """
    if not kind or ":" in kind:
        raise ConfigError(f"detector kind must be a non-empty name without ':', got {kind!r}")
    _REGISTRY[kind] = factory
    if threads:
        _THREADED.add(kind)
    else:
        _THREADED.discard(kind)


def detector_takes_threads(spec: str) -> bool:
    """Whether the detector of ``KIND[:MODEL]`` takes a ``threads`` option."""
    return parse_detector_spec(spec)[0] in _THREADED


def available_detectors() -> tuple[str, ...]:
    """Every registered detector kind, sorted."""
    return tuple(sorted(_REGISTRY))


def parse_detector_spec(spec: str) -> tuple[str, str | None]:
    """Split ``KIND[:MODEL]`` into ``(kind, model or None)``; only the first ':' splits."""
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(
            f"detector spec must be KIND[:MODEL] with KIND one of "
            f"{', '.join(available_detectors())}; got {spec!r}"
        )
    kind, sep, model = spec.strip().partition(":")
    return kind, (model if sep and model else None)


def create_detector(
    spec: str,
    *,
    roi_mask: np.ndarray | None = None,
    motion_gate: bool = False,
    motion_options: dict[str, Any] | None = None,
    **options: Any,
) -> Detector:
    """Build a detector from ``"motion"``, ``"yolo:PATH"`` or ``"fastestdet[:PATH]"``.

    Args:
        spec: ``KIND[:MODEL]``.
        roi_mask: optional (H, W) mask; detections whose bottom-centre is outside are
            dropped.
        motion_gate: run the detector only where a motion detector sees motion.
        motion_options: options of the gating :class:`~rsu.detect.motion.MotionDetector`.
        options: passed to the kind's factory (thresholds, class map, threads, ...).
    """
    kind, model = parse_detector_spec(spec)
    if kind not in _REGISTRY:
        raise ConfigError(
            f"unknown detector kind {kind!r}; valid kinds: {', '.join(available_detectors())}"
        )
    factory = _REGISTRY[kind]
    if isinstance(factory, str):
        module, _, func = factory.partition(":")
        factory = getattr(importlib.import_module(module), func)
        _REGISTRY[kind] = factory
    try:
        det: Detector = factory(model, **options)
    except TypeError as exc:
        raise ConfigError(f"bad option for detector {kind!r}: {exc}") from None
    if motion_gate:
        if kind == "motion":
            raise ConfigError("motion_gate makes no sense with the motion detector itself")
        from rsu.detect.motion import MotionDetector

        det = MotionGated(det, MotionDetector(**(motion_options or {})))
    if roi_mask is not None:
        det = RoiFiltered(det, roi_mask)
    return det


# ---------------------------------------------------------------------------------------
# shared helpers
# ---------------------------------------------------------------------------------------
def nms(
    xyxy: NDArray[np.floating],
    scores: NDArray[np.floating],
    class_ids: NDArray[np.integer] | None,
    iou_threshold: float,
    score_threshold: float = 0.0,
) -> NDArray[np.intp]:
    """Indices kept by non-maximum suppression (``cv2.dnn.NMSBoxes``), best first.

    With ``class_ids`` the suppression is per class; without, across classes (one box
    per object even when the network hesitates between car and truck).
    """
    if len(xyxy) == 0:
        return np.zeros(0, np.intp)
    xywh = np.column_stack(
        [xyxy[:, 0], xyxy[:, 1], xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1]]
    ).astype(np.float64)
    sc = np.asarray(scores, np.float64)
    if class_ids is None:
        keep = cv2.dnn.NMSBoxes(
            xywh.tolist(), sc.tolist(), float(score_threshold), float(iou_threshold)
        )
    else:
        keep = cv2.dnn.NMSBoxesBatched(
            xywh.tolist(),
            sc.tolist(),
            np.asarray(class_ids, np.int32).tolist(),
            float(score_threshold),
            float(iou_threshold),
        )
    keep = np.asarray(keep, np.intp).reshape(-1)
    return keep[np.argsort(-sc[keep], kind="stable")]


def suppress_contained(
    xyxy: NDArray[np.floating],
    scores: NDArray[np.floating],
    contained: float,
    score_ratio: float = 0.5,
) -> NDArray[np.bool_]:
    """(N,) True for the boxes to keep: a box of which at least ``contained`` of the area
    lies inside a larger kept box scoring at least ``score_ratio`` times as high is dropped.

    Peak-based detectors (CenterNet) put several peaks on a long vehicle: besides the whole
    truck, a box on its cab or on one half, which IoU suppression keeps (the IoU of a part
    with the whole is small) and which would become a second track on the same vehicle.
    Boxes are visited from the largest down, so a part is tested against the wholes that
    survived.
    """
    xy = np.asarray(xyxy, np.float64).reshape(-1, 4)
    sc = np.asarray(scores, np.float64).reshape(-1)
    n = len(xy)
    keep = np.ones(n, bool)
    if n < 2:
        return keep
    area = np.maximum(xy[:, 2] - xy[:, 0], 0) * np.maximum(xy[:, 3] - xy[:, 1], 0)
    inter = box_intersection(xy, xy)
    # inside[a, b]: box b lies (mostly) inside the larger box a, which scores high enough
    inside = (inter >= contained * area[None, :]) & (area[:, None] > area[None, :]) \
        & (sc[:, None] >= score_ratio * sc[None, :])
    for a in np.argsort(-area, kind="stable"):
        if keep[a]:
            keep[inside[a]] = False
    return keep


def onnx_session(path: str | os.PathLike[str], threads: int | None = None) -> Any:
    """An onnxruntime CPU session for ``path``; :class:`ModelError` if it cannot load.

    Args:
        threads: intra-op threads (None: onnxruntime's default, one per core).
    """
    import onnxruntime as ort

    opts = ort.SessionOptions()
    if threads is not None:
        if threads < 1:
            raise ConfigError(f"threads must be >= 1, got {threads}")
        opts.intra_op_num_threads = int(threads)
    # Idle worker threads spinning for work steal the cores the rest of the pipeline
    # (decode, motion, tracking) needs on a 2-4 core box: measured 28 ms vs 9 ms per
    # FastestDet frame on a busy 2-core machine.
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(
            str(path), sess_options=opts, providers=["CPUExecutionProvider"]
        )
    except Exception as exc:  # onnxruntime raises its own untyped errors on bad files
        raise ModelError(f"cannot load ONNX model {path}: {exc}") from exc


def check_detector_options(
    score_threshold: float, nms_threshold: float, class_map: Any | None
) -> dict[int, str]:
    """Validate a network detector's thresholds and class map (detector class id → project
    class name; default: COCO → project); returns the class map as a dict."""
    from rsu.detections import CLASS_IDS

    if not 0.0 <= score_threshold <= 1.0:
        raise ConfigError(f"score_threshold must be in [0, 1], got {score_threshold}")
    if not 0.0 < nms_threshold <= 1.0:
        raise ConfigError(f"nms_threshold must be in (0, 1], got {nms_threshold}")
    cmap = dict(COCO_TO_PROJECT if class_map is None else class_map)
    bad = [v for v in cmap.values() if v not in CLASS_IDS]
    if bad:
        raise ConfigError(f"class_map names unknown classes {bad}; valid: {', '.join(CLASS_IDS)}")
    return cmap


def check_frame(frame: np.ndarray) -> None:
    """Raise :class:`InputError` unless ``frame`` is an (H, W, 3) uint8 BGR image."""
    if (
        not isinstance(frame, np.ndarray)
        or frame.dtype != np.uint8
        or frame.ndim != 3
        or frame.shape[2] != 3
    ):
        raise InputError(
            "frame must be an (H, W, 3) uint8 BGR array, got "
            f"{type(frame).__name__} {getattr(frame, 'shape', '')} {getattr(frame, 'dtype', '')}"
        )


# ---------------------------------------------------------------------------------------
# wrappers
# ---------------------------------------------------------------------------------------
class RoiFiltered:
    """Drop detections whose bottom-centre (ground contact) lies outside ``mask``.

    Args:
        detector: the wrapped detector.
        mask: (H, W) array, non-zero inside the region of interest; frames must match it.
    """

    def __init__(self, detector: Detector, mask: np.ndarray) -> None:
        m = np.asarray(mask)
        if m.ndim != 2:
            raise ConfigError(f"ROI mask must be a 2-D (H, W) array, got shape {m.shape}")
        self.detector = detector
        self.mask = m != 0
        self.name = detector.name

    def detect(self, frame: np.ndarray) -> Detections:
        if frame.shape[:2] != self.mask.shape:
            raise InputError(
                f"frame size {frame.shape[:2]} does not match the ROI mask {self.mask.shape}"
            )
        det = self.detector.detect(frame)
        if not len(det):
            return det
        h, w = self.mask.shape
        bc = det.bottom_center
        u = np.clip(bc[:, 0].astype(int), 0, w - 1)
        # the bottom edge itself is one past the last object row
        v = np.clip(np.ceil(bc[:, 1]).astype(int) - 1, 0, h - 1)
        return det[self.mask[v, u]]


class MotionGated:
    """Run ``detector`` only on the part of the frame where ``motion`` sees movement.

    Each frame goes to the motion detector (which must see every frame to keep its
    background model). No motion: no inference, empty result. Otherwise the union of the
    moving boxes, padded by ``pad_frac`` of its size (at least ``min_crop_px``) and grown
    to the frame's aspect ratio, is cropped and detected; boxes are shifted back, and only
    those touching a moving region are kept. A vehicle that stops therefore stops being
    detected: the tracker's job is to carry it, the documented cost of gating.

    Attributes:
        frames, skipped: counters, for the metrics.
    """

    def __init__(
        self,
        detector: Detector,
        motion: Detector,
        *,
        pad_frac: float = 0.25,
        min_crop_px: int = 96,
        full_frame_frac: float = 0.6,
    ) -> None:
        self.detector = detector
        self.motion = motion
        self.name = detector.name
        self.pad_frac = float(pad_frac)
        self.min_crop_px = int(min_crop_px)
        self.full_frame_frac = float(full_frame_frac)
        self.frames = 0
        self.skipped = 0

    def crop_box(self, moving: Detections, width: int, height: int) -> tuple[int, int, int, int]:
        """Crop ``(x1, y1, x2, y2)`` px around the moving boxes, frame-aspect, in bounds."""
        x1, y1 = moving.xyxy[:, :2].min(axis=0)
        x2, y2 = moving.xyxy[:, 2:].max(axis=0)
        cw = max((x2 - x1) * (1 + 2 * self.pad_frac), self.min_crop_px)
        ch = max((y2 - y1) * (1 + 2 * self.pad_frac), self.min_crop_px)
        aspect = width / height
        cw, ch = max(cw, ch * aspect), max(ch, cw / aspect)
        cw, ch = min(cw, width), min(ch, height)
        cx = float(np.clip((x1 + x2) / 2, cw / 2, width - cw / 2))
        cy = float(np.clip((y1 + y2) / 2, ch / 2, height - ch / 2))
        return (round(cx - cw / 2), round(cy - ch / 2), round(cx + cw / 2), round(cy + ch / 2))

    def detect(self, frame: np.ndarray) -> Detections:
        self.frames += 1
        moving = self.motion.detect(frame)
        if not len(moving):
            self.skipped += 1
            return Detections.empty()
        h, w = frame.shape[:2]
        x1, y1, x2, y2 = self.crop_box(moving, w, h)
        if (x2 - x1) * (y2 - y1) >= self.full_frame_frac * w * h:
            x1, y1, x2, y2 = 0, 0, w, h
        det = self.detector.detect(frame[y1:y2, x1:x2])
        if not len(det):
            return det
        shifted = det.xyxy + np.array([x1, y1, x1, y1], np.float32)
        det = Detections(shifted, det.confidence, det.class_id, det.tracker_id)
        tl = np.maximum(det.xyxy[:, None, :2], moving.xyxy[None, :, :2])
        br = np.minimum(det.xyxy[:, None, 2:], moving.xyxy[None, :, 2:])
        touches = np.any(np.all(br > tl, axis=2), axis=1)
        return det[touches]
