"""Localisation: each vehicle's ground position, heading and size from its keypoints.

For every vehicle the class template is fitted to the detected keypoints with the current
camera: unknowns are the ground position of the vehicle-frame origin (x, y), the heading
ψ and a size scale s (prior N(1, σ_s²), so that a small car is not placed farther away
than a big one). The fit is an iteratively re-weighted (Huber) Gauss-Newton run on all
vehicles of a frame at once — a 4-unknown problem per vehicle, solved as a batch of 4×4
systems so that ten vehicles cost well under a millisecond. Vehicles with too few usable
keypoints fall back to the box's bottom-centre ray on the ground.

Ground-frame conventions: metres in the camera's scene/world frame; ψ is the direction of
the vehicle's forward axis, counter-clockwise from +x (``atan2`` of the velocity), so the
vehicle→ground rotation maps forward (0, 1) to (cos ψ, sin ψ) and right (1, 0) to
(sin ψ, −cos ψ). Reported positions are the centre of the vehicle's footprint.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calibration.camera import Camera
from calibration.templates import TEMPLATES, VehicleTemplate
from rsu.errors import InputError

FloatArray = NDArray[np.float64]

#: Keypoint scores below this are treated as missing.
MIN_SCORE = 0.3
#: Fewer usable keypoints than this → box fallback (4 unknowns need ≥ 3 points, 2 rows each).
MIN_KEYPOINTS = 4
#: Huber threshold of the reprojection residual, px.
HUBER_PX = 3.0
#: Standard deviation of the size-scale prior (per-vehicle size spread within a class).
SCALE_PRIOR_STD = 0.05
#: Assumed keypoint noise, px, for the position covariance.
KEYPOINT_NOISE_PX = 1.5
#: Heading hypotheses tried when no prior heading is known.
_YAW_HYPOTHESES = 8
_GN_STEPS = 12


@dataclass(frozen=True)
class Localization:
    """Ground fixes of N vehicles (parallel arrays).

    Attributes:
        xy: (N, 2) footprint centre on the ground, m.
        heading: (N,) forward-axis direction, rad, counter-clockwise from +x.
        scale: (N,) fitted size scale relative to the class template.
        pos_std: (N,) 1-σ position uncertainty, m (isotropic summary).
        rmse_px: (N,) reprojection RMSE of the used keypoints, px (NaN for box fixes).
        from_keypoints: (N,) True where the template fit was used, False for box fallback.
    """

    xy: FloatArray
    heading: FloatArray
    scale: FloatArray
    pos_std: FloatArray
    rmse_px: FloatArray
    from_keypoints: NDArray[np.bool_]

    def __post_init__(self) -> None:
        n = len(self.heading)
        expected = {
            "xy": (n, 2), "scale": (n,), "pos_std": (n,), "rmse_px": (n,),
            "from_keypoints": (n,),
        }
        for name, shape in expected.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise InputError(f"Localization.{name}: expected shape {shape}, got {got}")

    def __len__(self) -> int:
        return len(self.heading)


def _rot(psi: FloatArray) -> FloatArray:
    """(M, 2, 2) vehicle→ground rotations for headings ψ (M,)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([np.stack([s, c], -1), np.stack([-c, s], -1)], -2)


def _world_points(params: FloatArray, kp: FloatArray) -> FloatArray:
    """(M, 12, 3) world keypoints for params (M, 4) = (x, y, ψ, s) and templates (M, 12, 3)."""
    c = np.cos(params[:, 2])[:, None]
    s = np.sin(params[:, 2])[:, None]
    scaled = kp * params[:, 3, None, None]
    xv, yv = scaled[..., 0], scaled[..., 1]
    out = np.empty_like(scaled)
    # vehicle→ground rotation of _rot(ψ), written out (einsum is slow for 2×2 blocks)
    out[..., 0] = xv * s + yv * c + params[:, 0, None]
    out[..., 1] = -xv * c + yv * s + params[:, 1, None]
    out[..., 2] = scaled[..., 2]
    return out


def _residuals(
    params: FloatArray, kp: FloatArray, uv: FloatArray, w: FloatArray, camera: Camera
) -> FloatArray:
    """(M, 12*2 + 1) weighted residuals: reprojection (px) and the scale prior."""
    m = len(params)
    proj = camera.project(_world_points(params, kp).reshape(-1, 3)).reshape(m, 12, 2)
    r = (proj - uv) * w[..., None]
    r = np.where(np.isfinite(r), r, 0.0)
    prior = (params[:, 3] - 1.0) / SCALE_PRIOR_STD * KEYPOINT_NOISE_PX
    return np.concatenate([r.reshape(m, -1), prior[:, None]], axis=1)


