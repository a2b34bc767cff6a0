"""CPU renderer: painter's algorithm over low-poly meshes, with a face-id depth buffer.

Road users are drawn far to near; within one road user its parts go in :class:`Layer`
order (interior, wheels far-to-near, hull, greenhouse) with back-face culling, which is exact
for the convex parts of :mod:`rsu.sim.meshes` seen from a camera above the belt line. Every
drawn face is also written, as an integer id, into a face-id buffer; together with the
face's plane that buffer gives the exact camera depth at any pixel
(:meth:`DepthBuffer.depth_at`), which the truth uses for occlusion between road users.

All projection goes through :class:`calibration.camera.Camera` (including its k1), so the
image, the truth and the camera the pipeline is judged against agree. Colours are BGR.
Nuisance factors (night, fog, rain, motion blur, JPEG, sensor noise) are separate pure
functions applied after rasterisation; lens distortion and camera sway are properties of
the camera used.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from calibration.camera import Camera
from rsu.sim.meshes import N_MATERIALS, Layer, Material, Mesh

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
_SHIFT = 4  # sub-pixel bits for cv2 polygon drawing
_SCALE = 1 << _SHIFT


@dataclass(frozen=True)
class Lighting:
    """Scene illumination.

    Attributes:
        sun: (3,) unit vector towards the sun, world frame (z up).
        ambient: ambient light factor (0..1).
        diffuse: directional light factor (0..1).
        night: headlights/taillights glow, no cast shadows.
        sky_bgr: colour reflected by glass.
        shadow_strength: fraction of light removed in cast shadows.
    """

    sun: FloatArray = field(default_factory=lambda: _unit((0.35, -0.45, 0.82)))
    ambient: float = 0.45
    diffuse: float = 0.6
    night: bool = False
    sky_bgr: tuple[float, float, float] = (215.0, 190.0, 160.0)
    shadow_strength: float = 0.45

    @staticmethod
    def from_angles(elevation_deg: float, azimuth_deg: float, **kw: object) -> Lighting:
        """Sun at ``elevation_deg`` above the horizon, ``azimuth_deg`` clockwise from +y."""
        el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
        sun = np.array([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
        return Lighting(sun=sun, **kw)  # type: ignore[arg-type]


def _unit(v: Sequence[float]) -> FloatArray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


#: Default albedos per material (BGR, 0..255); BODY is replaced by each vehicle's paint.
BASE_PALETTE = np.zeros((N_MATERIALS, 3))
BASE_PALETTE[Material.BODY] = (180, 180, 180)
BASE_PALETTE[Material.GLASS] = (60, 50, 40)
BASE_PALETTE[Material.TYRE] = (28, 28, 30)
BASE_PALETTE[Material.RIM] = (70, 72, 75)
BASE_PALETTE[Material.HEADLIGHT] = (235, 240, 245)
BASE_PALETTE[Material.TAILLIGHT] = (40, 30, 205)
BASE_PALETTE[Material.UNDER] = (22, 22, 24)
BASE_PALETTE[Material.TRIM] = (38, 38, 40)
BASE_PALETTE[Material.PLATE] = (225, 228, 230)
BASE_PALETTE[Material.SKIN] = (120, 150, 200)
BASE_PALETTE[Material.SHIRT] = (160, 90, 60)
BASE_PALETTE[Material.TROUSERS] = (70, 55, 50)
_EMISSIVE = np.zeros(N_MATERIALS, dtype=bool)
_EMISSIVE[[Material.HEADLIGHT, Material.TAILLIGHT]] = True


@dataclass(frozen=True)
class Instance:
    """One road user placed in the world.

    Attributes:
        mesh: its mesh (object frame).
        R: (3, 3) object→world rotation.
        t: (3,) object origin in the world, m.
        palette: (N_MATERIALS, 3) BGR albedo per material.
        uid: the road user's id (written into :attr:`DepthBuffer.owner`).
    """

    mesh: Mesh
    R: FloatArray
    t: FloatArray
    palette: FloatArray
    uid: int

    def world_vertices(self) -> FloatArray:
        """(V, 3) m, the mesh's vertices in the world frame."""
        return self.mesh.vertices @ self.R.T + self.t

    def world_keypoints(self) -> FloatArray:
        """(K, 3) m, keypoints in the world frame."""
        return self.mesh.keypoints @ self.R.T + self.t


