"""Start values for the joint fit when no camera is known yet (no Tsai, no cv2).

For a hypothesised focal length and tilt (roll 0) every visible keypoint's ray fixes its
ground position up to the unknown camera height ``h``: a ray cut with the plane at the
keypoint's template height ``z`` lands at ``(h − z) g`` with ``g = d_xy / −d_z``. Matching
the template's footprint to those points is then *linear* in ``h``, the vehicle's
``(cos yaw, sin yaw)`` and its position, so every (hypothesis, vehicle) pair is one small
linear solve. A hypothesis is scored by how well the template, placed with the median
height, reprojects onto all the vehicles (truncated squared error, so outlier keypoints
and odd vehicles cannot dominate). The best few hypotheses go on to the joint fit.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from calibration.selfcal.model import ground_poses, place_template, project_scene

FloatArray = NDArray[np.float64]


def grid_hypotheses(
    image_size: tuple[int, int], n_f: int = 28, tilt_deg: tuple[float, float, float] = (1, 60, 1.5)
) -> FloatArray:
    """(H, 2) (f px, tilt rad) pairs: f from 0.3 to 3 image widths (horizontal fields of
    view from 146° to 19°), tilt on a regular grid."""
    w = float(image_size[0])
    fs = np.geomspace(0.3 * w, 3.0 * w, n_f)
    tilts = np.radians(np.arange(*tilt_deg))
    ff, tt = np.meshgrid(fs, tilts, indexing="ij")
    return np.column_stack([ff.ravel(), tt.ravel()])


def _heights(g: FloatArray, z: FloatArray, m: FloatArray, w: FloatArray) -> FloatArray:
    """Per (hyp, obs) camera height from the linear similarity fit.

    Args (shapes ``(H, M, K, ·)``): g ground direction per unit height (…, 2),
    z template heights (…), m template footprint (…, 2), w weights (…).
    Unknowns ``[h, a, b, tx, ty]`` in ``h g − [a mx − b my, b mx + a my] − t = z g``.
    """
    shape = g.shape[:-1]
    A = np.zeros((*shape, 2, 5))
    A[..., 0, 0] = g[..., 0]
    A[..., 1, 0] = g[..., 1]
    A[..., 0, 1] = -m[..., 0]
    A[..., 0, 2] = m[..., 1]
    A[..., 1, 1] = -m[..., 1]
    A[..., 1, 2] = -m[..., 0]
    A[..., 0, 3] = -1.0
    A[..., 1, 4] = -1.0
    rhs = z[..., None] * g
    Aw = A * w[..., None, None]
    N = np.einsum("...kri,...krj->...ij", Aw, A)
    bvec = np.einsum("...kri,...kr->...i", Aw, rhs)
    N = N + 1e-9 * np.eye(5)
    try:
        sol = np.linalg.solve(N, bvec[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return np.full(shape[:-1], np.nan)
    return sol[..., 0]


def bootstrap_candidates(
    uv_u: FloatArray,
    weight: FloatArray,
    tmpl: FloatArray,
    image_size: tuple[int, int],
    cx: float,
    cy: float,
    *,
    n_best: int = 4,
    trunc_px: float = 12.0,
) -> list[tuple[float, float, float, float]]:
    """Best camera hypotheses ``(f, h, tilt, roll=0)`` for a handful of vehicles.

    Args:
        uv_u: (M, 12, 2) undistorted pixels; weight: (M, 12) (0 = unseen); tmpl: (M, 12, 3).
        trunc_px: error truncation of the score, px.
    Returns:
        Up to ``n_best`` hypotheses, best first, spread over the grid (neighbours of an
        already chosen hypothesis are skipped).
    """
    hyps = grid_hypotheses(image_size)
    f = hyps[:, 0][:, None, None]
    t = hyps[:, 1][:, None, None]
    # Rays for roll 0: camera coords (x, y, 1)/f → scene (x, y·(-s) + c, ...) via M(t)ᵀ.
    xc = (uv_u[None, ..., 0] - cx) / f
    yc = (uv_u[None, ..., 1] - cy) / f
    st, ct = np.sin(t), np.cos(t)
    dx = xc
    dy = -st * yc + ct
    dz = -ct * yc - st
    below = dz < -1e-6
    dzs = np.where(below, dz, -1.0)
    g = np.stack([dx / -dzs, dy / -dzs], axis=-1)
    w = np.where(below, weight[None], 0.0)
    rng = np.linalg.norm(g, axis=-1) + 1.0
    wf = w / (rng * rng)
    z = np.broadcast_to(tmpl[None, ..., 2], w.shape)
    m = np.broadcast_to(tmpl[None, ..., :2], (*w.shape, 2))
    h_obs = _heights(g, z, m, wf)  # (H, M)
    enough = np.count_nonzero(w > 0, axis=-1) >= 3
    h_obs = np.where(enough & (h_obs > 0.3) & (h_obs < 200), h_obs, np.nan)
    n_ok = np.count_nonzero(np.isfinite(h_obs), axis=1)
    h_med = np.full(len(hyps), np.nan)
    some = n_ok > 0
    h_med[some] = np.nanmedian(h_obs[some], axis=1)  # (H,)
    scores = np.full(len(hyps), np.inf)
    valid = np.isfinite(h_med)
    n_seen = max(float(np.count_nonzero(weight > 0)), 1.0)
    for idx in np.flatnonzero(valid):
        fh, th, hh = float(hyps[idx, 0]), float(hyps[idx, 1]), float(h_med[idx])
        poses = ground_poses(uv_u, weight, tmpl, fh, hh, th, 0.0, cx, cy)
        ok = np.all(np.isfinite(poses), axis=1)
        if not np.any(ok):
            continue
        pts = place_template(tmpl[ok], poses[ok], np.ones(int(ok.sum())))
        pred, depth = project_scene(pts, fh, hh, th, 0.0, cx, cy)
        e2 = np.sum((pred - uv_u[ok]) ** 2, axis=-1)
        e2 = np.where(depth > 0, np.minimum(e2, trunc_px**2), trunc_px**2)
        seen = weight[ok] > 0
        missing = n_seen - float(np.count_nonzero(seen))
        scores[idx] = (float(np.sum(e2[seen])) + missing * trunc_px**2) / n_seen
    order = np.argsort(scores)
    chosen: list[tuple[float, float, float, float]] = []
    picked: list[int] = []
    n_tilt = len(np.unique(hyps[:, 1]))
    for idx in order:
        if not np.isfinite(scores[idx]) or len(chosen) >= n_best:
            break
        fi, ti = divmod(int(idx), n_tilt)
        if any(
            abs(fi - pf) <= 2 and abs(ti - pt) <= 2
            for pf, pt in (divmod(p, n_tilt) for p in picked)
        ):
            continue
        picked.append(int(idx))
        chosen.append((float(hyps[idx, 0]), float(h_med[idx]), float(hyps[idx, 1]), 0.0))
    return chosen
