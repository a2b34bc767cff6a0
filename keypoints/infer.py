"""Run-time keypoints: onnxruntime + numpy + OpenCV only (no torch at run time).

:class:`KeypointPredictor` loads the exported model (``keypoints/models/keypoints.onnx`` by
default), cuts one square crop per vehicle box out of the frame with the training crop
convention (:mod:`keypoints.crop`), runs all crops of a frame as one batch and maps the
keypoints back to full-image pixels.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from keypoints.crop import crop_image, invert_affine
from keypoints.errors import LabelError, ModelError
from keypoints.result import Keypoints
from keypoints.schema import KEYPOINT_NAMES, NUM_KEYPOINTS, VEHICLE_CLASSES, VIS_VISIBLE

log = logging.getLogger(__name__)

#: The shipped model, for any camera.
DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "keypoints.onnx"
#: The shipped model fine-tuned on simulated scenes framed on the boxes of the simulator's
#: CenterNet detector (``keypoints/models/MODEL_CARD.md``, step 5): the companion of that
#: detector, which is trained on the simulator only, and like it not for real footage.
SIM_MODEL = Path(__file__).resolve().parent / "models" / "keypoints_sim.onnx"
FORMAT_VERSION = "rsu-keypoints/1"
OUTPUT_NAMES: tuple[str, ...] = ("xy", "xy_hourglass", "conf", "vis_prob", "class_prob")

__all__ = ["DEFAULT_MODEL", "SIM_MODEL", "KeypointPredictor", "Keypoints"]


class KeypointPredictor:
    """The exported hourglass + graph network behind onnxruntime.

    Args:
        model_path: ONNX file written by ``keypoints.export`` (default: the shipped one).
        threads: intra-op threads (the edge boxes have 2-4 cores).
        max_batch: crops per onnxruntime call; larger frames are split.

    Raises:
        ModelError: the file is missing, not an ONNX model, or not a keypoint model of
            this format (the message names the file and what is wrong).
    """

    def __init__(self, model_path: str | Path | None = None, threads: int = 2, max_batch: int = 64):
        path = Path(model_path) if model_path is not None else DEFAULT_MODEL
        if not path.is_file():
            raise ModelError(f"keypoint model {path} not found")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        # Idle workers spinning for work would steal the cores the detector and the rest
        # of the pipeline need next (the detector ran 38 % slower after keypoints on 2
        # cores with spinning on).
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self._session = ort.InferenceSession(
                str(path), opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own pybind exception types
            raise ModelError(f"keypoint model {path} cannot be loaded: {exc}") from exc
        meta = self._session.get_modelmeta().custom_metadata_map
        if meta.get("format") != FORMAT_VERSION:
            raise ModelError(
                f"{path} is not a keypoint model of format {FORMAT_VERSION} "
                f"(format={meta.get('format')!r})"
            )
        outputs = [o.name for o in self._session.get_outputs()]
        if outputs != list(OUTPUT_NAMES):
            raise ModelError(f"{path}: outputs {outputs}, expected {list(OUTPUT_NAMES)}")
        try:
            self.input_size = int(meta["input_size"])
            self.margin = float(meta["margin"])
            classes = tuple(json.loads(meta["classes"]))
            names = tuple(json.loads(meta["keypoints"]))
        except (KeyError, ValueError) as exc:
            raise ModelError(f"{path}: bad metadata ({exc})") from exc
        if classes != VEHICLE_CLASSES or names != KEYPOINT_NAMES:
            raise ModelError(f"{path}: class or keypoint names differ from the contract")
        self.path = path
        self.max_batch = max_batch
        self.metadata = dict(meta)

    def run_crops(self, crops: np.ndarray) -> dict[str, np.ndarray]:
        """Raw outputs for (N, S, S, 3) uint8 BGR crops (S = ``input_size``), crop pixels.

        Returns xy, xy_hourglass (N, 12, 2); conf (N, 12); vis_prob (N, 12, 3);
        class_prob (N, 6).
        """
        c = np.asarray(crops)
        s = self.input_size
        if c.ndim != 4 or c.shape[1:] != (s, s, 3):
            raise LabelError(f"crops must have shape (N, {s}, {s}, 3), got {c.shape}")
        if len(c) == 0:
            return {
                "xy": np.zeros((0, NUM_KEYPOINTS, 2), np.float32),
                "xy_hourglass": np.zeros((0, NUM_KEYPOINTS, 2), np.float32),
                "conf": np.zeros((0, NUM_KEYPOINTS), np.float32),
                "vis_prob": np.zeros((0, NUM_KEYPOINTS, 3), np.float32),
                "class_prob": np.zeros((0, len(VEHICLE_CLASSES)), np.float32),
            }
        parts = []
        for i in range(0, len(c), self.max_batch):
            x = np.ascontiguousarray(c[i : i + self.max_batch].transpose(0, 3, 1, 2), np.float32)
            parts.append(self._session.run(list(OUTPUT_NAMES), {"image": x}))
        return {n: np.concatenate([p[k] for p in parts]) for k, n in enumerate(OUTPUT_NAMES)}

    def predict(self, image: np.ndarray, boxes: npt.ArrayLike) -> Keypoints:
        """Keypoints of every vehicle box in one frame, as one batch.

        Args:
            image: (H, W, 3) uint8 BGR frame.
            boxes: (N, 4) x1, y1, x2, y2 px in the frame.

        Returns:
            :class:`Keypoints` with full-image pixel coordinates.
        """
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise LabelError(f"image must be (H, W, 3) uint8 BGR, got {img.shape} {img.dtype}")
        b = np.asarray(boxes, np.float32).reshape(-1, 4)
        if len(b) == 0:
            return Keypoints.empty()
        crops, inverse = [], []
        for box in b:
            crop, a = crop_image(img, box, self.input_size, self.margin)
            crops.append(crop)
            inverse.append(invert_affine(a))
        raw = self.run_crops(np.stack(crops))
        inv = np.stack(inverse)  # (N, 2, 3)
        xy = np.einsum("nij,nkj->nki", inv[:, :, :2], raw["xy"].astype(np.float64))
        xy += inv[:, None, :, 2]
        vis_prob = raw["vis_prob"]
        cls = raw["class_prob"].argmax(axis=1)
        return Keypoints(
            xy=xy,
            score=np.clip(vis_prob[..., VIS_VISIBLE], 0.0, 1.0),
            visible=vis_prob.argmax(axis=-1) == VIS_VISIBLE,
            class_id=cls,
            class_score=np.clip(raw["class_prob"][np.arange(len(cls)), cls], 0.0, 1.0),
            box=b,
        )