def pose_matrix(heading: float) -> FloatArray:
    """Object→world rotation of a road user whose forward axis (object +y) points at
    ``heading`` (rad, counter-clockwise from world +x)."""
    a = heading - np.pi / 2
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def palette_with_body(body_bgr: Sequence[float]) -> FloatArray:
    """(N_MATERIALS, 3) palette: the base palette with the given body colour."""
    p = BASE_PALETTE.copy()
    p[Material.BODY] = body_bgr
    return p


@dataclass
class DepthBuffer:
    """Face ids per pixel plus the planes of the drawn faces: exact depth on demand.

    Attributes:
        face_id: (H, W) int32, index into ``planes``/``owner``; -1 where nothing was drawn.
        planes: (F, 4) camera-frame planes ``n·X = d`` as (nx, ny, nz, d).
        owner: (F,) int, the :attr:`Instance.uid` each face belongs to.
        camera: the camera the buffer was rendered with.
        material: (F,) :class:`Material` code of each face (UNDER for interior faces).
        face_depth: (F,) camera depth (m) of each face's first vertex, a cheap per-face depth
            for effects such as fog.
    """

    face_id: NDArray[np.int32]
    planes: FloatArray
    owner: NDArray[np.int64]
    camera: Camera
    material: NDArray[np.int64]
    face_depth: FloatArray

    def owner_map(self) -> NDArray[np.int64]:
        """(H, W) uid drawn at each pixel, -1 for background."""
        lut = np.append(self.owner, -1)
        return lut[self.face_id]

    def material_map(self) -> NDArray[np.int64]:
        """(H, W) material drawn at each pixel, -1 for background."""
        lut = np.append(self.material, -1)
        return lut[self.face_id]

    def lookup(self, uv: FloatArray) -> tuple[NDArray[np.int64], FloatArray]:
        """Owner uid (-1 for background) and camera depth Z (m, NaN for background) at
        pixels ``uv`` (N, 2); points outside the image give -1/NaN."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        h, w = self.face_id.shape
        owner = np.full(len(uv), -1, dtype=np.int64)
        depth = np.full(len(uv), np.nan)
        finite = np.all(np.isfinite(uv), axis=1)
        # Integer pixel coordinates are pixel centres (as in cv2 drawing).
        ui = np.floor(np.where(finite, uv[:, 0], -1) + 0.5).astype(np.int64)
        vi = np.floor(np.where(finite, uv[:, 1], -1) + 0.5).astype(np.int64)
        inside = finite & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        if not np.any(inside):
            return owner, depth
        fid = np.full(len(uv), -1, dtype=np.int64)
        fid[inside] = self.face_id[vi[inside], ui[inside]]
        hit = fid >= 0
        owner[hit] = self.owner[fid[hit]]
        depth[hit] = self.depth_on_planes(uv[hit], self.planes[fid[hit]])
        return owner, depth

    def depth_on_planes(self, uv: FloatArray, planes: FloatArray) -> FloatArray:
        """Camera depth Z (m) where the rays through pixels ``uv`` (N, 2) meet ``planes``."""
        cam = self.camera
        und = cam.undistort_pixels(uv)
        d = np.column_stack(
            [(und[:, 0] - cam.cx) / (cam.sx * cam.f), (und[:, 1] - cam.cy) / cam.f,
             np.ones(len(und))]
        )
        denom = np.sum(planes[:, :3] * d, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(np.abs(denom) > 1e-12, planes[:, 3] / denom, np.nan)


def shade_colors(inst: Instance, normals_w: FloatArray, view_w: FloatArray,
                 lighting: Lighting) -> FloatArray:
    """(F, 3) BGR colour of each face of ``inst``: Lambert for paint, a view-dependent sky
    reflection for glass, constant for lights (brighter at night).

    Args:
        normals_w: (F, 3) face normals in the world frame.
        view_w: (F, 3) unit vectors from each face towards the camera.
    """
    mat = inst.mesh.material
    albedo = inst.palette[mat]
    lam = np.clip(normals_w @ lighting.sun, 0.0, None)
    light = lighting.ambient + lighting.diffuse * lam
    col = albedo * light[:, None]
    glass = mat == Material.GLASS
    if np.any(glass):
        cosv = np.abs(np.sum(normals_w[glass] * view_w[glass], axis=1))
        refl = 0.15 + 0.55 * (1.0 - cosv) ** 2
        sky = np.asarray(lighting.sky_bgr) * (lighting.ambient + 0.3 * lighting.diffuse)
        col[glass] = albedo[glass] * light[glass, None] * (1 - refl[:, None]) + sky * refl[
            :, None
        ]
    emis = _EMISSIVE[mat]
    if np.any(emis):
        k = 1.0 if lighting.night else 0.55 + 0.4 * min(1.0, lighting.ambient + lighting.diffuse)
        col[emis] = albedo[emis] * k
    return np.clip(col, 0, 255)


@dataclass
class _DrawList:
    planes: list[tuple[float, ...]] = field(default_factory=list)
    owners: list[int] = field(default_factory=list)
    materials: list[int] = field(default_factory=list)
    depths: list[float] = field(default_factory=list)
    n: int = 0


def instance_depth(camera: Camera, inst: Instance) -> float:
    """Camera depth (m) of the instance origin, used to order instances far to near."""
    return float(camera.world_to_camera(inst.t[None, :])[0, 2])


def rasterize(
    camera: Camera,
    instances: Sequence[Instance],
    image: NDArray[np.uint8],
    lighting: Lighting,
    *,
    face_ids: NDArray[np.int32] | None = None,
    antialias: bool = False,
) -> DepthBuffer | None:
    """Draw ``instances`` into ``image`` (H, W, 3) uint8 **in place**, far to near.

    This is the renderer's inner loop; callers own ``image`` (public entry points copy).

    Args:
        camera: projection (k1 included) for all vertices.
        instances: road users to draw.
        image: canvas, modified.
        lighting: sun/ambient.
        face_ids: optional (H, W) int32 canvas filled with -1; receives face indices.
        antialias: anti-aliased polygon edges (slower; for small crops).

    Returns:
        The depth buffer when ``face_ids`` is given, else None.
    """
    centre = camera.center
    order = sorted(instances, key=lambda i: -instance_depth(camera, i))
    dl = _DrawList()
    line = cv2.LINE_AA if antialias else cv2.LINE_8
    h, w = image.shape[:2]
    for inst in order:
        _draw_instance(camera, centre, inst, image, face_ids, dl, lighting, line, (w, h))
    if face_ids is None:
        return None
    planes = np.asarray(dl.planes).reshape(-1, 4)
    return DepthBuffer(face_ids, planes, np.asarray(dl.owners, dtype=np.int64), camera,
                       np.asarray(dl.materials, dtype=np.int64), np.asarray(dl.depths))


def _draw_instance(camera: Camera, centre: FloatArray, inst: Instance,
                   image: NDArray[np.uint8], face_ids: NDArray[np.int32] | None,
                   dl: _DrawList, lighting: Lighting, line: int, size: tuple[int, int]) -> None:
    mesh = inst.mesh
    vw = inst.world_vertices()
    uv = camera.project(vw)
    # Reject instances entirely outside the image early.
    finite = np.all(np.isfinite(uv), axis=1)
    if not np.any(finite):
        return
    u_ok, v_ok = uv[finite, 0], uv[finite, 1]
    if u_ok.max() < 0 or v_ok.max() < 0 or u_ok.min() > size[0] or v_ok.min() > size[1]:
        return
    normals = mesh.normals @ inst.R.T
    p0 = vw[[p[0] for p in mesh.polygons]]
    to_cam = centre - p0
    dist = np.linalg.norm(to_cam, axis=1)
    view = to_cam / dist[:, None]
    facing = np.sum(normals * view, axis=1) > 1e-9
    parent = mesh.parent
    # A decal is drawn when its parent is (it shares the parent's plane and facing).
    vis = np.where(parent >= 0, facing[np.maximum(parent, 0)], facing)
    interior = ~facing & mesh.two_sided & (parent < 0)
    layer = np.where(interior, Layer.INTERIOR, mesh.layer)
    draw = vis | interior
    idx = np.nonzero(draw)[0]
    if len(idx) == 0:
        return
    # Part depth for groups (wheels): far parts first.
    cam_pts = camera.world_to_camera(p0)
    gdepth = np.zeros(mesh.n_faces)
    groups = mesh.group
    for g in np.unique(groups[groups >= 0]):
        sel = groups == g
        gdepth[sel] = cam_pts[sel, 2].mean()
    keys = np.lexsort((idx, -gdepth[idx], layer[idx]))
    idx = idx[keys]
    colors = shade_colors(inst, normals, view, lighting)
    under = inst.palette[Material.UNDER] * lighting.ambient
    # Camera-frame planes n_c·X = d_c of each face, for the depth buffer.
    n_c = normals @ camera.R.T
    d_c = np.sum(n_c * cam_pts, axis=1)
    vert_ok = np.all(np.isfinite(uv), axis=1)
    ipix = np.where(vert_ok[:, None], uv * _SCALE, 0).astype(np.int32)
    flat, offs = mesh.flat
    face_ok = np.logical_and.reduceat(vert_ok[flat], offs[:-1]).tolist()
    pts_all = ipix[flat]
    col_list = colors.tolist()
    under_col = under.tolist()
    offl = offs.tolist()
    for f in idx.tolist():
        if not face_ok[f]:
            continue
        ipts = pts_all[offl[f] : offl[f + 1]]
        cv2.fillConvexPoly(image, ipts, under_col if interior[f] else col_list[f], line, _SHIFT)
        if face_ids is not None:
            cv2.fillConvexPoly(face_ids, ipts, dl.n, cv2.LINE_8, _SHIFT)
            dl.planes.append((*n_c[f], d_c[f]))
            dl.owners.append(inst.uid)
            dl.materials.append(Material.UNDER if interior[f] else int(mesh.material[f]))
            dl.depths.append(float(cam_pts[f, 2]))
            dl.n += 1


def shadow_mask(camera: Camera, instances: Sequence[Instance], lighting: Lighting,
                size: tuple[int, int]) -> NDArray[np.uint8]:
    """(H, W) uint8 mask (255 = in shadow) of the shadows the instances cast on z = 0.

    Each instance's vertices are projected along the sun onto the ground; the convex hull of
    their images is the shadow (exact for a convex body, a slight fill-in of the concave
    notch between hull and greenhouse otherwise). A darker contact patch under the body
    stands in for ambient occlusion.
    """
    w, h = size
    mask = np.zeros((h, w), dtype=np.uint8)
    sun = lighting.sun
    if lighting.night or sun[2] <= 0.05:
        return mask
    for inst in instances:
        vw = inst.world_vertices()
        ground = vw - (vw[:, 2:3] / sun[2]) * sun[None, :]
        ground[:, 2] = 0.0
        uv = camera.project(ground)
        uv = uv[np.all(np.isfinite(uv), axis=1)]
        if len(uv) < 3:
            continue
        if uv[:, 0].max() < 0 or uv[:, 1].max() < 0 or uv[:, 0].min() > w or uv[:, 1].min() > h:
            continue
        hull = cv2.convexHull((uv * _SCALE).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 255, cv2.LINE_AA, _SHIFT)
    return mask


def apply_shadow(image: NDArray[np.uint8], mask: NDArray[np.uint8],
                 strength: float) -> NDArray[np.uint8]:
    """``image`` darkened by ``strength`` where ``mask`` is set (new array)."""
    out = image.copy()
    x, y, w, h = cv2.boundingRect(mask)
    if w == 0 or h == 0:
        return out
    roi = out[y : y + h, x : x + w]
    k = 1.0 - strength * (mask[y : y + h, x : x + w].astype(np.float32) / 255.0)
    out[y : y + h, x : x + w] = (roi.astype(np.float32) * k[..., None]).astype(np.uint8)
    return out


# --- nuisance factors (pure functions on uint8 BGR images) -------------------------------


def add_sensor_noise(image: NDArray[np.uint8], sigma: float,
                     rng: np.random.Generator) -> NDArray[np.uint8]:
    """Gaussian read noise of ``sigma`` grey levels plus brightness-dependent shot noise."""
    if sigma <= 0:
        return image.copy()
    noise = rng.standard_normal(image.shape, dtype=np.float32)
    img = image.astype(np.float32)
    scale = sigma * (0.6 + 0.4 * img / 255.0)
    return np.clip(img + noise * scale, 0, 255).astype(np.uint8)


class NoiseBank:
    """Fast Gaussian sensor noise for video frames: a bank of pre-drawn noise, read at a
    random offset each frame (saturating uint8 add/subtract; about 2 ms at 1280×720).

    Args:
        shape: (H, W, 3) of the frames.
        sigma: grey levels.
        rng: draws the bank.
    """

    _PAD = 64

    def __init__(self, shape: tuple[int, ...], sigma: float, rng: np.random.Generator) -> None:
        h, w = shape[:2]
        bank = rng.standard_normal((h + self._PAD, w + self._PAD, 3), dtype=np.float32) * sigma
        bank = np.round(bank)
        self.pos = np.clip(bank, 0, 255).astype(np.uint8)
        self.neg = np.clip(-bank, 0, 255).astype(np.uint8)
        self.h, self.w = h, w

    def apply(self, image: NDArray[np.uint8], rng: np.random.Generator) -> NDArray[np.uint8]:
        y, x = (int(v) for v in rng.integers(0, self._PAD, 2))
        out = cv2.add(image, self.pos[y : y + self.h, x : x + self.w])
        return cv2.subtract(out, self.neg[y : y + self.h, x : x + self.w])


def jpeg(image: NDArray[np.uint8], quality: int) -> NDArray[np.uint8]:
    """Round trip through JPEG at ``quality`` (1-100)."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        return image.copy()
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def motion_blur(image: NDArray[np.uint8], length_px: float, angle_rad: float) -> NDArray[np.uint8]:
    """Linear motion blur of ``length_px`` along ``angle_rad`` (image x axis = 0)."""
    n = int(np.ceil(length_px))
    if n < 2:
        return image.copy()
    k = np.zeros((2 * n + 1, 2 * n + 1), np.float32)
    c = n
    dx, dy = np.cos(angle_rad) * length_px / 2, np.sin(angle_rad) * length_px / 2
    cv2.line(k, (round(c - dx), round(c - dy)), (round(c + dx), round(c + dy)),
             1.0, 1, cv2.LINE_AA)
    k /= max(k.sum(), 1e-6)
    return cv2.filter2D(image, -1, k)


