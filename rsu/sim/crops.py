"""Training crops for the keypoint model, with domain randomisation.

Each sample is one vehicle rendered through a random roadside camera (height 4-15 m, tilt
8-40°, focal length, lens k1, roll), at a random place on the ground and a random yaw,
over a procedural road (asphalt tone and grain, lane markings along a road axis, kerb and
verge, sky and clutter above the horizon), with random paint, sun or night, a cast shadow,
sometimes neighbouring vehicles that occlude it, and sensor effects (blur, noise, JPEG) at
the vehicle's *native* resolution: a vehicle 20-200 px tall in the imagined camera is
rendered at that size and then resampled to the crop size, so small vehicles look as soft
as they do in real 320×240 footage.

Geometry is exact: the crop is rendered by a camera whose principal point and focal length
are those of the full camera shifted and scaled to the crop window, so keypoints are
projected by :class:`calibration.camera.Camera` exactly like the mesh.

Samples are deterministic given ``(seed, index)``: sample ``i`` uses its own generator
``default_rng((seed, i))``, so any slice of a run can be regenerated on its own.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from calibration.camera import Camera
from calibration.templates import SHAPES, VEHICLE_CLASSES, VehicleShape
from rsu.errors import InputError
from rsu.sim import render as rd
from rsu.sim.ground import ground_grid
from rsu.sim.meshes import Mesh, vehicle_mesh
from rsu.sim.visibility import OUTSIDE, keypoint_visibility

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Class frequencies on roads with some heavy traffic, so that rare classes get samples.
CLASS_WEIGHTS: dict[str, float] = {
    "car": 0.34, "suv": 0.2, "van": 0.12, "pickup": 0.12, "bus": 0.09, "truck": 0.13,
}
#: Common car paints (BGR) and how often they occur; the rest are random hues.
_PAINTS = (
    ((235, 235, 235), 0.25), ((30, 30, 32), 0.18), ((175, 175, 172), 0.16),
    ((110, 110, 110), 0.12), ((140, 70, 30), 0.08), ((40, 40, 170), 0.08),
)


@dataclass(frozen=True)
class CropSample:
    """One training crop.

    Attributes:
        image: (size, size, 3) uint8 BGR, the vehicle with some context margin.
        keypoints: (12, 2) float32, pixels in the crop (contract order).
        visibility: (12,) int8: 2 visible, 1 in the crop but occluded (self or by another
            vehicle), 0 outside the crop / truncated.
        box: (4,) float32 x1, y1, x2, y2 tight vehicle box in crop pixels (clipped).
        cls: one of car, suv, van, pickup, bus, truck.
    """

    image: NDArray[np.uint8]
    keypoints: NDArray[np.float32]
    visibility: NDArray[np.int8]
    box: NDArray[np.float32]
    cls: str


def random_scale(rng: np.random.Generator, spread: float = 0.04) -> FloatArray:
    """(3,) per-axis (width, length, height) size factors ``N(1, spread)``, clipped to ±2.5σ."""
    return np.clip(rng.normal(1.0, spread, 3), 1 - 2.5 * spread, 1 + 2.5 * spread)


@dataclass(frozen=True)
class _Body:
    """A vehicle of class ``cls``: the class mesh under the axis scaling ``scale``."""

    cls: str
    scale: FloatArray

    @property
    def shape(self) -> VehicleShape:
        return SHAPES[self.cls]

    @property
    def length(self) -> float:
        return self.shape.length * float(self.scale[1])

    @property
    def width(self) -> float:
        return self.shape.width * float(self.scale[0])

    @property
    def centre_y(self) -> float:
        """y of the footprint centre in the vehicle frame."""
        return (self.shape.y_front + self.shape.y_rear) / 2 * float(self.scale[1])

    def mesh(self) -> Mesh:
        return vehicle_mesh(self.shape).scaled(self.scale)


def random_paint(rng: np.random.Generator) -> tuple[float, float, float]:
    """A body colour (BGR) from the common paints or a random hue."""
    r = rng.uniform()
    acc = 0.0
    for col, p in _PAINTS:
        acc += p
        if r < acc:
            jitter = rng.normal(0, 8, 3)
            return tuple(float(c) for c in np.clip(np.asarray(col) + jitter, 0, 255))
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(60, 255), rng.integers(60, 230)]]])
    bgr = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0]
    return tuple(float(c) for c in bgr)


def _rect_corners(xy: FloatArray, heading: float, length: float, width: float) -> FloatArray:
    c, s = np.cos(heading), np.sin(heading)
    f, r = np.array([c, s]) * length / 2, np.array([s, -c]) * width / 2
    return np.array([xy + f + r, xy + f - r, xy - f - r, xy - f + r])


def rects_overlap(a: FloatArray, b: FloatArray) -> bool:
    """Separating-axis test for two convex quads given as (4, 2) corner arrays."""
    for poly in (a, b):
        for k in range(4):
            e = poly[(k + 1) % 4] - poly[k]
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _footprint(body: _Body, origin_xy: FloatArray, heading: float) -> FloatArray:
    """(4, 2) ground corners of a vehicle whose frame origin is at ``origin_xy``."""
    centre = origin_xy + np.array([np.cos(heading), np.sin(heading)]) * body.centre_y
    return _rect_corners(centre, heading, body.length, body.width)


def _vehicle_instance(body: _Body, origin_xy: FloatArray, heading: float,
                      paint: tuple[float, float, float], uid: int) -> rd.Instance:
    return rd.Instance(
        mesh=body.mesh(),
        R=rd.pose_matrix(heading),
        t=np.array([origin_xy[0], origin_xy[1], 0.0]),
        palette=rd.palette_with_body(paint),
        uid=uid,
    )


# --- procedural background ----------------------------------------------------------------


def _smooth_noise(rng: np.random.Generator, w: int, h: int, cells: int) -> NDArray[np.float32]:
    small = rng.standard_normal((cells, cells)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def random_background(rng: np.random.Generator, cam: Camera, w: int, h: int,
                      road_origin: FloatArray, road_heading: float, lighting: rd.Lighting,
                      ) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """A procedural road scene seen by ``cam``: (H, W, 3) uint8 image and (H, W) ray length.

    The road runs through ``road_origin`` along ``road_heading``; lane lines every 3-3.8 m,
    dashed or solid, white or yellow; asphalt grain and patches; a kerb and a verge beyond
    the road edges; sky and a random skyline where the ground is far away.
    """
    xy, dist = ground_grid(cam, w, h, step=8)
    t = np.array([np.cos(road_heading), np.sin(road_heading)], dtype=np.float32)
    n = np.array([-t[1], t[0]], dtype=np.float32)
    rel = (xy - road_origin).astype(np.float32)
    lon = rel @ t
    lat = rel @ n
    lane_w = rng.uniform(3.0, 3.8)
    n_left, n_right = int(rng.integers(1, 4)), int(rng.integers(1, 4))
    lat += np.float32(rng.uniform(-0.5, 0.5) * lane_w)
    edge_l, edge_r = n_left * lane_w, -n_right * lane_w
    # Asphalt: base tone, low-frequency mottling and fine grain (one grey level, tinted).
    tone = rng.uniform(70, 150)
    grey = tone + 12 * _smooth_noise(rng, w, h, int(rng.integers(3, 9)))
    grey += rng.standard_normal((h, w), dtype=np.float32) * np.float32(rng.uniform(3, 10))
    tint = (1.0 + rng.normal(0, 0.04, 3)).astype(np.float32)
    img = grey[..., None] * tint
    # Verge beyond the kerbs: grass, dirt or pavement.
    off = (lat > edge_l + 0.3) | (lat < edge_r - 0.3)
    if np.any(off):
        kind = int(rng.integers(0, 3))
        col = (np.array([60, 120, 80]), np.array([90, 120, 140]), np.array([150, 150, 155]))[kind]
        col = (col + rng.normal(0, 10, 3)).astype(np.float32)
        tex = 25 * _smooth_noise(rng, w, h, 12)
        img[off] = col + tex[off][:, None]
    kerb = ((lat > edge_l) & (lat <= edge_l + 0.3)) | ((lat < edge_r) & (lat >= edge_r - 0.3))
    img[kerb] = rng.uniform(150, 200)
    # Lane markings.
    mark_w = rng.uniform(0.1, 0.2)
    dash_len, period = rng.uniform(2.0, 4.0), rng.uniform(8.0, 13.0)
    dashed = np.mod(lon + rng.uniform(0, period), period) < dash_len
    marks = np.zeros((h, w), dtype=bool)
    for k in range(-n_right, n_left + 1):
        on = np.abs(lat - k * lane_w) < mark_w / 2
        edge = k in (-n_right, n_left)
        if not edge and not (k == 0 and rng.uniform() < 0.4):
            on &= dashed
        marks |= on
    yellow = rng.uniform() < 0.25
    mark_col = np.array([60, 190, 220]) if yellow else np.array([225, 225, 225])
    img[marks] = mark_col * rng.uniform(0.75, 1.0)
    # Far ground and sky: fade into a haze, then a skyline and sky above the horizon.
    sky = np.array([rng.uniform(180, 250), rng.uniform(160, 225), rng.uniform(120, 200)])
    haze = np.clip((dist - 150.0) / 400.0, 0, 1)[..., None]
    if np.any(haze > 0):
        img = img * (1 - haze) + (sky * 0.85).astype(np.float32) * haze
    far = dist >= 1999.0
    if np.any(far):
        v_idx = np.arange(h)[:, None].repeat(w, axis=1)
        img[far] = (sky[None, :] * (0.9 + 0.1 * (v_idx[far, None] / max(h, 1))))
        # Skyline: trees/buildings as random dark rectangles touching the horizon line.
        rows = np.where(far.any(axis=1))[0]
        if len(rows):
            horizon = rows.max()
            for _ in range(int(rng.integers(0, 6))):
                x0 = rng.uniform(-0.2, 1.0) * w
                bw, bh = rng.uniform(0.05, 0.5) * w, rng.uniform(0.02, 0.25) * h
                col = rng.uniform(40, 140, 3)
                cv2.rectangle(img, (int(x0), int(horizon - bh)), (int(x0 + bw), int(horizon + 1)),
                              col.tolist(), -1)
    img *= np.float32((lighting.ambient + lighting.diffuse * max(lighting.sun[2], 0.0)) / 0.95)
    out = np.clip(img, 0, 255).astype(np.uint8)
    # Clutter on the ground: patches, stains, tree shadows (image-space blobs).
    for _ in range(int(rng.integers(0, 5))):
        c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        axes = (int(rng.uniform(0.03, 0.3) * w), int(rng.uniform(0.02, 0.2) * h))
        col = rng.uniform(20, 200, 3) if rng.uniform() < 0.5 else (out[c[1] % h, c[0] % w] * 0.6)
        m = np.zeros((h, w), np.uint8)
        cv2.ellipse(m, c, axes, rng.uniform(0, 180), 0, 360, 255, -1)
        sel = m > 0
        a = rng.uniform(0.2, 0.6)
        out[sel] = (out[sel] * (1 - a) + np.asarray(col) * a).astype(np.uint8)
    return out, dist.astype(np.float32)


# --- the sampler ----------------------------------------------------------------------------


@dataclass(frozen=True)
class _View:
    cam: Camera  # full camera, scaled so the target vehicle has the wanted size
    side: float  # crop side in full-camera pixels
    x0: float
    y0: float


def _sample_camera(rng: np.random.Generator) -> Camera:
    w0, h0 = (320, 240) if rng.uniform() < 0.5 else (1280, 720)
    hfov = np.radians(rng.uniform(25, 80))
    f = (w0 / 2) / np.tan(hfov / 2)
    kappa = rng.uniform(-0.12, 0.06) if rng.uniform() < 0.6 else 0.0
    k1 = kappa / (0.5 * np.hypot(w0, h0)) ** 2
    return Camera.from_pose(
        f=f, height=rng.uniform(4.0, 15.0), tilt=np.radians(rng.uniform(8.0, 40.0)),
        roll=np.radians(rng.normal(0, 2.0)), yaw=0.0,
        cx=w0 / 2 + rng.normal(0, 0.01 * w0), cy=h0 / 2 + rng.normal(0, 0.01 * h0), k1=k1,
        image_size=(w0, h0),
    )


def _scaled_camera(cam: Camera, a: float, x0: float = 0.0, y0: float = 0.0) -> Camera:
    """Same rays, pixel grid scaled by ``a`` and shifted so full-pixel (x0, y0) is (0, 0)."""
    return cam.replace(f=cam.f * a, cx=(cam.cx - x0) * a, cy=(cam.cy - y0) * a, k1=cam.k1 / a**2,
                       image_size=None)


def _box_of(cam: Camera, inst: rd.Instance) -> FloatArray | None:
    uv = cam.project(inst.world_vertices())
    if not np.all(np.isfinite(uv)):
        return None
    return np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])


@dataclass(frozen=True)
class CropDebug:
    """What the renderer knew about a crop, for tests: maps at the render resolution.

    Attributes:
        material: (R, R) material code drawn at each pixel (-1 background).
        owner: (R, R) uid drawn at each pixel (-1 background; the target vehicle is 0).
        keypoints: (12, 2) keypoints in render pixels.
        scale: render pixels per output pixel.
    """

    material: NDArray[np.int64]
    owner: NDArray[np.int64]
    keypoints: FloatArray
    scale: float


def make_crop(rng: np.random.Generator, size: int = 96) -> CropSample:
    """One randomised crop drawn with ``rng`` (see the module docstring)."""
    return make_crop_debug(rng, size)[0]


def make_crop_debug(rng: np.random.Generator, size: int = 96) -> tuple[CropSample, CropDebug]:
    """:func:`make_crop` plus the render-resolution material and owner maps."""
    for _ in range(50):
        out = _try_crop(rng, size)
        if out is not None:
            return out
    raise RuntimeError("could not place a vehicle in 50 tries")  # pragma: no cover


def _try_crop(rng: np.random.Generator, size: int) -> tuple[CropSample, CropDebug] | None:
    classes = list(CLASS_WEIGHTS)
    p = np.array([CLASS_WEIGHTS[c] for c in classes])
    cls = str(rng.choice(classes, p=p / p.sum()))
    body = _Body(cls, random_scale(rng))
    cam0 = _sample_camera(rng)
    w0, h0 = cam0.image_size or (320, 240)
    # Where the vehicle stands: a random pixel in the lower part of the image.
    uv0 = np.array([[rng.uniform(0.1, 0.9) * w0, rng.uniform(0.35, 0.95) * h0]])
    g = cam0.intersect_plane(uv0)[0]
    if not np.all(np.isfinite(g)) or np.linalg.norm(g - cam0.center) > 200:
        return None
    heading = rng.uniform(-np.pi, np.pi)
    if rng.uniform() < 0.75:
        flip = np.pi if rng.uniform() < 0.5 else 0.0
        road_heading = heading + rng.normal(0, np.radians(4)) + flip
    else:
        road_heading = rng.uniform(-np.pi, np.pi)
    # Place the footprint centre on the chosen ground point.
    fwd = np.array([np.cos(heading), np.sin(heading)])
    origin = g[:2] - fwd * body.centre_y
    target = _vehicle_instance(body, origin, heading, random_paint(rng), uid=0)
    box = _box_of(cam0, target)
    if box is None:
        return None
    # Scale the camera so the vehicle is 20-200 px tall (log-uniform).
    want_h = float(np.exp(rng.uniform(np.log(20), np.log(200))))
    a = want_h / max(box[3] - box[1], 1e-6)
    cam = _scaled_camera(cam0, a)
    box = box * a
    bw, bh = box[2] - box[0], box[3] - box[1]
    side = max(bw, bh) * rng.uniform(1.1, 1.45)
    cxb, cyb = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    if rng.uniform() < 0.15:  # truncation: push part of the vehicle out of the crop
        ax = rng.integers(0, 2)
        d = rng.choice([-1, 1]) * rng.uniform(0.25, 0.5) * side
        cxb, cyb = (cxb + d, cyb) if ax == 0 else (cxb, cyb + d)
    else:
        cxb += rng.normal(0, 0.04) * side
        cyb += rng.normal(0, 0.04) * side
    x0, y0 = cxb - side / 2, cyb - side / 2
    # Render resolution: native size (supersampled x2 when small), capped at 2x output.
    native = max(round(side), 8)
    render_px = min(2 * native if native < size else native, int(1.5 * size))
    rcam = _scaled_camera(cam, render_px / side, x0, y0)
    # Neighbours: vehicles ahead/behind/beside on the same road axis.
    instances = [target]
    foot = [_footprint(body, origin, heading)]
    if rng.uniform() < 0.4:
        t = np.array([np.cos(road_heading), np.sin(road_heading)])
        nrm = np.array([-t[1], t[0]])
        for k in range(int(rng.integers(1, 3))):
            ncls = str(rng.choice(classes, p=p / p.sum()))
            nbody = _Body(ncls, random_scale(rng))
            along = rng.choice([-1, 1]) * rng.uniform(0.3, 1.1) * (body.length + nbody.length)
            across = rng.choice([-1.0, 0.0, 1.0]) * rng.uniform(2.6, 3.8)
            ng = g[:2] + t * along + nrm * across
            nh = road_heading + rng.normal(0, 0.05) + (np.pi if rng.uniform() < 0.3 else 0)
            nfwd = np.array([np.cos(nh), np.sin(nh)])
            norigin = ng - nfwd * nbody.centre_y
            nfoot = _footprint(nbody, norigin, nh)
            if any(rects_overlap(nfoot, f) for f in foot):
                continue
            foot.append(nfoot)
            instances.append(_vehicle_instance(nbody, norigin, nh, random_paint(rng), k + 1))
    # Lighting.
    is_night = rng.uniform() < 0.12
    if is_night:
        lighting = rd.Lighting(sun=np.array([0.0, 0.0, 1.0]), ambient=rng.uniform(0.12, 0.3),
                               diffuse=0.0, night=True, sky_bgr=(60.0, 40.0, 30.0))
    else:
        lighting = rd.Lighting.from_angles(
            rng.uniform(15, 75), rng.uniform(0, 360), ambient=rng.uniform(0.3, 0.6),
            diffuse=rng.uniform(0.35, 0.8), shadow_strength=rng.uniform(0.3, 0.6),
        )
    # The background is drawn at half resolution (it is texture; this halves the cost).
    bg_px = render_px // 2 if render_px >= 64 else render_px
    img, _ = random_background(rng, _scaled_camera(rcam, bg_px / render_px), bg_px, bg_px,
                               g[:2], road_heading, lighting)
    if bg_px != render_px:
        img = cv2.resize(img, (render_px, render_px), interpolation=cv2.INTER_LINEAR)
    mask = rd.shadow_mask(rcam, instances, lighting, (render_px, render_px))
    img = rd.apply_shadow(img, mask, lighting.shadow_strength)
    ids = np.full((render_px, render_px), -1, dtype=np.int32)
    depth = rd.rasterize(rcam, instances, img, lighting, face_ids=ids, antialias=True)
    uv, vis = keypoint_visibility(rcam, target, depth, (render_px, render_px))
    if is_night:
        img = _night_lights(img, rcam, instances, depth, render_px)
    # Sensor at native resolution: blur, noise, JPEG; then resample to the output size.
    work_px = native if native < size else render_px
    if work_px != render_px:
        img = cv2.resize(img, (work_px, work_px), interpolation=cv2.INTER_AREA)
    img = _sensor(img, rng)
    interp = cv2.INTER_LINEAR if work_px < size else cv2.INTER_AREA
    out = cv2.resize(img, (size, size), interpolation=interp)
    k = size / render_px
    kp = (uv * k).astype(np.float32)
    inside = np.all(np.isfinite(kp), axis=1) & np.all((kp >= 0) & (kp < size), axis=1)
    vis = np.where(inside, vis, OUTSIDE).astype(np.int8)
    kp = np.nan_to_num(kp, nan=-1.0)
    tbox = _box_of(rcam, target)
    if tbox is None:
        return None
    tbox = np.clip(tbox * k, 0, size).astype(np.float32)
    if tbox[2] - tbox[0] < 2 or tbox[3] - tbox[1] < 2:
        return None
    assert depth is not None
    dbg = CropDebug(depth.material_map(), depth.owner_map(), uv, render_px / size)
    return CropSample(out, kp, vis, tbox, cls), dbg


def _night_lights(img: NDArray[np.uint8], cam: Camera, instances: list[rd.Instance],
                  depth: rd.DepthBuffer | None, px: int) -> NDArray[np.uint8]:
    """Glare around the visible lights of every vehicle at night."""
    pts, cols, rads = [], [], []
    for inst in instances:
        uv, vis = keypoint_visibility(cam, inst, depth, (px, px))
        scale = np.linalg.norm(uv[4] - uv[5]) if np.all(np.isfinite(uv[4:6])) else 4.0
        for j in range(4, 8):
            if vis[j] == 2:
                pts.append(uv[j])
                cols.append((160, 180, 200) if j < 6 else (10, 10, 120))
                rads.append(max(1.0, 0.12 * scale))
    return rd.glow(img, np.asarray(pts).reshape(-1, 2), np.asarray(cols).reshape(-1, 3),
                   np.asarray(rads))


def _sensor(img: NDArray[np.uint8], rng: np.random.Generator) -> NDArray[np.uint8]:
    if rng.uniform() < 0.6:
        sigma = rng.uniform(0.3, 1.1)
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    if rng.uniform() < 0.15:
        img = rd.motion_blur(img, rng.uniform(2, 5), rng.uniform(0, np.pi))
    # Global colour/contrast/gamma jitter, like auto-exposure and white balance.
    gain = rng.uniform(0.75, 1.25) * rng.normal(1.0, 0.04, 3)
    gamma = rng.uniform(0.8, 1.25)
    ramp = (np.arange(256) / 255.0) ** gamma
    lut = np.clip(ramp[:, None] * gain[None, :] * 255, 0, 255).astype(np.uint8)
    img = cv2.LUT(img, lut.reshape(256, 1, 3))
    img = rd.add_sensor_noise(img, rng.uniform(0.5, 7.0), rng)
    if rng.uniform() < 0.7:
        img = rd.jpeg(img, int(rng.integers(30, 95)))
    return img


def iter_crops(n: int, seed: int = 0, size: int = 96, start: int = 0) -> Iterator[CropSample]:
    """``n`` random crops, deterministic given ``seed`` (sample i from ``rng((seed, i))``).

    Args:
        n: number of samples (≥ 0).
        seed: base seed.
        size: output side, px (≥ 16).
        start: index of the first sample (shards of one run: ``start=k*m, n=m``).
    """
    if n < 0:
        raise InputError(f"n: must be >= 0, got {n}")
    if size < 16:
        raise InputError(f"size: must be >= 16 px, got {size}")
    if start < 0:
        raise InputError(f"start: must be >= 0, got {start}")
    for i in range(start, start + n):
        yield make_crop(np.random.default_rng((int(seed), i)), size)


def _encode_chunk(args: tuple[int, int, int, int]) -> list[tuple[bytes, dict[str, object]]]:
    """Worker: render samples [start, start+n) and JPEG-encode them."""
    start, n, seed, size = args
    out = []
    for k, sample in enumerate(iter_crops(n, seed, size, start)):
        ok, buf = cv2.imencode(".jpg", sample.image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:  # pragma: no cover - cv2 encodes any uint8 BGR image
            raise RuntimeError("JPEG encoding failed")
        out.append((buf.tobytes(), crop_record(sample, f"images/{start + k:06d}.jpg")))
    return out


def crop_record(sample: CropSample, file: str) -> dict[str, object]:
    """The labels.jsonl object for ``sample`` stored at ``file``."""
    return {
        "file": file,
        "class": sample.cls,
        "box": [round(float(v), 2) for v in sample.box],
        "keypoints": [
            [round(float(u), 2), round(float(v), 2), int(s)]
            for (u, v), s in zip(sample.keypoints, sample.visibility, strict=True)
        ],
    }


def write_crops(n: int, out: str | Path, seed: int = 0, size: int = 96,
                progress: Callable[[int], None] | None = None, workers: int = 1) -> Path:
    """Write ``out/images/%06d.jpg`` and ``out/labels.jsonl``; returns the labels path.

    The output does not depend on ``workers`` (each sample has its own generator).

    Args:
        progress: called with the number of samples finished (e.g. ``tqdm.update``).
        workers: processes rendering in parallel (1 = in this process).
    """
    if workers < 1:
        raise InputError(f"workers: must be >= 1, got {workers}")
    root = Path(out)
    (root / "images").mkdir(parents=True, exist_ok=True)
    labels = root / "labels.jsonl"
    chunk = 64
    jobs = [(s, min(chunk, n - s), seed, size) for s in range(0, n, chunk)]
    with labels.open("w") as fh:
        if workers == 1:
            results: Iterator[list[tuple[bytes, dict[str, object]]]] = map(_encode_chunk, jobs)
            _write_results(root, fh, results, progress)
        else:
            import multiprocessing as mp

            with mp.get_context("spawn").Pool(workers) as pool:
                _write_results(root, fh, pool.imap(_encode_chunk, jobs), progress)
    return labels


def _write_results(root: Path, fh: object, results: Iterator[list[tuple[bytes, dict]]],
                   progress: Callable[[int], None] | None) -> None:
    for batch in results:
        for data, rec in batch:
            (root / str(rec["file"])).write_bytes(data)
            fh.write(json.dumps(rec) + "\n")  # type: ignore[attr-defined]
        if progress is not None:
            progress(len(batch))


__all__ = ["VEHICLE_CLASSES", "CropSample", "crop_record", "iter_crops", "write_crops"]
