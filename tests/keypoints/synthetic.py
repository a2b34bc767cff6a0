"""A tiny drawn-shapes stand-in for the simulator's vehicle crops (tests only).

Projects a class template orthographically under a random yaw/elevation, fills the body
hull, draws wheels, lights and roof corners where they face the viewer, and labels the
far-side wheels and lights as occluded. Enough structure for a network to learn from in
seconds; the shipped model is trained on the real simulator.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.templates import TEMPLATES, VEHICLE_CLASSES


@dataclass
class FakeCrop:
    image: np.ndarray
    keypoints: np.ndarray
    visibility: np.ndarray
    box: np.ndarray
    cls: str


def synthetic_crop(rng: np.random.Generator, size: int = 96) -> FakeCrop:
    cls = VEHICLE_CLASSES[int(rng.integers(len(VEHICLE_CLASSES)))]
    kp3 = TEMPLATES[cls].keypoints.copy()
    kp3[:, 1] -= kp3[:, 1].mean()
    yaw = rng.uniform(0, 2 * np.pi)
    elev = rng.uniform(0.25, 0.9)
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    ce, se = np.cos(elev), np.sin(elev)
    # camera looks along +y' tilted down by elev: image x = x', image y = -(z' ce - y' se)
    p = kp3 @ rz.T
    u = p[:, 0]
    v = -(p[:, 2] * ce - p[:, 1] * se)
    depth = p[:, 1] * ce + p[:, 2] * se
    uv = np.stack([u, v], 1)
    span = np.ptp(uv, axis=0).max()
    scale = size * rng.uniform(0.55, 0.75) / span
    uv = (uv - uv.mean(0)) * scale + size / 2 + rng.normal(0, 2, 2)
    vis = np.full(12, 2, np.int8)
    low = np.arange(8)
    vis[low[depth[low] > np.median(depth[low])]] = 1
    img = np.full((size, size, 3), rng.integers(60, 200, 3), np.uint8)
    img = np.clip(img + rng.normal(0, 8, img.shape), 0, 255).astype(np.uint8)
    hull = cv2.convexHull(uv.astype(np.float32)).astype(np.int32)
    body = tuple(int(x) for x in rng.integers(30, 230, 3))
    cv2.fillConvexPoly(img, hull, body)
    roof = uv[[8, 9, 11, 10]].astype(np.int32)
    cv2.fillConvexPoly(img, roof, tuple(int(0.6 * b) for b in body))
    r = max(2, int(0.35 * scale))
    for i in range(12):
        if vis[i] != 2:
            continue
        x, y = (round(float(a)) for a in uv[i])
        if i < 4:
            cv2.circle(img, (x, y), r, (20, 20, 20), -1)
        elif i < 6:
            cv2.circle(img, (x, y), max(2, r // 2), (240, 240, 240), -1)
        elif i < 8:
            cv2.circle(img, (x, y), max(2, r // 2), (30, 30, 220), -1)
        else:
            cv2.circle(img, (x, y), 2, (200, 120, 0), -1)
    box = np.array([*uv.min(0), *uv.max(0)], np.float32)
    return FakeCrop(img, uv.astype(np.float32), vis, box, cls)


def synthetic_crops(n: int, seed: int = 0, size: int = 96) -> list[FakeCrop]:
    rng = np.random.default_rng(seed)
    return [synthetic_crop(rng, size) for _ in range(n)]