def fog(image: NDArray[np.uint8], depth_m: NDArray[np.float32], density: float,
        color: tuple[float, float, float] = (200.0, 200.0, 200.0)) -> NDArray[np.uint8]:
    """Exponential fog: blend towards ``color`` by ``1 - exp(-density * depth)``."""
    a = (1.0 - np.exp(-density * np.nan_to_num(depth_m, nan=1e4))).astype(np.float32)
    veil = np.empty_like(image)
    veil[:] = np.asarray(color, np.uint8)
    return cv2.blendLinear(image, veil, 1.0 - a, a)


def rain(image: NDArray[np.uint8], rng: np.random.Generator, n_streaks: int = 600,
         length_px: float = 18.0) -> NDArray[np.uint8]:
    """Rain: faint bright streaks, slight overall veil."""
    h, w = image.shape[:2]
    layer = np.zeros((h, w), np.uint8)
    x = rng.uniform(0, w, n_streaks)
    y = rng.uniform(0, h, n_streaks)
    ln = rng.uniform(0.5, 1.0, n_streaks) * length_px
    dx = 0.2 * ln
    for xi, yi, li, di in zip(x, y, ln, dx, strict=True):
        cv2.line(layer, (int(xi), int(yi)), (int(xi + di), int(yi + li)), 90, 1, cv2.LINE_AA)
    layer = cv2.blur(layer, (2, 2))
    out = image.astype(np.int16) * 0.9 + 18 + layer[..., None]
    return np.clip(out, 0, 255).astype(np.uint8)


