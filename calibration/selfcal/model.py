"""The vehicle-on-the-ground projection model shared by the initialisers and the joint fit.

Scene frame (DESIGN.md): the camera sits at ``(0, 0, h)`` with world→camera rotation
``R = Rz(roll) · M(tilt)`` (yaw 0). A vehicle is a template (12, 3) in its own frame, scaled
by ``s`` and placed on the ground at ``(x, y)`` rotated by ``yaw`` about z (counter-
clockwise; forward = ``(-sin yaw, cos yaw)``). Everything here is vectorised over many
observations at once: arrays carry a leading ``M`` (observations) axis.

Lens distortion is handled on the observation side: observed (distorted) pixels are
undistorted in closed form (``x_u = x_d (1 + k1 r_d²)``, Tsai) and compared with the
pinhole projection, so the residual needs no Newton inversion.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from calibration.camera import rotation_from_pose

FloatArray = NDArray[np.float64]

#: Points closer than this in front of the camera (m) are clamped so that projections stay
#: finite while an optimiser explores; real vehicles are metres away.
MIN_DEPTH_M = 0.05


def place_template(tmpl: FloatArray, poses: FloatArray, scales: FloatArray) -> FloatArray:
    """Scene-frame keypoints (M, 12, 3) of templates ``tmpl`` (M, 12, 3) scaled by
    ``scales`` (M,) and placed at ``poses`` (M, 3) = (x, y, yaw)."""
    p = tmpl * scales[:, None, None]
    c = np.cos(poses[:, 2])[:, None]
    s = np.sin(poses[:, 2])[:, None]
    out = np.empty_like(p)
    out[..., 0] = c * p[..., 0] - s * p[..., 1] + poses[:, 0:1]
    out[..., 1] = s * p[..., 0] + c * p[..., 1] + poses[:, 1:2]
    out[..., 2] = p[..., 2]
    return out


def project_scene(
    points: FloatArray, f: float, height: float, tilt: float, roll: float, cx: float, cy: float
) -> tuple[FloatArray, FloatArray]:
    """Pinhole (undistorted) pixels (..., 2) and depths (...,) of scene points (..., 3)."""
    R = rotation_from_pose(tilt, roll, 0.0)
    rel = points - np.array([0.0, 0.0, height])
    pc = rel @ R.T
    z = pc[..., 2]
    zs = np.maximum(z, MIN_DEPTH_M)
    uv = np.empty((*points.shape[:-1], 2))
    uv[..., 0] = cx + f * pc[..., 0] / zs
    uv[..., 1] = cy + f * pc[..., 1] / zs
    return uv, z


def undistort_observed(uv: FloatArray, k1: float, cx: float, cy: float) -> FloatArray:
    """Observed distorted pixels (..., 2) → undistorted pixels (Tsai, sx = 1)."""
    if k1 == 0.0:
        return uv
    d = uv - np.array([cx, cy])
    r2 = np.sum(d * d, axis=-1, keepdims=True)
    return np.array([cx, cy]) + d * (1.0 + k1 * r2)


def scene_rays(
    uv_u: FloatArray, f: float, tilt: float, roll: float, cx: float, cy: float
) -> FloatArray:
    """Ray directions (..., 3) in the scene frame (not normalised) through undistorted
    pixels (..., 2)."""
    R = rotation_from_pose(tilt, roll, 0.0)
    d = np.empty((*uv_u.shape[:-1], 3))
    d[..., 0] = (uv_u[..., 0] - cx) / f
    d[..., 1] = (uv_u[..., 1] - cy) / f
    d[..., 2] = 1.0
    return d @ R  # Rᵀ d per row


def procrustes_2d(model_xy: FloatArray, world_xy: FloatArray, weights: FloatArray) -> FloatArray:
    """Rigid 2-D fits ``world ≈ Rot(yaw) model + t``, vectorised.

    Args:
        model_xy: (..., K, 2) template points in the vehicle frame.
        world_xy: (..., K, 2) the same points on the ground.
        weights: (..., K) non-negative weights (0 ignores a point).
    Returns:
        (..., 3) poses (x, y, yaw); NaN where fewer than two points carry weight.
    """
    wsum = weights.sum(axis=-1, keepdims=True)
    ok = (np.count_nonzero(weights > 0, axis=-1) >= 2)[..., None]
    wn = weights / np.where(wsum > 0, wsum, 1.0)
    mc = np.sum(model_xy * wn[..., None], axis=-2, keepdims=True)
    qc = np.sum(world_xy * wn[..., None], axis=-2, keepdims=True)
    m = model_xy - mc
    q = world_xy - qc
    cos_part = np.sum(wn * (q[..., 0] * m[..., 0] + q[..., 1] * m[..., 1]), axis=-1)
    sin_part = np.sum(wn * (q[..., 1] * m[..., 0] - q[..., 0] * m[..., 1]), axis=-1)
    yaw = np.arctan2(sin_part, cos_part)
    c, s = np.cos(yaw), np.sin(yaw)
    mcx, mcy = mc[..., 0, 0], mc[..., 0, 1]
    tx = qc[..., 0, 0] - (c * mcx - s * mcy)
    ty = qc[..., 0, 1] - (s * mcx + c * mcy)
    out = np.stack([tx, ty, yaw], axis=-1)
    return np.where(ok, out, np.nan)


def ground_poses(
    uv_u: FloatArray,
    weights: FloatArray,
    tmpl: FloatArray,
    f: float,
    height: float,
    tilt: float,
    roll: float,
    cx: float,
    cy: float,
) -> FloatArray:
    """Closed-form vehicle poses (M, 3) for a known camera.

    Each visible keypoint's ray is cut with the horizontal plane at the keypoint's template
    height, and the template's footprint is fitted rigidly to those ground points
    (:func:`procrustes_2d`). Points whose ray misses the plane in front get weight 0.

    Args:
        uv_u: (M, 12, 2) undistorted pixels; weights: (M, 12); tmpl: (M, 12, 3).
    """
    d = scene_rays(uv_u, f, tilt, roll, cx, cy)
    dz = d[..., 2]
    lam = (tmpl[..., 2] - height) / np.where(np.abs(dz) > 1e-12, dz, np.nan)
    ok = np.isfinite(lam) & (lam > 0) & (weights > 0)
    lam = np.where(ok, lam, 0.0)
    world = d[..., :2] * lam[..., None]
    # Far points are less certain on the ground (error grows with range²); down-weight them.
    rng = np.hypot(world[..., 0], world[..., 1]) + height
    w = np.where(ok, weights / (rng * rng), 0.0)
    return procrustes_2d(tmpl[..., :2], world, w)
