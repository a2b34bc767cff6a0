"""Drawing keypoints on frames (OpenCV) for overlays and docs; returns new images."""

from __future__ import annotations

import cv2
import numpy as np

from keypoints.result import Keypoints
from keypoints.schema import PLANES, SKELETON

#: BGR colour per plane (wheels, lights, roof), for the skeleton edges inside a plane.
PLANE_COLOURS = {"wheels": (255, 160, 0), "lights": (0, 200, 255), "roof": (255, 0, 200)}


def draw_keypoints(image: np.ndarray, kps: Keypoints, scale: int = 1) -> np.ndarray:
    """A copy of ``image`` (upscaled by integer ``scale``) with boxes, skeletons, points.

    Visible keypoints are filled green dots, occluded (graph-network) ones hollow red.
    """
    out = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    plane_of = {i: name for name, idx in PLANES.items() for i in idx}

    def pt(p: np.ndarray) -> tuple[int, int]:
        return (round(float(p[0] + 0.5) * scale - 0.5), round(float(p[1] + 0.5) * scale - 0.5))

    for n in range(len(kps)):
        xy = kps.xy[n]
        b = kps.box[n] * scale
        cv2.rectangle(out, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])), (200, 200, 200), 1)
        for a, c in SKELETON:
            same = plane_of[a] == plane_of[c]
            colour = PLANE_COLOURS[plane_of[a]] if same else (180, 180, 180)
            cv2.line(out, pt(xy[a]), pt(xy[c]), colour, 1, cv2.LINE_AA)
        for k in range(xy.shape[0]):
            if kps.visible[n, k]:
                cv2.circle(out, pt(xy[k]), max(2, scale), (0, 255, 0), -1, cv2.LINE_AA)
            else:
                cv2.circle(out, pt(xy[k]), max(2, scale), (0, 0, 255), 1, cv2.LINE_AA)
        label = f"{kps.class_name[n]} {kps.class_score[n]:.2f}"
        cv2.putText(
            out,
            label,
            (int(b[0]), max(10, int(b[1]) - 3)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35 * max(1, scale / 2),
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    return out