def night(image: NDArray[np.uint8], gain: float = 0.25) -> NDArray[np.uint8]:
    """Scale a day-lit image down to night levels with a blue cast."""
    m = np.diag([gain * 1.15, gain, gain * 0.85]).astype(np.float32)
    return cv2.transform(image, m)


def glow(image: NDArray[np.uint8], points_uv: FloatArray, colors: FloatArray,
         radius_px: FloatArray) -> NDArray[np.uint8]:
    """Additive light glare (Gaussian blobs) at ``points_uv`` (N, 2) with BGR ``colors``
    (N, 3) and ``radius_px`` (N,): headlights at night."""
    if len(points_uv) == 0:
        return image.copy()
    h, w = image.shape[:2]
    acc = np.zeros((h, w, 3), np.float32)
    for (u, v), col, r in zip(points_uv, colors, radius_px, strict=True):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        rr = max(1.0, float(r))
        x0, x1 = int(max(0, u - 3 * rr)), int(min(w, u + 3 * rr + 1))
        y0, y1 = int(max(0, v - 3 * rr)), int(min(h, v + 3 * rr + 1))
        if x1 <= x0 or y1 <= y0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        g = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * rr * rr)).astype(np.float32)
        acc[y0:y1, x0:x1] += g[..., None] * np.asarray(col, np.float32)
    return np.clip(image.astype(np.float32) + acc, 0, 255).astype(np.uint8)
