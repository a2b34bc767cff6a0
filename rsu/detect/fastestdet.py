"""FastestDet (COCO-80, ~1 MB ONNX) through onnxruntime, decoded as in DESIGN.md.

Model: input (1, 3, 352, 352) BGR / 255, NCHW, the frame resized without letterbox;
output (1, 85, 22, 22): per grid cell objectness, tx, ty, tw, th and 80 class scores.
Decoding: ``score = obj^0.6 · cls^0.4``; ``cx = (gx + tanh(tx)) / 22``,
``cy = (gy + tanh(ty)) / 22``, ``w = sigmoid(tw)``, ``h = sigmoid(th)`` as fractions of the
image; then non-maximum suppression. COCO classes are mapped to the project classes
(:data:`COCO_TO_PROJECT`); the others are dropped.

The model file is never downloaded: it comes from the ``fastestdet:PATH`` spec, the
``model_path`` config value, or the ``RSU_FASTESTDET_MODEL`` environment variable.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path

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
from rsu.errors import ModelError

log = logging.getLogger(__name__)

#: Environment variable naming the default FastestDet model file.
ENV_VAR = "RSU_FASTESTDET_MODEL"
INPUT_SIZE = 352


def resolve_model_path(path: str | os.PathLike[str] | None = None) -> Path:
    """The model file: ``path`` if given, else ``$RSU_FASTESTDET_MODEL``.

    Raises :class:`ModelError` naming what was tried when no file is found.
    """
    if path is None:
        env = os.environ.get(ENV_VAR)
        if not env:
            raise ModelError(
                "no FastestDet model given: use --detector fastestdet:PATH, the detector "
                f"model_path config value, or set {ENV_VAR}"
            )
        path, source = env, f"${ENV_VAR}"
    else:
        source = "the given path"
    p = Path(path).expanduser()
    if not p.is_file():
        raise ModelError(f"FastestDet model not found at {p} (from {source})")
    return p


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def decode_fastestdet(
    output: np.ndarray,
    image_size: tuple[int, int],
    *,
    score_threshold: float = 0.5,
    nms_threshold: float = 0.45,
    class_map: Mapping[int, str] = COCO_TO_PROJECT,
    agnostic_nms: bool = True,
) -> Detections:
    """Decode a FastestDet output into project detections.

    Args:
        output: (1, 85, G, G) or (85, G, G) raw network output.
        image_size: (W, H) of the original frame, px.
        score_threshold: minimum ``obj^0.6 · cls^0.4``.
        nms_threshold: IoU above which the weaker box is suppressed.
        class_map: COCO index → project class name; other classes are dropped.
        agnostic_nms: suppress across classes (one box per vehicle even when the net
            hesitates between car and truck).

    Returns:
        :class:`Detections` in frame pixels, clipped to the frame, best first.
    """
    out = np.asarray(output, np.float32)
    if out.ndim == 4:
        if out.shape[0] != 1:
            raise ModelError(f"FastestDet output batch must be 1, got shape {out.shape}")
        out = out[0]
    if out.ndim != 3 or out.shape[0] < 6 or out.shape[1] != out.shape[2]:
        raise ModelError(f"FastestDet output must be (1, 5+nc, G, G), got {output.shape}")
    nc = out.shape[0] - 5
    g = out.shape[1]
    w_img, h_img = image_size
    flat = out.reshape(out.shape[0], -1).T  # (G*G, 85), row = gy * G + gx
    obj = flat[:, 0]
    cls_scores = flat[:, 5:]
    cls = np.argmax(cls_scores, axis=1)
    score = obj.clip(0, None) ** 0.6 * cls_scores[np.arange(len(cls)), cls].clip(0, None) ** 0.4
    wanted = np.zeros(nc, bool)
    for k in class_map:
        if 0 <= k < nc:
            wanted[k] = True
    sel = np.flatnonzero((score >= score_threshold) & wanted[cls])
    if not len(sel):
        return Detections.empty()
    gy, gx = np.divmod(sel, g)
    cx = (gx + np.tanh(flat[sel, 1])) / g
    cy = (gy + np.tanh(flat[sel, 2])) / g
    bw = _sigmoid(flat[sel, 3])
    bh = _sigmoid(flat[sel, 4])
    xyxy = np.column_stack(
        [(cx - bw / 2) * w_img, (cy - bh / 2) * h_img, (cx + bw / 2) * w_img, (cy + bh / 2) * h_img]
    )
    xyxy[:, [0, 2]] = xyxy[:, [0, 2]].clip(0, w_img)
    xyxy[:, [1, 3]] = xyxy[:, [1, 3]].clip(0, h_img)
    sc = score[sel]
    keep = nms(xyxy, sc, None if agnostic_nms else cls[sel], nms_threshold)
    ids = np.array([CLASS_IDS[class_map[int(c)]] for c in cls[sel][keep]], np.int64)
    return Detections(xyxy[keep].astype(np.float32), sc[keep].clip(0, 1), ids)


class FastestDetDetector:
    """FastestDet on onnxruntime (CPU).

    Args:
        model_path: the ONNX file; None → ``$RSU_FASTESTDET_MODEL``.
        score_threshold, nms_threshold, class_map, agnostic_nms: see
            :func:`decode_fastestdet`.
        threads: onnxruntime intra-op threads (None: its default).
    """

    name = "fastestdet"

    def __init__(
        self,
        model_path: str | os.PathLike[str] | None = None,
        *,
        score_threshold: float = 0.5,
        nms_threshold: float = 0.45,
        class_map: Mapping[int, str] | None = None,
        agnostic_nms: bool = True,
        threads: int | None = None,
    ) -> None:
        cmap = check_detector_options(score_threshold, nms_threshold, class_map)
        self.model_path = resolve_model_path(model_path)
        self.session = onnx_session(self.model_path, threads)
        inp = self.session.get_inputs()[0]
        self._input = inp.name
        shape = inp.shape
        if len(shape) != 4 or shape[1] != 3:
            raise ModelError(f"{self.model_path}: expected input (1, 3, H, W), got {shape}")
        self.input_hw = (
            shape[2] if isinstance(shape[2], int) else INPUT_SIZE,
            shape[3] if isinstance(shape[3], int) else INPUT_SIZE,
        )
        self.score_threshold = float(score_threshold)
        self.nms_threshold = float(nms_threshold)
        self.class_map = cmap
        self.agnostic_nms = bool(agnostic_nms)

    def preprocess(self, frame: np.ndarray) -> np.ndarray:
        """(H, W, 3) BGR uint8 → (1, 3, 352, 352) float32 BGR / 255 (plain resize)."""
        check_frame(frame)
        h, w = self.input_hw
        img = cv2.resize(frame, (w, h), interpolation=cv2.INTER_LINEAR)
        return (img.astype(np.float32) * (1.0 / 255.0)).transpose(2, 0, 1)[None]

    def detect(self, frame: np.ndarray) -> Detections:
        """Vehicles, bicycles and pedestrians in ``frame`` (frame pixels)."""
        blob = self.preprocess(frame)
        (out,) = self.session.run(None, {self._input: blob})
        return decode_fastestdet(
            out,
            (frame.shape[1], frame.shape[0]),
            score_threshold=self.score_threshold,
            nms_threshold=self.nms_threshold,
            class_map=self.class_map,
            agnostic_nms=self.agnostic_nms,
        )


def create(model: str | None, **options: object) -> FastestDetDetector:
    """Registry factory: ``fastestdet[:PATH]``; a ``model_path`` option also works."""
    path = model if model is not None else options.pop("model_path", None)
    return FastestDetDetector(path, **options)  # type: ignore[arg-type]