def _gauss_newton(
    params: FloatArray,
    kp: FloatArray,
    uv: FloatArray,
    w0: FloatArray,
    camera: Camera,
    n_steps: int = _GN_STEPS,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Batched IRLS Gauss-Newton; returns params (M, 4), cost (M,), normal matrices (M, 4, 4).

    ``w0`` (M, 12) are the keypoint scores (0 = unused); the Huber weights are refreshed
    from each iteration's residuals.
    """
    steps = np.array([1e-4, 1e-4, 1e-5, 1e-5])
    p = params.copy()
    m = len(p)
    mask = (w0 > 0).astype(np.float64)
    kp5, uv5, mask5 = np.tile(kp, (5, 1, 1)), np.tile(uv, (5, 1, 1)), np.tile(mask, (5, 1))
    jtj = np.zeros((m, 4, 4))

    def weights(raw: FloatArray) -> FloatArray:
        # Score × Huber weight per keypoint (from its current residual), 1 for the prior.
        norm = np.linalg.norm(raw[:, :-1].reshape(m, 12, 2), axis=-1)
        w = w0 * np.sqrt(np.minimum(1.0, HUBER_PX / np.maximum(norm, 1e-12)))
        return np.concatenate([np.repeat(w, 2, axis=1), np.ones((m, 1))], axis=1)

    for _ in range(n_steps):
        # Base and the four forward-difference points in one batched projection.
        batch = np.tile(p, (5, 1))
        for k in range(4):
            batch[(k + 1) * m:(k + 2) * m, k] += steps[k]
        raw = _residuals(batch, kp5, uv5, mask5, camera).reshape(5, m, -1)
        wv = weights(raw[0])
        r0 = raw[0] * wv
        jac = np.moveaxis((raw[1:] - raw[0]) * wv / steps[:, None, None], 0, -1)
        jt = jac.transpose(0, 2, 1)
        jtj = jt @ jac + 1e-9 * np.eye(4)
        jtr = (jt @ r0[..., None])[..., 0]
        delta = -np.linalg.solve(jtj, jtr[..., None])[..., 0]
        delta[:, :2] = np.clip(delta[:, :2], -5.0, 5.0)
        delta[:, 2] = np.clip(delta[:, 2], -0.5, 0.5)
        delta[:, 3] = np.clip(delta[:, 3], -0.2, 0.2)
        p = p + delta
        p[:, 3] = np.clip(p[:, 3], 0.5, 2.0)
        if np.all(np.abs(delta[:, :2]) < 1e-4):
            break
    raw = _residuals(p, kp, uv, mask, camera)
    cost = np.sum((raw * weights(raw)) ** 2, axis=1)
    return p, cost, jtj


def box_ground_points(camera: Camera, boxes: FloatArray) -> FloatArray:
    """(N, 2) ground points under the bottom-centre of boxes (N, 4) x1, y1, x2, y2 px."""
    bottom = np.column_stack([(boxes[:, 0] + boxes[:, 2]) / 2, boxes[:, 3]])
    return camera.intersect_plane(bottom, 0.0)[:, :2]


def localize(
    camera: Camera,
    keypoints_px: FloatArray,
    scores: FloatArray,
    classes: Sequence[str],
    boxes: FloatArray,
    *,
    heading_prior: FloatArray | None = None,
    templates: dict[str, VehicleTemplate] | None = None,
) -> Localization:
    """Fit the class templates to N vehicles' keypoints.

    Args:
        camera: the current camera (world frame = the ground frame of the results).
        keypoints_px: (N, 12, 2) detected keypoints, full-image distorted pixels.
        scores: (N, 12) keypoint confidences in [0, 1]; below ``MIN_SCORE`` = missing.
        classes: N class names; unknown classes use the "car" template.
        boxes: (N, 4) detection boxes x1, y1, x2, y2 px (fallback and initialisation).
        heading_prior: optional (N,) headings (rad, NaN = unknown), e.g. from the track's
            velocity; without one several heading hypotheses are tried.
        templates: class templates (default: the built-in ones).

    Returns:
        A :class:`Localization`.
    """
    templates = templates or TEMPLATES
    kp_px = np.asarray(keypoints_px, dtype=np.float64)
    sc = np.asarray(scores, dtype=np.float64)
    bx = np.asarray(boxes, dtype=np.float64)
    n = len(classes)
    for name, arr, shape in (
        ("keypoints_px", kp_px, (n, 12, 2)), ("scores", sc, (n, 12)), ("boxes", bx, (n, 4))
    ):
        if arr.shape != shape:
            raise InputError(f"localize: {name} expected shape {shape}, got {arr.shape}")
    if n == 0:
        z = np.zeros(0)
        return Localization(np.zeros((0, 2)), z, z, z, z, np.zeros(0, dtype=bool))

    tpl = [templates.get(c) or templates["car"] for c in classes]
    kp3 = np.stack([t.keypoints for t in tpl])
    mid_y = np.array([(t.keypoints[4, 1] + t.keypoints[6, 1]) / 2 for t in tpl])
    w0 = np.where((sc >= MIN_SCORE) & np.all(np.isfinite(kp_px), axis=-1), sc, 0.0)
    good = np.count_nonzero(w0, axis=1) >= MIN_KEYPOINTS

    # Box fallback for everyone; overwritten by the template fit where it is possible.
    ground = box_ground_points(camera, bx)
    heading = np.zeros(n) if heading_prior is None else np.nan_to_num(heading_prior, nan=0.0)
    xy = ground.copy()
    # The box bottom touches the footprint's nearest edge: push the centre back by about a
    # quarter of length + width along the viewing direction.
    view = ground - camera.center[:2]
    view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-9)
    depth = np.array([(t.length_m + t.width_m) / 4 for t in tpl])
    xy = xy + view * depth[:, None]
    pos_std = np.full(n, 1.5)
    rmse = np.full(n, np.nan)
    scale = np.ones(n)
    used = np.zeros(n, dtype=bool)

    idx = np.flatnonzero(good & np.all(np.isfinite(ground), axis=1))
    if len(idx):
        prior = (
            np.full(n, np.nan) if heading_prior is None
            else np.asarray(heading_prior, dtype=np.float64).reshape(n)
        )
        hyps = np.linspace(-np.pi, np.pi, _YAW_HYPOTHESES, endpoint=False)
        # One start per vehicle with a heading prior, several without one.
        owner = np.concatenate(
            [[i] if np.isfinite(prior[i]) else [i] * len(hyps) for i in idx]
        ).astype(int)
        psi0 = np.concatenate([[prior[i]] if np.isfinite(prior[i]) else hyps for i in idx])
        rot = _rot(psi0)
        offset = np.einsum(
            "mij,mj->mi", rot, np.column_stack([np.zeros(len(owner)), mid_y[owner]])
        )
        p0 = np.column_stack([xy[owner] - offset, psi0, np.ones(len(owner))])
        # A few steps from every start pick each vehicle's basin; only the winner is
        # iterated to convergence (a third of the cost of iterating all starts).
        p, cost, _ = _gauss_newton(p0, kp3[owner], kp_px[owner], w0[owner], camera, 3)
        order = np.lexsort((cost, owner))
        first = order[np.r_[True, owner[order][1:] != owner[order][:-1]]]
        p, _, jtj = _gauss_newton(p[first], kp3[idx], kp_px[idx], w0[idx], camera)
        m = len(idx)
        rot = _rot(p[:, 2])
        centre = p[:, :2] + np.einsum(
            "mij,mj->mi", rot, np.column_stack([np.zeros(m), mid_y[idx] * p[:, 3]])
        )
        cov = np.linalg.inv(jtj) * KEYPOINT_NOISE_PX**2
        npts = np.count_nonzero(w0[idx], axis=1)
        res = _residuals(p, kp3[idx], kp_px[idx], (w0[idx] > 0).astype(float), camera)
        xy[idx] = centre
        heading[idx] = np.arctan2(np.sin(p[:, 2]), np.cos(p[:, 2]))
        scale[idx] = p[:, 3]
        pos_std[idx] = np.sqrt(np.maximum(cov[:, 0, 0] + cov[:, 1, 1], 0.0) / 2)
        rmse[idx] = np.sqrt(np.sum(res[:, :-1] ** 2, axis=1) / np.maximum(npts, 1))
        used[idx] = True
    return Localization(xy, heading, scale, pos_std, rmse, used)
