"""Drawing the pipeline's results onto frames: ``rsu run --annotate out.mp4`` and docs."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from rsu.errors import InputError
from rsu.pipeline import FrameResult

log = logging.getLogger(__name__)

_WARN_BGR = {"critical": (0, 0, 255), "warning": (0, 165, 255), "info": (0, 255, 255)}
#: Keypoint colours by plane: wheels, lights, roof.
_PLANE_BGR = ((255, 128, 0), (0, 220, 255), (255, 0, 220))


def draw_result(result: FrameResult) -> np.ndarray:
    """A copy of the frame with boxes, ids, classes, speeds, keypoints and warnings."""
    img = result.frame.image.copy()
    warned: dict[int, str] = {}
    if result.warnings is not None:
        order = {"info": 0, "warning": 1, "critical": 2}
        for w in result.warnings.warnings:
            for oid in w.objects:
                if order[w.severity] >= order.get(warned.get(oid, "info"), 0):
                    warned[oid] = w.severity
    scale = max(0.35, img.shape[0] / 1400)
    for i, obj in enumerate(result.objects.objects):
        box = np.asarray(result.detections.xyxy[i]).round().astype(int)
        colour = _WARN_BGR.get(warned.get(obj.id, ""), (80, 255, 80))
        cv2.rectangle(img, tuple(box[:2]), tuple(box[2:]), colour, 2 if obj.id in warned else 1)
        label = f"{obj.id} {obj.cls}"
        if obj.speed_mps is not None:
            label += f" {obj.speed_mps * 3.6:.0f} km/h"
        cv2.putText(img, label, (int(box[0]), max(10, int(box[1]) - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)
    kp = result.keypoints
    if kp is not None and len(kp):
        for n in range(len(kp)):
            for k in range(12):
                if kp.score[n, k] < 0.5:
                    continue
                x, y = kp.xy[n, k]
                cv2.circle(img, (round(float(x)), round(float(y))), 2, _PLANE_BGR[k // 4], -1)
    cam_state = "calibrated" if result.objects.calib_version else "calibrating"
    cv2.putText(img, f"frame {result.frame.index}  {cam_state}", (8, img.shape[0] - 8),
                cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return img


class Annotator:
    """Writes annotated frames to a video file (MP4 via OpenCV's mp4v codec)."""

    def __init__(self, path: str | Path, size: tuple[int, int], fps: float = 25.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"),
                                       float(fps), size)
        if not self._writer.isOpened():
            raise InputError(f"--annotate: cannot write video {self.path}")

    def write(self, result: FrameResult) -> None:
        self._writer.write(draw_result(result))

    def close(self) -> None:
        self._writer.release()
