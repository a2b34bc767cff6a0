"""The ground: a top-down texture of a layout and its image through a camera.

The layout (asphalt, verge, lane markings, stop lines, crosswalks, kerbs) is painted once
into a world-aligned raster. Each frame the camera's ray through every pixel meets the
ground plane (:meth:`calibration.camera.Camera.intersect_plane`, so k1 is honoured); rays
are cast on a coarse grid and interpolated, then the raster is sampled with ``cv2.remap``.
A 4× reduced copy is blended in with distance to avoid aliasing far away, the far field
fades into haze and the sky sits above the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calibration.camera import Camera
from rsu.sim.layouts import Layout

FloatArray = NDArray[np.float64]

_FAR_M = 2000.0


def ground_grid(cam: Camera, w: int, h: int, step: int = 8) -> tuple[FloatArray, FloatArray]:
    """Ground coordinates (H, W, 2) m seen at every pixel, and the ray length (H, W) m.

    Rays are cast every ``step`` px and interpolated; rays above the horizon are continued
    horizontally to 2 km (so the result stays smooth across the horizon).
    """
    xy, dd = _grid_nodes(cam, w, h, step)
    full = (xy.shape[1] * step, xy.shape[0] * step)
    xy = cv2.resize(xy, full, interpolation=cv2.INTER_LINEAR)
    dd = cv2.resize(dd, full, interpolation=cv2.INTER_LINEAR)
    return xy[:h, :w].astype(np.float64), dd[:h, :w]


def _grid_nodes(cam: Camera, w: int, h: int, step: int) -> tuple[NDArray[np.float32],
                                                                 NDArray[np.float32]]:
    """Ground points (nv, nu, 2) and ray lengths (nv, nu) at the grid nodes of
    :func:`ground_grid`."""
    # cv2.resize (INTER_LINEAR) by an integer factor puts source node j at destination
    # pixel j*step + (step-1)/2, so the nodes are sampled at exactly those pixels.
    nu, nv = -(-w // step), -(-h // step)
    gu = np.arange(nu) * step + (step - 1) / 2
    gv = np.arange(nv) * step + (step - 1) / 2
    uu, vv = np.meshgrid(gu, gv)
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    pts = cam.intersect_plane(uv, 0.0)
    c = cam.center
    dist = np.linalg.norm(pts - c, axis=1)
    bad = ~np.isfinite(dist) | (dist > _FAR_M)
    if np.any(bad):
        rays = cam.rays(uv[bad])
        horiz = rays[:, :2] / np.maximum(np.linalg.norm(rays[:, :2], axis=1, keepdims=True), 1e-9)
        pts[bad, :2] = c[:2] + _FAR_M * horiz
        dist[bad] = _FAR_M
    return pts[:, :2].reshape(nv, nu, 2).astype(np.float32), dist.reshape(nv, nu).astype(
        np.float32)


@dataclass
class GroundTexture:
    """A world-aligned raster of the ground.

    Attributes:
        image: (Hr, Wr, 3) uint8 BGR; row 0 is ``ymax``, column 0 is ``xmin``.
        coarse: the same reduced 4×.
        xmin, ymax: m, corner of the raster; res: m per raster pixel.
        verge_bgr: colour beyond the raster.
        sky_bgr: colour of the sky.
    """

    image: NDArray[np.uint8]
    coarse: NDArray[np.uint8]
    xmin: float
    ymax: float
    res: float
    verge_bgr: tuple[int, int, int]
    sky_bgr: tuple[int, int, int]

    def render(self, cam: Camera, size: tuple[int, int]) -> tuple[NDArray[np.uint8],
                                                                  NDArray[np.float32]]:
        """(H, W, 3) uint8 ground-and-sky image seen by ``cam`` and (H, W) ray length, m."""
        w, h = size
        step = 16 if w > 640 else 8
        xy, dn = _grid_nodes(cam, w, h, step)
        # Raster coordinates are affine in ground coordinates: interpolate them directly.
        maps = np.dstack([(xy[..., 0] - self.xmin) / self.res, (self.ymax - xy[..., 1]) / self.res,
                          dn]).astype(np.float32)
        full = (xy.shape[1] * step, xy.shape[0] * step)
        maps = cv2.resize(maps, full, interpolation=cv2.INTER_LINEAR)[:h, :w]
        mx, my, dist = (np.ascontiguousarray(maps[..., i]) for i in range(3))
        near = cv2.remap(self.image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=self.verge_bgr)
        far = cv2.remap(self.coarse, mx * 0.25, my * 0.25, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=self.verge_bgr)
        wf = np.clip((dist - 35.0) * (1 / 45.0), 0, 1).astype(np.float32)
        img = cv2.blendLinear(near, far, 1.0 - wf, wf)
        haze = np.clip((dist - 180.0) * (1 / 600.0), 0, 0.85).astype(np.float32)
        haze[dist >= _FAR_M - 1] = 1.0
        img = cv2.blendLinear(img, self._sky(w, h), 1.0 - haze, haze)
        return img, dist


    def _sky(self, w: int, h: int) -> NDArray[np.uint8]:
        """(H, W, 3) sky gradient, cached per size."""
        cache = self.__dict__.setdefault("_sky_cache", {})
        if (w, h) not in cache:
            rows = (0.85 + 0.3 * np.arange(h, dtype=np.float32) / h)[:, None, None]
            sky = np.clip(np.asarray(self.sky_bgr, np.float32)[None, None, :] * rows, 0, 255)
            cache[(w, h)] = np.ascontiguousarray(np.broadcast_to(sky.astype(np.uint8), (h, w, 3)))
        return cache[(w, h)]


def _dashes(points: FloatArray, on: float = 3.0, off: float = 6.0) -> list[FloatArray]:
    seg = np.diff(points, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    out = []
    start = 0.0
    while start < s[-1]:
        end = min(start + on, s[-1])
        ss = np.linspace(start, end, 4)
        out.append(np.column_stack([np.interp(ss, s, points[:, 0]),
                                    np.interp(ss, s, points[:, 1])]))
        start += on + off
    return out


def paint_layout(layout: Layout, rng: np.random.Generator, max_px: int = 4096) -> GroundTexture:
    """Paint ``layout`` into a :class:`GroundTexture` (random but seeded tones and grain)."""
    xmin, ymin, xmax, ymax = layout.bounds
    res = max(0.04, max(xmax - xmin, ymax - ymin) / max_px)
    wr, hr = int(np.ceil((xmax - xmin) / res)), int(np.ceil((ymax - ymin) / res))

    def px(p: FloatArray) -> NDArray[np.int32]:
        q = np.column_stack([(p[:, 0] - xmin) / res, (ymax - p[:, 1]) / res])
        return np.round(q * 16).astype(np.int32)

    # Tones and grain are made at half resolution (cheap) and upsampled; lines are drawn at
    # full resolution so they stay crisp.
    wh, hh = max(2, wr // 2), max(2, hr // 2)
    verge = np.array([70, 125, 95], np.float32) + rng.normal(0, 6, 3).astype(np.float32)
    low = cv2.resize(rng.standard_normal((max(2, hr // 64), max(2, wr // 64))).astype(np.float32),
                     (wh, hh), interpolation=cv2.INTER_CUBIC)
    grain = rng.standard_normal((hh, wh), dtype=np.float32)
    half_img = verge[None, None, :] + (14 * low + 10 * grain)[..., None]
    road = np.zeros((hh, wh), np.uint8)
    for poly in layout.surfaces:
        q = px(poly) // 2
        cv2.fillPoly(road, [q], 255, cv2.LINE_AA, 4)
    tone = float(rng.uniform(95, 125))
    asphalt = tone + 7 * low + 9 * grain
    a = (road.astype(np.float32) / 255)[..., None]
    half_img = half_img * (1 - a) + (asphalt[..., None] * np.array([1.0, 1.0, 1.02],
                                                                  np.float32)) * a
    img = cv2.resize(np.clip(half_img, 0, 255).astype(np.uint8), (wr, hr),
                     interpolation=cv2.INTER_LINEAR)
    for kerb in layout.kerbs:
        th = max(1, round(0.35 / res))
        cv2.polylines(img, [px(kerb)], False, (185, 188, 190), th, cv2.LINE_AA, 4)
    colors = {"white": (228, 230, 230), "yellow": (60, 185, 225)}
    for m in layout.markings:
        th = max(1, round(m.width / res))
        pieces = _dashes(m.points) if m.dashed else [m.points]
        cv2.polylines(img, [px(p) for p in pieces], False, colors.get(m.color, (228, 230, 230)),
                      th, cv2.LINE_AA, 4)
    for cw in layout.crosswalks:
        d = cw.b - cw.a
        length = float(np.linalg.norm(d))
        u = d / length
        n = np.array([-u[1], u[0]])
        k = 0.25
        while k < length - 0.25:
            p0 = cw.a + u * k
            quad = np.array([p0 - n * cw.width / 2, p0 + n * cw.width / 2,
                             p0 + u * 0.5 + n * cw.width / 2, p0 + u * 0.5 - n * cw.width / 2])
            cv2.fillConvexPoly(img, px(quad), (226, 228, 228), cv2.LINE_AA, 4)
            k += 1.0
    # Wear: slightly darker tyre tracks are left out; a light blur removes stair steps.
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    coarse = cv2.resize(img, (max(1, wr // 4), max(1, hr // 4)), interpolation=cv2.INTER_AREA)
    sky = (int(rng.uniform(215, 240)), int(rng.uniform(195, 215)), int(rng.uniform(170, 190)))
    return GroundTexture(img, coarse, xmin, ymax, res,
                         tuple(int(v) for v in verge), sky)  # type: ignore[arg-type]
