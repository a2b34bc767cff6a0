"""The shipped road-user detector: a small CenterNet trained on simulator frames.

``--detector centernet[:PATH]`` (default model ``keypoints/models/detector.onnx``, trained
by :mod:`rsu.detect.centernet_train`, see ``keypoints/models/DETECTOR_CARD.md``). It finds
``vehicle`` (the keypoint network then names the kind) and ``pedestrian``, including
vehicles standing still — which the weight-free ``motion`` detector cannot see.

Input: the frame resized (no letterbox) to 576×320, BGR / 255, NCHW. Outputs: ``peaks``
(1, C, 80, 144), the sigmoid centre heat map kept only at its 3×3 local maxima, and ``reg``
(1, 4, 80, 144): log width, log height (stride-4 cells) and the sub-cell centre offset.
Decoding: cells with a peak above the score threshold become boxes
``centre = (cell + offset) · 4``, ``size = exp(log size) · 4`` in input pixels, scaled to the
frame; a light class-agnostic NMS removes the rare double peak.

It was trained on the simulator only: on real footage use ``fastestdet`` or ``yolo``.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rsu.detect.base import check_frame, nms, onnx_session, suppress_contained
from rsu.detect.simframes import DET_CLASSES, FRAME_SIZE, STRIDE, FrameSet
from rsu.detections import CLASS_IDS, Detections, box_iou
from rsu.errors import ConfigError, ModelError

log = logging.getLogger(__name__)

DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "keypoints" / "models" / "detector.onnx"
#: ONNX metadata key: the factor by which a model's vertical box outputs exceed the input
#: image's. The shipped model was trained on targets scaled by the frame's x factor in both
#: axes (576/1280 = 0.45 where the image shrinks by 320/720 = 0.444 in y), so its rows and
#: heights come out 1.0125 times too large: 4-5 px low in the lower half of a 720-p frame,
#: about a metre too near at 50 m. Models exported since the fix carry 1.0; a model
#: without the key is read as 1.0.
BOX_Y_SCALE_KEY = "rsu.box_y_scale"
_CLASS_IDS = np.array([CLASS_IDS[c] for c in DET_CLASSES], np.int64)


def decode_centernet(peaks: np.ndarray, reg: np.ndarray, image_size: tuple[int, int], *,
                     score_threshold: float = 0.3, nms_threshold: float = 0.6,
                     max_detections: int = 200,
                     contained_threshold: float | None = 0.7,
                     y_scale: float = 1.0) -> Detections:
    """Boxes from the two network outputs (see the module docstring).

    Args:
        peaks: (1, C, h, w) heat map at its local maxima (0 elsewhere).
        reg: (1, 4, h, w) log w, log h (cells), offset x, y (cells).
        image_size: (W, H) of the frame, px.
        contained_threshold: drop a box lying this much inside a larger one (a peak on a
            truck's cab besides the one on the truck: :func:`suppress_contained`); None:
            keep them.
        y_scale: how much the model's vertical outputs (centre row and height) exceed the
            input image's: the model's ``rsu.box_y_scale`` (:data:`BOX_Y_SCALE_KEY`).
    """
    p = np.asarray(peaks, np.float32)
    r = np.asarray(reg, np.float32)
    if p.ndim != 4 or r.ndim != 4 or p.shape[0] != 1 or r.shape[1] != 4 \
            or p.shape[2:] != r.shape[2:] or p.shape[1] != len(DET_CLASSES):
        raise ModelError(f"CenterNet outputs must be (1, {len(DET_CLASSES)}, h, w) and "
                         f"(1, 4, h, w); got {p.shape} and {r.shape}")
    _, _, h, w = p.shape
    flat = p.reshape(-1)
    sel = np.flatnonzero(flat >= score_threshold)
    if sel.size > max_detections:
        sel = sel[np.argpartition(-flat[sel], max_detections)[:max_detections]]
    if not sel.size:
        return Detections.empty()
    c, cell = np.divmod(sel, h * w)
    iy, ix = np.divmod(cell, w)
    lw, lh, ox, oy = (r[0, k, iy, ix] for k in range(4))
    cx, cy = (ix + ox) * STRIDE, (iy + oy) * STRIDE
    bw, bh = np.exp(np.clip(lw, -3, 6)) * STRIDE, np.exp(np.clip(lh, -3, 6)) * STRIDE
    in_w, in_h = w * STRIDE, h * STRIDE
    sx, sy = image_size[0] / in_w, image_size[1] / in_h / y_scale
    xyxy = np.column_stack([(cx - bw / 2) * sx, (cy - bh / 2) * sy,
                            (cx + bw / 2) * sx, (cy + bh / 2) * sy])
    xyxy[:, [0, 2]] = xyxy[:, [0, 2]].clip(0, image_size[0])
    xyxy[:, [1, 3]] = xyxy[:, [1, 3]].clip(0, image_size[1])
    sc = flat[sel]
    ok = (xyxy[:, 2] > xyxy[:, 0]) & (xyxy[:, 3] > xyxy[:, 1])
    xyxy, sc, c = xyxy[ok], sc[ok], c[ok]
    keep = nms(xyxy, sc, None, nms_threshold)
    if contained_threshold is not None:
        keep = keep[suppress_contained(xyxy[keep], sc[keep], contained_threshold)]
    return Detections(xyxy[keep].astype(np.float32), sc[keep].clip(0, 1), _CLASS_IDS[c[keep]])


class CenterNetDetector:
    """The shipped CenterNet on onnxruntime (CPU).

    Args:
        model_path: the ONNX file (default :data:`DEFAULT_MODEL`).
        score_threshold: minimum peak height.
        nms_threshold: class-agnostic IoU suppression of double peaks.
        contained_threshold: drop a box lying this much (area fraction) inside a larger,
            comparably sure one: the part of a vehicle besides the whole (None: keep).
            At 0.7 the simulator test set's vehicle precision rises from 0.672 to 0.703
            (recall 0.767 → 0.763, AP50 0.687 → 0.686) and the pedestrian precision
            from 0.295 to 0.406 (AP50 0.572 → 0.592), at the default score threshold.
        threads: onnxruntime intra-op threads (None: its default).
    """

    name = "centernet"
    #: Default score threshold: low, because ByteTrack's second stage wants the uncertain
    #: boxes too; the tracker's own thresholds (``track_thresholds``) decide what starts or
    #: confirms a track. Values from the validation precision/recall table (model card).
    DEFAULT_SCORE = 0.15

    def __init__(self, model_path: str | os.PathLike[str] | None = None, *,
                 score_threshold: float = DEFAULT_SCORE, nms_threshold: float = 0.6,
                 contained_threshold: float | None = 0.7,
                 threads: int | None = None) -> None:
        if not 0.0 < score_threshold < 1.0:
            raise ConfigError(f"score_threshold must be in (0, 1), got {score_threshold}")
        if not 0.0 < nms_threshold <= 1.0:
            raise ConfigError(f"nms_threshold must be in (0, 1], got {nms_threshold}")
        if contained_threshold is not None and not 0.0 < contained_threshold <= 1.0:
            raise ConfigError(
                f"contained_threshold must be in (0, 1] or None, got {contained_threshold}")
        path = Path(model_path) if model_path is not None else DEFAULT_MODEL
        if not path.is_file():
            raise ModelError(f"CenterNet detector model {path} not found")
        self.model_path = path
        self.session = onnx_session(path, threads)
        inputs = self.session.get_inputs()
        names = [o.name for o in self.session.get_outputs()]
        if len(inputs) != 1 or list(inputs[0].shape) != [1, 3, FRAME_SIZE[1], FRAME_SIZE[0]] \
                or names != ["peaks", "reg"]:
            raise ModelError(f"{path}: not a CenterNet detector export (input "
                             f"{[i.shape for i in inputs]}, outputs {names})")
        self._input = inputs[0].name
        meta = self.session.get_modelmeta().custom_metadata_map or {}
        try:
            self.y_scale = float(meta.get(BOX_Y_SCALE_KEY, "1.0"))
        except ValueError:
            self.y_scale = math.nan
        if not 0.9 <= self.y_scale <= 1.1:
            raise ModelError(f"{path}: metadata {BOX_Y_SCALE_KEY}="
                             f"{meta.get(BOX_Y_SCALE_KEY)!r} is not a factor in [0.9, 1.1]")
        self.score_threshold = float(score_threshold)
        self.nms_threshold = float(nms_threshold)
        self.contained_threshold = contained_threshold
        #: ByteTrack thresholds for this detector's score scale (see rsu.pipeline).
        self.track_thresholds = {
            "high_threshold": max(0.3, self.score_threshold),
            "low_threshold": self.score_threshold,
            # A track starts on a peak of 0.45: with the boxes' vertical scale corrected,
            # fixed true camera, 30 s of the intersection: identity switches 23 -> 17,
            # position 0.82 -> 0.78 m, conflicts 7 -> 8 of 14 (precision 0.39 -> 0.50);
            # the demo found as many conflicts as with 0.35. (Before the correction
            # it cost the demo conflicts.)
            "new_track_threshold": max(0.45, self.score_threshold),
            # Peaks of sure vehicles score 0.3-0.7: IoU × score would fall under the
            # tracker's match IoU and restart tracks (identity switches).
            "fuse_score": False,
        }

    def preprocess(self, frame: np.ndarray) -> np.ndarray:
        """(H, W, 3) BGR uint8 → (1, 3, 320, 576) float32 BGR / 255 (plain resize)."""
        check_frame(frame)
        interp = cv2.INTER_AREA if frame.shape[1] > FRAME_SIZE[0] else cv2.INTER_LINEAR
        img = cv2.resize(frame, FRAME_SIZE, interpolation=interp)
        return (img.astype(np.float32) * (1.0 / 255.0)).transpose(2, 0, 1)[None]

    def detect(self, frame: np.ndarray) -> Detections:
        """Vehicles and pedestrians in ``frame`` (frame pixels)."""
        peaks, reg = self.session.run(None, {self._input: self.preprocess(frame)})
        return decode_centernet(peaks, reg, (frame.shape[1], frame.shape[0]),
                                score_threshold=self.score_threshold,
                                nms_threshold=self.nms_threshold,
                                contained_threshold=self.contained_threshold,
                                y_scale=self.y_scale)


def create(model: str | None, **options: Any) -> CenterNetDetector:
    """Registry factory: ``centernet[:PATH]``; a ``model_path`` option also works."""
    path = model if model is not None else options.pop("model_path", None)
    if "conf_threshold" in options:
        options["score_threshold"] = options.pop("conf_threshold")
    return CenterNetDetector(path, **options)


def score_frames(detector: Any, frames: FrameSet, iou: float = 0.5) -> dict[str, Any]:
    """Recall, precision and AP at ``iou`` per class over a frame set (stored-frame pixels).

    Ignored users neither count as misses nor, when a detection lands on them, as false
    positives.
    """
    per_class: dict[str, dict[str, Any]] = {}
    for ci, cname in enumerate(DET_CLASSES):
        scores, tp, n_pos = [], [], 0
        for i in range(len(frames)):
            tg = frames.targets[i]
            d = detector.detect(frames.image(i))
            mine = d.class_id == CLASS_IDS[cname]
            boxes, conf = np.asarray(d.xyxy)[mine], np.asarray(d.confidence)[mine]
            tmask = tg.cls == ci
            gt, ig = tg.boxes[tmask], tg.ignore[tmask]
            n_pos += int((~ig).sum())
            used = np.zeros(len(gt), bool)
            ious = box_iou(boxes, gt) if len(gt) and len(boxes) else np.zeros((len(boxes), 0))
            for k in np.argsort(-conf):
                j = int(np.argmax(ious[k])) if ious.shape[1] else -1
                if j >= 0 and ious[k, j] >= iou and not used[j]:
                    used[j] = True
                    if ig[j]:
                        continue
                    scores.append(conf[k])
                    tp.append(1)
                elif j >= 0 and ious[k, j] >= iou and ig[j]:
                    continue
                else:
                    scores.append(conf[k])
                    tp.append(0)
        order = np.argsort(-np.asarray(scores)) if scores else np.zeros(0, int)
        tps = np.asarray(tp, float)[order]
        ctp, cfp = np.cumsum(tps), np.cumsum(1 - tps)
        rec = ctp / max(n_pos, 1)
        prec = ctp / np.maximum(ctp + cfp, 1e-9)
        # AP: area under the precision envelope (all-points interpolation).
        ap = 0.0
        if len(rec):
            env = np.maximum.accumulate(prec[::-1])[::-1]
            ap = float(np.sum(np.diff(np.concatenate([[0.0], rec])) * env))
        per_class[cname] = {
            "targets": n_pos,
            "recall": float(rec[-1]) if len(rec) else 0.0,
            "precision": float(prec[-1]) if len(prec) else None,
            "ap50": ap,
        }
    return per_class
