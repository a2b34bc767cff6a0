"""Keypoint visibility: in view, not self-occluded, not hidden by another road user.

Self-occlusion is decided exactly in the vehicle's own frame: a keypoint is hidden from its
own body when none of the faces it lies on faces the camera, or when the segment from the
camera to it crosses one of the body's triangles (Möller-Trumbore). Occlusion by *other*
road users comes from the renderer's :class:`~rsu.sim.render.DepthBuffer`: the face drawn
at the keypoint's pixel belongs to someone else and lies nearer the camera.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from calibration.camera import Camera
from rsu.sim.render import DepthBuffer, Instance

FloatArray = NDArray[np.float64]

VISIBLE = 2
OCCLUDED = 1
OUTSIDE = 0

#: A hit nearer than this (m) before the keypoint counts as occluding; keeps faces that
#: contain the keypoint itself (hits at the keypoint) from hiding it.
_SELF_EPS_M = 0.01
#: Another road user must be this much nearer (m) than the keypoint to hide it.
_OTHER_EPS_M = 0.05


def segment_hits(origin: FloatArray, targets: FloatArray, tris: FloatArray) -> FloatArray:
    """Nearest hit along the segments ``origin → targets[k]`` with triangles ``tris``.

    Args:
        origin: (3,) segment start.
        targets: (K, 3) segment ends.
        tris: (M, 3, 3) triangles.

    Returns:
        (K,) distance from ``origin`` to the first hit (same units), ``inf`` for none.
    """
    if len(tris) == 0 or len(targets) == 0:
        return np.full(len(targets), np.inf)
    d = targets - origin  # (K, 3), not normalised: hit parameter in [0, 1]
    v0, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(d[:, None, :], e2[None, :, :])  # (K, M, 3)
    det = np.einsum("mj,kmj->km", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = origin - v0  # (M, 3)
    u = np.einsum("mj,kmj->km", tvec, p) * inv
    q = np.cross(tvec, e1)  # (M, 3)
    v = np.einsum("kj,mj->km", d, q) * inv
    t = np.einsum("mj,mj->m", e2, q)[None, :] * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t <= 1)
    t = np.where(hit, t, np.inf).min(axis=1)
    return t * np.linalg.norm(d, axis=1)


def self_visible(camera: Camera, inst: Instance) -> NDArray[np.bool_]:
    """(K,) True where a keypoint of ``inst`` is not hidden by its own body."""
    mesh = inst.mesh
    k = len(mesh.keypoints)
    if k == 0:
        return np.zeros(0, dtype=bool)
    eye = inst.R.T @ (camera.center - inst.t)  # camera centre in the object frame
    kp = mesh.keypoints
    pts = mesh.face_points()
    facing = np.sum(mesh.normals * (eye - pts), axis=1) > 1e-9
    any_facing = np.array([bool(np.any(facing[list(fs)])) for fs in mesh.keypoint_faces])
    dist = np.linalg.norm(kp - eye, axis=1)
    hit = segment_hits(eye, kp, mesh.tris)
    return any_facing & (hit >= dist - _SELF_EPS_M)


def keypoint_visibility(camera: Camera, inst: Instance, depth: DepthBuffer | None,
                        size: tuple[int, int]) -> tuple[FloatArray, NDArray[np.int8]]:
    """Pixels and visibility of ``inst``'s keypoints.

    Args:
        camera: the camera the frame was rendered with.
        inst: the road user (a vehicle; pedestrians have no keypoints).
        depth: the frame's depth buffer (None skips occlusion by others).
        size: (W, H) image size, px.

    Returns:
        uv (K, 2) distorted pixels (NaN behind the camera) and visibility (K,) int8:
        2 visible, 1 in view but occluded (self or other), 0 out of view.
    """
    kw = inst.world_keypoints()
    uv = camera.project(kw)
    w, h = size
    finite = np.all(np.isfinite(uv), axis=1)
    inside = finite & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    if not np.any(inside):
        return uv, np.zeros(len(uv), dtype=np.int8)
    seen = self_visible(camera, inst)
    if depth is not None and np.any(inside & seen):
        owner, zbuf = depth.lookup(uv)
        zk = camera.world_to_camera(kw)[:, 2]
        hidden = (owner >= 0) & (owner != inst.uid) & (zbuf < zk - _OTHER_EPS_M)
        seen = seen & ~hidden
    vis = np.where(inside, np.where(seen, VISIBLE, OCCLUDED), OUTSIDE).astype(np.int8)
    return uv, vis
