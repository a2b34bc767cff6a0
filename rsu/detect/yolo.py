"""Ultralytics YOLOv8 / YOLO11 ONNX exports through onnxruntime.

Export contract (``yolo export format=onnx``): input (1, 3, S, S) RGB / 255 NCHW of the
frame *letterboxed* to S×S (aspect kept, scaled by ``r = min(S/W, S/H)``, padded evenly
with grey 114); output (1, 4 + nc, N): for each of N anchors ``cx, cy, w, h`` in input
pixels followed by nc class scores (already sigmoid, no objectness). Decoding takes the
best class per anchor, thresholds, runs NMS and undoes the letterbox
(``x_frame = (x_input − pad_x) / r``). COCO-trained models map to the project classes
through :data:`COCO_TO_PROJECT`; a custom model passes its own ``class_map``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rsu.detect.base import (
    COCO_TO_PROJECT,
    check_detector_options,
    check_frame,
    nms,
    onnx_session,
)
from rsu.detections import CLASS_IDS, Detections
from rsu.errors import ConfigError, ModelError

log = logging.getLogger(__name__)

PAD_VALUE = 114


@dataclass(frozen=True)
class Letterbox:
    """How a frame was fitted into the network input.

    ``input = frame * scale + (pad_x, pad_y)`` in pixels; ``input_size`` is (W, H).
    """

    scale: float
    pad_x: int
    pad_y: int
    input_size: tuple[int, int]
    image_size: tuple[int, int]

    def to_image(self, xyxy: np.ndarray) -> np.ndarray:
        """Boxes (N, 4) in input pixels → frame pixels, clipped to the frame."""
        out = (
            np.asarray(xyxy, np.float64) - [self.pad_x, self.pad_y, self.pad_x, self.pad_y]
        ) / self.scale
        w, h = self.image_size
        out[:, [0, 2]] = out[:, [0, 2]].clip(0, w)
        out[:, [1, 3]] = out[:, [1, 3]].clip(0, h)
        return out


def letterbox_geometry(image_size: tuple[int, int], input_size: tuple[int, int]) -> Letterbox:
    """Scale and padding ultralytics uses to fit (W, H) ``image_size`` into ``input_size``."""
    w, h = image_size
    iw, ih = input_size
    r = min(iw / w, ih / h)
    nw, nh = round(w * r), round(h * r)
    dw, dh = (iw - nw) / 2, (ih - nh) / 2
    # ultralytics: top = round(dh - 0.1), left = round(dw - 0.1)
    return Letterbox(r, round(dw - 0.1), round(dh - 0.1), (iw, ih), (w, h))


def letterbox(frame: np.ndarray, input_size: tuple[int, int]) -> tuple[np.ndarray, Letterbox]:
    """Resize ``frame`` keeping its aspect and pad it to ``input_size`` (W, H) with 114."""
    h, w = frame.shape[:2]
    lb = letterbox_geometry((w, h), input_size)
    iw, ih = input_size
    nw, nh = round(w * lb.scale), round(h * lb.scale)
    resized = (
        frame if (nw, nh) == (w, h) else cv2.resize(frame, (nw, nh), interpolation=cv2.INTER_LINEAR)
    )
    out = np.full((ih, iw, 3), PAD_VALUE, np.uint8)
    out[lb.pad_y : lb.pad_y + nh, lb.pad_x : lb.pad_x + nw] = resized
    return out, lb


def decode_yolo(
    output: np.ndarray,
    lb: Letterbox,
    *,
    score_threshold: float = 0.35,
    nms_threshold: float = 0.5,
    class_map: Mapping[int, str] = COCO_TO_PROJECT,
    agnostic_nms: bool = True,
) -> Detections:
    """Decode an ultralytics (1, 4 + nc, N) output into frame-pixel detections.

    Args:
        output: raw output, (1, 4 + nc, N) (or (4 + nc, N)).
        lb: the letterbox the input was made with.
        score_threshold: minimum best-class score.
        nms_threshold: IoU above which the weaker box is suppressed.
        class_map: model class index → project class; other classes are dropped.
        agnostic_nms: suppress across classes.
    """
    out = np.asarray(output, np.float32)
    if out.ndim == 3:
        if out.shape[0] != 1:
            raise ModelError(f"YOLO output batch must be 1, got shape {out.shape}")
        out = out[0]
    if out.ndim != 2 or out.shape[0] < 5:
        raise ModelError(f"YOLO output must be (1, 4+nc, N), got {np.shape(output)}")
    nc = out.shape[0] - 4
    scores = out[4:]  # (nc, N)
    cls = np.argmax(scores, axis=0)
    best = scores[cls, np.arange(scores.shape[1])]
    wanted = np.zeros(nc, bool)
    for k in class_map:
        if 0 <= k < nc:
            wanted[k] = True
    sel = np.flatnonzero((best >= score_threshold) & wanted[cls])
    if not len(sel):
        return Detections.empty()
    cx, cy, bw, bh = out[0, sel], out[1, sel], out[2, sel], out[3, sel]
    xyxy_in = np.column_stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2])
    sc = best[sel]
    keep = nms(xyxy_in, sc, None if agnostic_nms else cls[sel], nms_threshold)
    xyxy = lb.to_image(xyxy_in[keep])
    ids = np.array([CLASS_IDS[class_map[int(c)]] for c in cls[sel][keep]], np.int64)
    return Detections(xyxy.astype(np.float32), sc[keep].clip(0, 1), ids)


class YoloDetector:
    """An ultralytics YOLOv8/YOLO11 ONNX export on onnxruntime (CPU).

    Args:
        model_path: the ``.onnx`` file (required unless ``session`` is given).
        input_size: (W, H) for models exported with dynamic axes; fixed models use theirs.
        score_threshold, nms_threshold, class_map, agnostic_nms: see :func:`decode_yolo`.
        threads: onnxruntime intra-op threads (None: its default).
        session: an already-built session-like object (``get_inputs()``, ``run()``), for
            tests and for sharing one session.
    """

    name = "yolo"

    def __init__(
        self,
        model_path: str | os.PathLike[str] | None = None,
        *,
        input_size: tuple[int, int] = (640, 640),
        score_threshold: float = 0.35,
        nms_threshold: float = 0.5,
        class_map: Mapping[int, str] | None = None,
        agnostic_nms: bool = True,
        threads: int | None = None,
        session: Any = None,
    ) -> None:
        cmap = check_detector_options(score_threshold, nms_threshold, class_map)
        if session is None:
            if model_path is None:
                raise ConfigError("the yolo detector needs a model: --detector yolo:PATH")
            path = Path(model_path).expanduser()
            if not path.is_file():
                raise ModelError(f"YOLO model not found at {path}")
            session = onnx_session(path, threads)
        self.session = session
        inp = session.get_inputs()[0]
        self._input = inp.name
        shape = list(inp.shape)
        if len(shape) != 4 or shape[1] != 3:
            raise ModelError(f"YOLO model input must be (1, 3, H, W), got {shape}")
        w = shape[3] if isinstance(shape[3], int) else int(input_size[0])
        h = shape[2] if isinstance(shape[2], int) else int(input_size[1])
        self.input_size = (w, h)
        self.score_threshold = float(score_threshold)
        self.nms_threshold = float(nms_threshold)
        self.class_map = cmap
        self.agnostic_nms = bool(agnostic_nms)

    def preprocess(self, frame: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """(H, W, 3) BGR uint8 → (1, 3, S, S) float32 RGB / 255 letterboxed, and its box."""
        check_frame(frame)
        img, lb = letterbox(frame, self.input_size)
        blob = img[:, :, ::-1].astype(np.float32).transpose(2, 0, 1)[None] * (1.0 / 255.0)
        return np.ascontiguousarray(blob), lb

    def detect(self, frame: np.ndarray) -> Detections:
        """Detections in ``frame`` pixels."""
        blob, lb = self.preprocess(frame)
        out = self.session.run(None, {self._input: blob})[0]
        return decode_yolo(
            out,
            lb,
            score_threshold=self.score_threshold,
            nms_threshold=self.nms_threshold,
            class_map=self.class_map,
            agnostic_nms=self.agnostic_nms,
        )


def create(model: str | None, **options: Any) -> YoloDetector:
    """Registry factory: ``yolo:PATH`` (or a ``model_path`` option)."""
    path = model if model is not None else options.pop("model_path", None)
    return YoloDetector(path, **options)
