"""Low-poly meshes of road users, built from the calibration templates' parametric bodies.

A vehicle mesh is made of convex parts so that a painter's algorithm with back-face culling
draws it correctly (see :mod:`rsu.sim.render`): four wheels (10-sided cylinders), the lower
hull (a box whose side panels have rectangular wheel arches) and the greenhouse (a convex
prism from the belt line to the roof). Lights, glass, plates and hub caps are *decals*:
polygons lying in the plane of a parent face, drawn right after it.

Every keypoint of :meth:`calibration.templates.VehicleShape.keypoints` is a point of the mesh
by construction: wheel keypoints are the centres of the outer wheel caps (``x = ±hub_half_track``,
inside the wheel arch), light keypoints lie inside the light decals on the front/rear faces,
roof keypoints are greenhouse vertices. Coordinates are metres in the object frame (for
vehicles the vehicle frame: origin on the ground midway between the back wheels, x right,
y forward, z up).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from functools import cached_property, lru_cache

import numpy as np
from numpy.typing import NDArray

from calibration.templates import VehicleShape

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_WHEEL_SIDES = 10


class Material(IntEnum):
    """Surface kinds; the renderer maps each to a colour and a shading model."""

    BODY = 0
    GLASS = 1
    TYRE = 2
    RIM = 3
    HEADLIGHT = 4
    TAILLIGHT = 5
    UNDER = 6
    TRIM = 7
    PLATE = 8
    SKIN = 9
    SHIRT = 10
    TROUSERS = 11


N_MATERIALS = len(Material)


class Layer(IntEnum):
    """Draw order of a vehicle's parts: interior, wheels, hull, greenhouse.

    With a camera above the belt line nothing below the belt plane can hide the greenhouse,
    and back faces of the hull (drawn dark as the interior/underside) always lie behind
    everything else of the same vehicle.
    """

    INTERIOR = 0
    WHEELS = 1
    HULL = 2
    UPPER = 3


@dataclass(frozen=True)
class Mesh:
    """Polygons of one road user in its object frame.

    Attributes:
        vertices: (V, 3) m, object frame; every polygon owns its vertices.
        polygons: F convex polygons, each an (k,) index array into ``vertices``,
            counter-clockwise seen from outside.
        normals: (F, 3) outward unit normals.
        material: (F,) :class:`Material` codes.
        layer: (F,) :class:`Layer` codes.
        parent: (F,) index of the face a decal lies on, -1 for structural faces.
        group: (F,) part id used to depth-sort parts within a layer (wheels), -1 for none.
        two_sided: (F,) True for hull faces whose back side is drawn as the dark interior.
        keypoints: (12, 3) m for vehicles, (0, 3) otherwise.
        keypoint_faces: per keypoint, the structural faces it lies on (its incident faces);
            a keypoint can only be seen when one of them faces the camera.
    """

    vertices: FloatArray
    polygons: tuple[IntArray, ...]
    normals: FloatArray
    material: IntArray
    layer: IntArray
    parent: IntArray
    group: IntArray
    two_sided: NDArray[np.bool_]
    keypoints: FloatArray
    keypoint_faces: tuple[tuple[int, ...], ...]

    @property
    def n_faces(self) -> int:
        return len(self.polygons)

    @cached_property
    def flat(self) -> tuple[IntArray, IntArray]:
        """All polygons' vertex indices concatenated, and each polygon's start offset (F+1)."""
        lengths = np.array([len(p) for p in self.polygons], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        return np.concatenate(self.polygons), offsets

    @cached_property
    def tris(self) -> FloatArray:
        """(M, 3, 3) m: :meth:`triangles`, computed once."""
        return self.triangles()

    def scaled(self, scale: float | NDArray[np.float64]) -> Mesh:
        """The mesh under the axis scaling ``diag(scale)`` (scalar or (sx, sy, sz)).

        An affine map keeps every keypoint on the same faces, so labels stay exact; this is
        how per-vehicle size variation is applied without rebuilding the mesh.
        """
        s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,))
        n = self.normals / s
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        out = Mesh(
            vertices=self.vertices * s, polygons=self.polygons, normals=n,
            material=self.material, layer=self.layer, parent=self.parent, group=self.group,
            two_sided=self.two_sided, keypoints=self.keypoints * s,
            keypoint_faces=self.keypoint_faces,
        )
        out.__dict__["tris"] = self.tris * s
        out.__dict__["flat"] = self.flat
        return out

    def triangles(self) -> FloatArray:
        """(M, 3, 3) m: structural faces fanned into triangles (decals excluded), for ray casts."""
        tris = []
        for poly, par in zip(self.polygons, self.parent, strict=True):
            if par >= 0:
                continue
            p = self.vertices[poly]
            for k in range(1, len(p) - 1):
                tris.append((p[0], p[k], p[k + 1]))
        return np.asarray(tris, dtype=np.float64).reshape(-1, 3, 3)

    def face_points(self) -> FloatArray:
        """(F, 3) m: one vertex per face (its first), with the normal it defines the plane."""
        return self.vertices[[p[0] for p in self.polygons]]


class _Builder:
    def __init__(self) -> None:
        self.vertices: list[FloatArray] = []
        self.polygons: list[IntArray] = []
        self.centres: list[FloatArray | None] = []
        self.material: list[int] = []
        self.layer: list[int] = []
        self.parent: list[int] = []
        self.group: list[int] = []
        self.two_sided: list[bool] = []
        self.n_vertices = 0

    def _add(self, pts: FloatArray, material: int, layer: int, parent: int, group: int,
             two_sided: bool, centre: FloatArray | None) -> int:
        idx = np.arange(self.n_vertices, self.n_vertices + len(pts), dtype=np.int64)
        self.n_vertices += len(pts)
        self.vertices.append(np.asarray(pts, dtype=np.float64))
        self.polygons.append(idx)
        self.centres.append(centre)
        self.material.append(int(material))
        self.layer.append(int(layer))
        self.parent.append(parent)
        self.group.append(group)
        self.two_sided.append(two_sided)
        return len(self.polygons) - 1

    def face(self, pts: FloatArray, material: int, layer: int, centre: FloatArray,
             group: int = -1, two_sided: bool = False) -> int:
        """Add a convex polygon; at build time it is oriented so its normal points away
        from ``centre`` (the centre of the convex part it bounds)."""
        return self._add(pts, material, layer, -1, group, two_sided, np.asarray(centre))

    def decal(self, parent: int, pts: FloatArray, material: int) -> int:
        """Add a polygon in the plane of ``parent``; at build time it is oriented like it."""
        return self._add(pts, material, self.layer[parent], parent, self.group[parent], False,
                         None)

    def build(self, keypoints: FloatArray, keypoint_faces: tuple[tuple[int, ...], ...]) -> Mesh:
        verts = [v.copy() for v in self.vertices]
        normals = np.zeros((len(verts), 3))
        # Structural faces first (orientation from their part centre), then decals.
        for pass_decals in (False, True):
            for f, pts in enumerate(verts):
                par = self.parent[f]
                if (par >= 0) != pass_decals:
                    continue
                n = _newell(pts)
                ref = normals[par] if pass_decals else pts.mean(axis=0) - self.centres[f]
                if float(n @ ref) < 0:
                    verts[f] = pts[::-1].copy()
                    n = -n
                normals[f] = normals[par] if pass_decals else n
        return Mesh(
            vertices=np.concatenate(verts, axis=0),
            polygons=tuple(self.polygons),
            normals=normals,
            material=np.asarray(self.material, dtype=np.int64),
            layer=np.asarray(self.layer, dtype=np.int64),
            parent=np.asarray(self.parent, dtype=np.int64),
            group=np.asarray(self.group, dtype=np.int64),
            two_sided=np.asarray(self.two_sided, dtype=bool),
            keypoints=np.asarray(keypoints, dtype=np.float64).reshape(-1, 3),
            keypoint_faces=keypoint_faces,
        )


def _newell(pts: FloatArray) -> FloatArray:
    """Unit normal of a planar convex polygon: the summed cross products of its fan."""
    a = pts[1:-1] - pts[0]
    b = pts[2:] - pts[0]
    n = np.array(
        [
            (a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]).sum(),
            (a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]).sum(),
            (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(),
        ]
    )
    norm = float(np.sqrt(n @ n))
    return n / norm if norm > 0 else np.array([0.0, 0.0, 1.0])


def _rect_x(x: float, y0: float, y1: float, z0: float, z1: float) -> FloatArray:
    """Rectangle in the plane x = const."""
    return np.array([[x, y0, z0], [x, y1, z0], [x, y1, z1], [x, y0, z1]])


def _rect_y(y: float, x0: float, x1: float, z0: float, z1: float) -> FloatArray:
    """Rectangle in the plane y = const."""
    return np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z1]])


def _shrink(pts: FloatArray, frac: float) -> FloatArray:
    """Polygon pulled towards its centroid by ``frac`` (a decal inset in its parent)."""
    c = pts.mean(axis=0)
    return c + (pts - c) * (1.0 - frac)


def _lerp_quad(q: FloatArray, u0: float, u1: float, v0: float, v1: float) -> FloatArray:
    """Sub-quad of quad ``q`` (corners a, b, c, d in order) by bilinear parameters."""
    a, b, c, d = q

    def at(u: float, v: float) -> FloatArray:
        return (1 - v) * ((1 - u) * a + u * b) + v * ((1 - u) * d + u * c)

    return np.array([at(u0, v0), at(u1, v0), at(u1, v1), at(u0, v1)])


@lru_cache(maxsize=512)
def vehicle_mesh(shape: VehicleShape) -> Mesh:
    """Low-poly mesh of ``shape`` whose 12 keypoints coincide with mesh geometry.

    Args:
        shape: parametric body (metres, vehicle frame).

    Returns:
        Mesh with ``keypoints == shape.keypoints()`` and incident faces for each.
    """
    s = shape
    b = _Builder()
    hw = s.width / 2
    r = s.wheel_radius
    yr, yf = s.y_rear, s.y_front
    belt = s.belt_height
    clear = 0.5 * r
    arch = r + 0.06
    arch_top = min(2 * r + 0.05, belt - 0.08)
    wb = s.wheelbase
    hx = s.hub_half_track
    tyre_w = min(0.65 * r, hx - 0.2)

    # --- wheels (layer WHEELS, one group each) -------------------------------------------
    ang = np.linspace(0, 2 * np.pi, _WHEEL_SIDES, endpoint=False) + np.pi / _WHEEL_SIDES
    ring_y, ring_z = r * np.cos(ang), r * np.sin(ang)
    wheel_caps: list[int] = []
    for g, (wx, wy) in enumerate(((-hx, wb), (hx, wb), (-hx, 0.0), (hx, 0.0))):
        sign = np.sign(wx)
        x_out, x_in = wx, wx - sign * tyre_w
        centre = np.array([(x_out + x_in) / 2, wy, r])
        outer = np.column_stack([np.full(_WHEEL_SIDES, x_out), wy + ring_y, r + ring_z])
        inner = outer.copy()
        inner[:, 0] = x_in
        for k in range(_WHEEL_SIDES):
            k2 = (k + 1) % _WHEEL_SIDES
            b.face(np.array([outer[k], outer[k2], inner[k2], inner[k]]), Material.TYRE,
                   Layer.WHEELS, centre, group=g)
        b.face(inner, Material.TYRE, Layer.WHEELS, centre, group=g)
        cap = b.face(outer, Material.TYRE, Layer.WHEELS, centre, group=g)
        hub = np.column_stack(
            [np.full(_WHEEL_SIDES, x_out), wy + 0.62 * ring_y, r + 0.62 * ring_z]
        )
        b.decal(cap, hub, Material.RIM)
        wheel_caps.append(cap)

    # --- hull (layer HULL): box from clear to belt with wheel arches ----------------------
    hull_c = np.array([0.0, (yr + yf) / 2, (clear + belt) / 2])
    ra0, ra1 = max(-arch, yr + 0.05), min(arch, wb / 2 - 0.05)
    fa0, fa1 = max(wb - arch, wb / 2 + 0.05), min(wb + arch, yf - 0.05)
    pieces = (
        (yr, ra0, clear), (ra0, ra1, arch_top), (ra1, fa0, clear), (fa0, fa1, arch_top),
        (fa1, yf, clear),
    )
    side_faces: dict[float, list[int]] = {-1.0: [], 1.0: []}
    for sign in (-1.0, 1.0):
        for y0, y1, z0 in pieces:
            if y1 - y0 > 1e-6:
                side_faces[sign].append(
                    b.face(_rect_x(sign * hw, y0, y1, z0, belt), Material.BODY, Layer.HULL,
                           hull_c, two_sided=True)
                )
    front = b.face(_rect_y(yf, -hw, hw, clear, belt), Material.BODY, Layer.HULL, hull_c,
                   two_sided=True)
    rear = b.face(_rect_y(yr, -hw, hw, clear, belt), Material.BODY, Layer.HULL, hull_c,
                  two_sided=True)
    b.face(np.array([[-hw, yr, belt], [hw, yr, belt], [hw, yf, belt], [-hw, yf, belt]]),
           Material.BODY, Layer.HULL, hull_c, two_sided=True)
    b.face(np.array([[-hw, yr, clear], [hw, yr, clear], [hw, yf, clear], [-hw, yf, clear]]),
           Material.UNDER, Layer.HULL, hull_c, two_sided=True)

    # Lights: decals on the front/rear faces, containing the light keypoints.
    lx = hw - s.light_inset
    for face, zl, mat, y in ((front, s.light_height_front, Material.HEADLIGHT, yf),
                             (rear, s.light_height_rear, Material.TAILLIGHT, yr)):
        lh = min(0.07 * (1 + s.height / 3), zl - clear - 0.01, belt - zl - 0.01)
        for sign in (-1.0, 1.0):
            xa = sign * (lx - min(0.18, 0.35 * lx))
            xb = sign * min(lx + 0.12, hw - 0.01)
            b.decal(face, _rect_y(y, min(xa, xb), max(xa, xb), zl - lh, zl + lh), mat)
        # Number plate and bumper trim below the lights.
        pz = max(clear + 0.02, zl - lh - 0.25)
        b.decal(face, _rect_y(y, -0.26, 0.26, pz, pz + 0.12), Material.PLATE)
        b.decal(face, _rect_y(y, -hw + 0.02, hw - 0.02, clear + 0.005, min(pz, clear + 0.12)),
                Material.TRIM)
        if mat == Material.HEADLIGHT:
            gx = max(0.1, lx - min(0.18, 0.35 * lx) - 0.08)
            b.decal(face, _rect_y(y, -gx, gx, zl - lh, zl + lh), Material.TRIM)

    # --- greenhouse (layer UPPER): convex prism on the belt -------------------------------
    xb_ = hw - min(0.03, s.roof_inset)
    rx = hw - s.roof_inset
    base_r, base_f = s.rearwindow_base_y, s.windshield_base_y
    top_f, top_r, top_rz = s.windshield_top_y, s.rearwindow_top_y, s.rearwindow_top_z
    h = s.height
    lrb, rrb = np.array([-xb_, base_r, belt]), np.array([xb_, base_r, belt])
    lfb, rfb = np.array([-xb_, base_f, belt]), np.array([xb_, base_f, belt])
    lft, rft = np.array([-rx, top_f, h]), np.array([rx, top_f, h])
    lrt, rrt = np.array([-rx, top_r, top_rz]), np.array([rx, top_r, top_rz])
    gh_c = np.mean([lrb, rrb, lfb, rfb, lft, rft, lrt, rrt], axis=0)
    wind = b.face(np.array([lfb, rfb, rft, lft]), Material.GLASS, Layer.UPPER, gh_c)
    rearw = b.face(np.array([rrb, lrb, lrt, rrt]), Material.GLASS, Layer.UPPER, gh_c)
    roof = b.face(np.array([lft, rft, rrt, lrt]), Material.BODY, Layer.UPPER, gh_c)
    # Sides may be slightly non-planar: two triangles each.
    left_a = b.face(np.array([lrb, lfb, lft]), Material.BODY, Layer.UPPER, gh_c)
    left_b = b.face(np.array([lrb, lft, lrt]), Material.BODY, Layer.UPPER, gh_c)
    right_a = b.face(np.array([rrb, rfb, rft]), Material.BODY, Layer.UPPER, gh_c)
    right_b = b.face(np.array([rrb, rft, rrt]), Material.BODY, Layer.UPPER, gh_c)
    # Glass on the sides: a band below the roof, over the cabin part for vans and trucks.
    side_quads = ((np.array([lrb, lfb, lft, lrt]), left_a, left_b),
                  (np.array([rrb, rfb, rft, rrt]), right_a, right_b))
    for q, fa, fb in side_quads:
        if s.style in ("box",):
            u0, u1, v0, v1 = (0.55, 0.97, 0.35, 0.85) if s.length < 7 else (0.05, 0.95, 0.3, 0.85)
        elif s.style == "cab":
            u0, u1, v0, v1 = 0.83, 0.97, 0.05, 0.45
        else:
            u0, u1, v0, v1 = 0.08, 0.92, 0.1, 0.85
        g = _lerp_quad(q, u0, u1, v0, v1)
        # Split the band like its parents: the part in front of the diagonal goes on face a.
        b.decal(fa, g, Material.GLASS) if s.style == "cab" else b.decal(fb, g, Material.GLASS)
    if s.style == "cab":
        # Truck: only the lower part of the sloped front is the windscreen; above is the box.
        b.decal(wind, _lerp_quad(np.array([lfb, rfb, rft, lft]), 0.03, 0.97, 0.05, 0.45),
                Material.BODY)
    kp = s.keypoints()
    kp_faces: tuple[tuple[int, ...], ...] = (
        (wheel_caps[0],), (wheel_caps[1],), (wheel_caps[2],), (wheel_caps[3],),
        (front,), (front,), (rear,), (rear,),
        (roof, wind, left_a, left_b), (roof, wind, right_a, right_b),
        (roof, rearw, left_b), (roof, rearw, right_b),
    )
    return b.build(kp, kp_faces)


@lru_cache(maxsize=64)
def pedestrian_mesh(height: float = 1.72, width: float = 0.48, depth: float = 0.28) -> Mesh:
    """A walking person as three stacked boxes (legs, torso, head); origin at the feet.

    y is the walking direction. Parts stack upwards so the painter order legs → torso →
    head is right for any camera above the head.
    """
    b = _Builder()
    parts = (
        (0.0, 0.47 * height, width * 0.75, depth, Material.TROUSERS, Layer.WHEELS),
        (0.47 * height, 0.86 * height, width, depth * 1.1, Material.SHIRT, Layer.HULL),
        (0.87 * height, height, width * 0.42, depth * 0.8, Material.SKIN, Layer.UPPER),
    )
    for z0, z1, w, d, mat, layer in parts:
        c = np.array([0.0, 0.0, (z0 + z1) / 2])
        hw, hd = w / 2, d / 2
        b.face(_rect_x(-hw, -hd, hd, z0, z1), mat, layer, c)
        b.face(_rect_x(hw, -hd, hd, z0, z1), mat, layer, c)
        b.face(_rect_y(-hd, -hw, hw, z0, z1), mat, layer, c)
        b.face(_rect_y(hd, -hw, hw, z0, z1), mat, layer, c)
        b.face(np.array([[-hw, -hd, z1], [hw, -hd, z1], [hw, hd, z1], [-hw, hd, z1]]), mat,
               layer, c)
    return b.build(np.zeros((0, 3)), ())
