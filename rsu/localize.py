"""Localisation: each vehicle's ground position, heading and size from its keypoints.

For every vehicle the class template is fitted to the detected keypoints with the current
camera: unknowns are the ground position of the footprint centre (x, y), the heading ψ and
a size scale s (prior N(1, σ_s²), so that a small car is not placed farther away than a big
one). The fit runs on all vehicles of a frame at once:

1. a closed-form start: each keypoint's ray meets the horizontal plane at its template
   height, and a weighted 2-D Procrustes alignment of the template's footprint to those
   points gives (x, y, ψ) — labelled keypoints fix the heading, so no heading search;
2. an iteratively re-weighted (Cauchy) Gauss-Newton refinement with an analytic Jacobian,
   in undistorted pixel offsets (the keypoints are undistorted once), all vehicles in one
   batch. A vehicle without a heading prior, or whose closed-form heading is far from its
   prior, gets a second start (the reverse heading, resp. the prior) in the same batch;
   the lower robust cost wins.

Keypoint residuals are measured in units of an assumed keypoint noise that grows with the
box (networks err in proportion to the crop they see), so the robust threshold means the
same for a far car and a near bus. A heading prior (the track's) and optionally a position
prior enter as robust (Cauchy) terms: they hold a confused vehicle unless its keypoints
agree among themselves. (The edge pipeline passes no position prior: a prior from the
track's own filter feeds the filter's errors back into its measurements, which tripled the
speed error in the simulator.) A fit whose keypoints mostly disagree with it is rejected
and the vehicle falls back to the box's bottom-centre ray on the ground, as do vehicles
with too few usable keypoints.

Ground-frame conventions: metres in the camera's scene/world frame; ψ is the direction of
the vehicle's forward axis, counter-clockwise from +x (``atan2`` of the velocity), so the
vehicle→ground rotation maps forward (0, 1) to (cos ψ, sin ψ) and right (1, 0) to
(sin ψ, −cos ψ). Reported positions are the centre of the vehicle's footprint.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.camera import Camera
from calibration.templates import TEMPLATES, VehicleTemplate
from rsu.errors import InputError

FloatArray = NDArray[np.float64]

#: Keypoint scores (the network's probability that the keypoint is visible) below this mark
#: a hidden keypoint.
MIN_SCORE = 0.3
#: Weight of a hidden keypoint in the fit: the graph network places hidden keypoints from
#: the visible ones (occluded PCK@0.1 0.92 on held-out crops), and for a vehicle seen from
#: behind in a queue they are what spans its length and so fixes its depth. With true boxes
#: on the simulated intersection (30 s, true camera) weighting them 0 / 0.15 / 0.3 / 0.5 gave
#: position RMSE 0.586 / 0.536 / 0.516 / 0.502 m and speed MAE 1.05 / 0.98 / 0.98 / 1.04
#: km/h; with CenterNet boxes 0 → 0.3: 1.12 → 1.07 m, 2.39 → 2.21 km/h. 0: hidden = missing.
HIDDEN_WEIGHT = 0.3
#: Fewer usable visible (and, after the fit, agreeing) keypoints than this → box fallback.
MIN_KEYPOINTS = 4
#: A fit is kept only if at least this fraction of its usable keypoints agree with it.
MIN_INLIER_FRACTION = 0.5
#: Assumed keypoint noise: the larger of this floor (px) and a fraction of the box diagonal.
KEYPOINT_NOISE_PX = 1.5
KEYPOINT_NOISE_FRACTION = 0.02
#: Cauchy scale of the normalised residuals (in units of the keypoint noise); a keypoint
#: this far off counts half, one 3× farther a tenth.
CAUCHY_C = 2.5
#: Standard deviation of the size-scale prior (per-vehicle size spread within a class).
SCALE_PRIOR_STD = 0.05
#: Standard deviation of the heading prior (a track's velocity heading lags in turns), rad.
HEADING_PRIOR_STD = np.radians(15.0)
#: Keypoints this far outside their box (fraction of the box size) are not used: a network
#: that places a "visible" keypoint well off the vehicle it was shown is confused.
BOX_MARGIN = 0.15
_GN_STEPS = 4
#: A vehicle gets a second start at its heading prior when the closed-form heading is
#: farther than this from it, rad.
_RETRY_HEADING_RAD = np.radians(60.0)
#: Position-uncertainty summary of a box fallback, m.
FALLBACK_POS_STD = 1.5
#: A box fallback of known heading sits this share of the footprint's extent along the
#: viewing direction behind the bottom-centre's ground point. π/8 keeps the mean over
#: headings at the heading-free (L + W) / 4, below the geometric mean (L + W) / π but
#: unbiased on the simulated intersection's car and SUV box fixes (median 0.0-0.2 m
#: along the view: CenterNet's boxes of far vehicles reach below them); the geometric 1/2
#: (fixed true camera, CenterNet, 60 s of the intersection) put seed 0 at 1.15 m against
#: 0.94.
BOX_DEPTH_FACTOR = math.pi / 8
#: A top fix (:func:`box_top_fix`) is plausible where the body placed there reaches this
#: share of the way from the box's top to the bottom border, and is this many times as
#: wide in the picture as the box (the cut may hide the widest, nearest part).
TOP_FIX_REACH = 0.9
TOP_FIX_WIDTH = (0.6, 1.25)
#: :func:`hidden_feet` as the pipeline calls it counts a box's foot as on a nearer box's
#: top edge up to this share of the picture's height above it (CenterNet's box of a car's
#: part above a truck's roof, 130 m out, ended 1-5 px above the truck's box at 720 rows).
HIDDEN_FOOT_ABOVE_FRACTION = 0.007


@dataclass(frozen=True)
class Localization:
    """Ground fixes of N vehicles (parallel arrays).

    Attributes:
        xy: (N, 2) footprint centre on the ground, m.
        heading: (N,) forward-axis direction, rad, counter-clockwise from +x.
        scale: (N,) fitted size scale relative to the class template.
        pos_std: (N,) 1-σ position uncertainty, m (isotropic summary).
        rmse_px: (N,) reprojection RMSE of the keypoints that agree with the fit,
            undistorted px (NaN for box fixes).
        from_keypoints: (N,) True where the template fit was used, False for box fallback.
        cov: (N, 2, 2) position covariance, m² (None: isotropic ``pos_std²``). A fix from
            keypoints is much less certain along the viewing ray than across it; a ground
            filter given the matrix weights each direction by what it is worth.
        cost: (N,) robust cost of the template fit (half a χ² in keypoint-noise units,
            Cauchy-capped, plus the priors' terms), also where the fit was then rejected
            for too few agreeing keypoints; NaN where no fit was tried (too few keypoints);
            None: not kept. Fits of the same keypoints with different templates compare
            by it.
    """

    xy: FloatArray
    heading: FloatArray
    scale: FloatArray
    pos_std: FloatArray
    rmse_px: FloatArray
    from_keypoints: NDArray[np.bool_]
    cov: FloatArray | None = None
    cost: FloatArray | None = None

    def __post_init__(self) -> None:
        n = len(self.heading)
        expected = {
            "xy": (n, 2), "scale": (n,), "pos_std": (n,), "rmse_px": (n,),
            "from_keypoints": (n,),
        }
        if self.cov is not None:
            expected["cov"] = (n, 2, 2)
        if self.cost is not None:
            expected["cost"] = (n,)
        for name, shape in expected.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise InputError(f"Localization.{name}: expected shape {shape}, got {got}")

    def __len__(self) -> int:
        return len(self.heading)

    def take(self, rows: NDArray[np.intp]) -> Localization:
        """The fixes of ``rows`` alone."""
        return Localization(
            self.xy[rows], self.heading[rows], self.scale[rows], self.pos_std[rows],
            self.rmse_px[rows], self.from_keypoints[rows],
            None if self.cov is None else self.cov[rows],
            None if self.cost is None else self.cost[rows])


def _rot(psi: FloatArray) -> FloatArray:
    """(M, 2, 2) vehicle→ground rotations for headings ψ (M,)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([np.stack([s, c], -1), np.stack([-c, s], -1)], -2)


def _wrap(a: FloatArray) -> FloatArray:
    """Angles wrapped to (−π, π]."""
    return np.arctan2(np.sin(a), np.cos(a))


@dataclass
class _Problem:
    """The per-vehicle data of one batched fit (M vehicles, 12 keypoints each).

    Attributes:
        kp: (M, 12, 3) template keypoints relative to the footprint centre, m.
        obs: (M, 12, 2) observed undistorted pixel offsets (0 where unused).
        w0: (M, 12) keypoint weights (score; 0 = unused).
        sigma: (M,) keypoint noise, px.
        head: (M,) heading prior, rad (NaN = none).
        pos: (M, 2) position prior, m (NaN = none).
        pos_std: (M,) its σ, m.
    """

    kp: FloatArray
    obs: FloatArray
    w0: FloatArray
    sigma: FloatArray
    head: FloatArray
    pos: FloatArray
    pos_std: FloatArray

    def take(self, rows: NDArray[np.intp]) -> _Problem:
        return _Problem(*(getattr(self, f)[rows] for f in
                          ("kp", "obs", "w0", "sigma", "head", "pos", "pos_std")))


def _project(
    p: FloatArray, prob: _Problem, camera: Camera, jacobian: bool
) -> tuple[FloatArray, FloatArray | None]:
    """Normalised residuals (M, 12, 2) of params p (M, 4) = (x, y, ψ, s), and their
    Jacobian (M, 12, 2, 4) when asked (analytic: rotation, scale, pinhole).

    Written as a few batched matrix products: the per-call overhead of numpy, not the
    arithmetic, is what costs at a dozen vehicles.
    """
    m = len(p)
    c = np.cos(p[:, 2])[:, None]
    s = np.sin(p[:, 2])[:, None]
    sc = p[:, 3, None]
    xv, yv, zv = prob.kp[..., 0], prob.kp[..., 1], prob.kp[..., 2]
    # vehicle→ground rotation of _rot(ψ), unscaled: g = (xv sψ + yv cψ, −xv cψ + yv sψ)
    gx = xv * s + yv * c
    gy = -xv * c + yv * s
    world = np.stack([p[:, 0, None] + sc * gx, p[:, 1, None] + sc * gy, sc * zv], -1)
    cam = world @ camera.R.T + camera.T  # (M, 12, 3)
    # points at or behind the camera: keep them finite and let the weights drop them
    z = np.maximum(cam[..., 2], 1e-3)
    fz = camera.f / z / prob.sigma[:, None]
    uv = cam[..., :2] * fz[..., None]
    res = uv - prob.obs / prob.sigma[:, None, None]
    if not jacobian:
        return res, None
    # d(world)/dθ, θ = (x, y, ψ, s): (M, 12, 3, 4)
    dw = np.zeros((m, 12, 3, 4))
    dw[..., 0, 0] = 1.0
    dw[..., 1, 1] = 1.0
    dw[..., 0, 2] = -sc * gy
    dw[..., 1, 2] = sc * gx
    dw[..., 0, 3] = gx
    dw[..., 1, 3] = gy
    dw[..., 2, 3] = zv
    dcam = camera.R @ dw  # (M, 12, 3, 4)
    # pinhole: d(f X/Z)/dX_c = f/Z (1, 0, −X/Z), d(f Y/Z)/dX_c = f/Z (0, 1, −Y/Z)
    jac = (dcam[..., :2, :] - (cam[..., :2] / z[..., None])[..., None] * dcam[..., 2:3, :])
    jac *= fz[..., None, None]
    return res, jac


def _cauchy(r2: FloatArray) -> FloatArray:
    """IRLS weight ρ'(r)/r of the Cauchy loss for squared normalised residuals r²."""
    return 1.0 / (1.0 + r2 / CAUCHY_C**2)


def _cost(res: FloatArray, p: FloatArray, prob: _Problem) -> FloatArray:
    """(M,) robust cost: Cauchy keypoint and prior terms plus the Gaussian scale prior."""
    rho = 0.5 * CAUCHY_C**2 * np.log1p(np.sum(res**2, -1) / CAUCHY_C**2)
    cost = np.sum(prob.w0 * rho, axis=1) + 0.5 * ((p[:, 3] - 1.0) / SCALE_PRIOR_STD) ** 2
    for r2 in _prior_r2(p, prob):
        given = np.isfinite(r2)
        cost += np.where(given, 0.5 * CAUCHY_C**2 * np.log1p(
            np.where(given, r2, 0.0) / CAUCHY_C**2), 0.0)
    return cost


def _prior_r2(p: FloatArray, prob: _Problem) -> tuple[FloatArray, FloatArray]:
    """Squared normalised residuals of the heading and position priors (NaN = no prior)."""
    dh = _wrap(p[:, 2] - prob.head) / HEADING_PRIOR_STD
    dp = np.sum((p[:, :2] - prob.pos) ** 2, axis=1) / prob.pos_std**2
    return dh**2, dp


def _normal_equations(
    p: FloatArray, prob: _Problem, camera: Camera
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """IRLS normal equations at p (M, 4): information (M, 4, 4), gradient (M, 4) and the
    keypoint residuals (M, 12, 2) in noise units."""
    res, jac = _project(p, prob, camera, True)
    assert jac is not None
    w = prob.w0 * _cauchy(np.sum(res**2, -1))  # (M, 12)
    j2 = jac.reshape(len(p), 24, 4)
    jw = j2 * np.repeat(w, 2, axis=1)[..., None]
    info = jw.transpose(0, 2, 1) @ j2
    grad = (jw.transpose(0, 2, 1) @ res.reshape(len(p), 24, 1))[..., 0]
    info[:, 3, 3] += 1.0 / SCALE_PRIOR_STD**2
    grad[:, 3] += (p[:, 3] - 1.0) / SCALE_PRIOR_STD**2
    r2h, r2p = _prior_r2(p, prob)
    has_head = np.isfinite(r2h)
    if np.any(has_head):
        wh = np.where(has_head, _cauchy(np.where(has_head, r2h, 0.0)), 0.0)
        wh /= HEADING_PRIOR_STD**2
        info[:, 2, 2] += wh
        grad[:, 2] += wh * np.where(has_head, _wrap(p[:, 2] - prob.head), 0.0)
    has_pos = np.isfinite(r2p)
    if np.any(has_pos):
        wp = np.where(has_pos, _cauchy(np.where(has_pos, r2p, 0.0)), 0.0) / prob.pos_std**2
        info[:, 0, 0] += wp
        info[:, 1, 1] += wp
        grad[:, :2] += wp[:, None] * np.where(has_pos[:, None], p[:, :2] - prob.pos, 0.0)
    return info, grad, res


def _gauss_newton(
    p: FloatArray, prob: _Problem, camera: Camera, n_steps: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Batched IRLS Gauss-Newton from p (M, 4).

    Returns:
        params (M, 4), robust cost (M,), information matrices (M, 4, 4) at the result
        (units 1/m², 1/rad², 1 — the residuals are in noise units), and the final keypoint
        residuals (M, 12, 2) in noise units.
    """
    p = p.copy()
    eye = 1e-6 * np.eye(4)
    for _ in range(n_steps):
        info, grad, _res = _normal_equations(p, prob, camera)
        delta = -np.linalg.solve(info + eye, grad[..., None])[..., 0]
        delta[:, :2] = np.clip(delta[:, :2], -5.0, 5.0)
        delta[:, 2] = np.clip(delta[:, 2], -0.5, 0.5)
        delta[:, 3] = np.clip(delta[:, 3], -0.2, 0.2)
        p += delta
        p[:, 3] = np.clip(p[:, 3], 0.5, 2.0)
        if np.all(np.abs(delta[:, :3]) < 1e-4):
            break
    info, _grad, res = _normal_equations(p, prob, camera)
    return p, _cost(res, p, prob), info, res


def _procrustes(
    ground: FloatArray, tpl: FloatArray, w: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Weighted 2-D rigid alignment: heading ψ (M,) and centre (M, 2) mapping template
    footprint points ``tpl`` (M, 12, 2) onto ``ground`` (M, 12, 2) with weights w (M, 12)."""
    sw = np.maximum(w.sum(1, keepdims=True), 1e-12)
    gm = np.sum(ground * w[..., None], 1) / sw
    tm = np.sum(tpl * w[..., None], 1) / sw
    g = (ground[..., 0] - gm[:, 0, None]) + 1j * (ground[..., 1] - gm[:, 1, None])
    q = (tpl[..., 0] - tm[:, 0, None]) + 1j * (tpl[..., 1] - tm[:, 1, None])
    a = np.angle(np.sum(w * g * np.conj(q), axis=1))  # rotation template → ground
    psi = a + np.pi / 2  # _rot(ψ) is the rotation by ψ − π/2
    rot = _rot(psi)
    centre = gm - np.einsum("mij,mj->mi", rot, tm)
    return psi, centre


def _initial_pose(
    camera: Camera, uv: FloatArray, kp: FloatArray, w0: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Closed-form start: (ψ (M,), centre (M, 2)) from the keypoint rays met at their
    template heights, aligned by a twice re-weighted Procrustes fit."""
    m = len(uv)
    flat = np.where(w0[..., None] > 0, uv, camera.cx).reshape(-1, 2)
    d = camera.rays(flat).reshape(m, 12, 3)
    c = camera.center
    dz = d[..., 2]
    t = (kp[..., 2] - c[2]) / np.where(np.abs(dz) > 1e-9, dz, np.nan)
    ground = c[:2] + t[..., None] * d[..., :2]
    ok = (w0 > 0) & np.isfinite(t) & (t > 0)
    w = np.where(ok, w0, 0.0)
    ground = np.where(ok[..., None], ground, 0.0)
    psi, centre = _procrustes(ground, kp[..., :2], w)
    for _ in range(2):
        # down-weight points far from the current alignment (a wrong keypoint, or a high
        # one whose ray grazes its plane)
        fit = centre[:, None, :] + np.einsum("mij,mkj->mki", _rot(psi), kp[..., :2])
        dist = np.linalg.norm(fit - ground, axis=-1)
        # robust spread: the weighted mean distance (a median per vehicle costs more)
        spread = np.sum(w * dist, 1) / np.maximum(w.sum(1), 1e-12)
        scale = np.maximum(spread, 0.3)
        psi, centre = _procrustes(ground, kp[..., :2], w / (1.0 + (dist / scale[:, None]) ** 2))
    return psi, centre


#: Where a vehicle's box lies around the hull of its 12 keypoints (left, top, right,
#: bottom), as fractions of the hull's width or height: the box reaches the tyres' contact
#: below the wheel-centre keypoints. Medians over the simulator's fully visible vehicles.
HULL_TO_BOX = (0.025, 0.0, 0.02, 0.215)


def _area(boxes: FloatArray) -> FloatArray:
    return np.prod(np.clip(boxes[:, 2:] - boxes[:, :2], 0, None), axis=1)


def implied_box(keypoints_px: FloatArray) -> FloatArray:
    """(N, 4) the boxes x1, y1, x2, y2 px that N vehicles' keypoints (N, 12, 2) imply
    (their hull widened by ``HULL_TO_BOX``); NaN keypoints are ignored, a vehicle with
    fewer than 4 finite ones gets a NaN box.

    Re-cropping a vehicle on this box (a second keypoint pass) frames it the way the
    network was trained whatever the detector's box was: with the simulator-trained
    CenterNet's loose boxes that took the self-calibration's f error after 60 s from
    +8 % to +2 % (truth boxes: −0.2 to −0.8 %).
    """
    kp = np.asarray(keypoints_px, dtype=np.float64)
    if kp.ndim != 3 or kp.shape[1:] != (12, 2):
        raise InputError(f"implied_box: keypoints expected shape (N, 12, 2), got {kp.shape}")
    ok = np.all(np.isfinite(kp), axis=2)
    with np.errstate(invalid="ignore"):
        lo = np.where(ok[..., None], kp, np.inf).min(axis=1)
        hi = np.where(ok[..., None], kp, -np.inf).max(axis=1)
        w, h = hi[:, 0] - lo[:, 0], hi[:, 1] - lo[:, 1]
        el, et, er, eb = HULL_TO_BOX
        box = np.column_stack([lo[:, 0] - el * w, lo[:, 1] - et * h,
                               hi[:, 0] + er * w, hi[:, 1] + eb * h])
    box[ok.sum(axis=1) < 4] = np.nan
    return box


def _nearer(boxes: FloatArray, margin: float) -> NDArray[np.bool_]:
    """(N, N) [i, k] True where box k's bottom is lower in the image than box i's by more
    than ``margin`` of i's height: on a ground plane seen from above, k is nearer."""
    height = boxes[:, 3] - boxes[:, 1]
    nearer = boxes[None, :, 3] > boxes[:, None, 3] + margin * height[:, None]
    np.fill_diagonal(nearer, False)
    return nearer


def in_front_of(
    keypoints_px: FloatArray, boxes: FloatArray, margin: float = 0.05
) -> NDArray[np.bool_]:
    """(N, 12) True where keypoint j of road user i lies inside the box of another road
    user k that is nearer the camera: k's box bottom is lower in the image than i's by
    more than ``margin`` of i's box height (on a ground plane seen from above, the lower
    bottom edge is the nearer object). ``keypoints_px`` (N, 12, 2) may hold NaN rows
    (users without keypoints, which still occlude); ``boxes`` (N, 4) x1, y1, x2, y2 px.

    What it catches: a vehicle queued behind another one that hides its lower half. The
    network, shown a crop where the nearer car's wheels and lights sit where the hidden
    vehicle's would be, calls those visible and places them on the nearer car: the fit
    then puts the hidden vehicle a metre or two too near. Such a keypoint is better
    dropped than trusted.
    """
    kp = np.asarray(keypoints_px, dtype=np.float64)
    bx = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    if kp.shape != (len(bx), 12, 2):
        raise InputError(
            f"in_front_of: keypoints expected shape ({len(bx)}, 12, 2), got {kp.shape}")
    if not 0 <= margin < 1:
        raise InputError(f"in_front_of: margin must be in [0, 1), got {margin}")
    n = len(bx)
    if n < 2:
        return np.zeros((n, 12), bool)
    nearer = _nearer(bx, margin)
    x, y = kp[..., 0][:, None, :], kp[..., 1][:, None, :]  # (N, 1, 12)
    with np.errstate(invalid="ignore"):
        inside = ((x >= bx[None, :, 0, None]) & (x <= bx[None, :, 2, None])
                  & (y >= bx[None, :, 1, None]) & (y <= bx[None, :, 3, None]))  # [i, k, j]
    return np.any(inside & nearer[..., None], axis=1)


def hidden_feet(boxes: FloatArray, margin: float = 0.05,
                above_px: float = 0.0) -> NDArray[np.bool_]:
    """(N,) True where the bottom-centre of box i lies inside the box of another road user
    k nearer the camera (k's bottom lower in the image than i's by more than ``margin`` of
    i's box height, as in :func:`in_front_of`), or on its top edge (within ``margin`` of
    i's height, or ``above_px``, above it): i's wheels may be hidden behind k, and the
    bottom edge of i's box may be where k's outline begins, not where i meets the road. A
    box of the part of a vehicle above another's roof ends on that roof line, give or
    take the few pixels a detector's box edges are off (the pipeline passes 0.7 % of the
    picture's height, :data:`HIDDEN_FOOT_ABOVE_FRACTION`). ``boxes`` (N, 4) x1, y1, x2,
    y2 px.

    What it catches: a far car driving up behind a stopped truck. Its box shrinks to the
    part above the truck's roof, whose bottom edge hardly moves; the box fallback's ray
    through it met the road 10-15 m behind the car for seconds, at a speed of 2-3 m/s
    where the car did 8-10 (seed 1 of the demo, 130-145 m out).
    """
    bx = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    if not 0 <= margin < 1:
        raise InputError(f"hidden_feet: margin must be in [0, 1), got {margin}")
    if not (np.isfinite(above_px) and above_px >= 0):
        raise InputError(f"hidden_feet: above_px must be finite and >= 0, got {above_px}")
    n = len(bx)
    if n < 2:
        return np.zeros(n, bool)
    height = bx[:, 3] - bx[:, 1]
    u = (bx[:, 0] + bx[:, 2]) / 2
    v = bx[:, 3]
    nearer = _nearer(bx, margin)
    gap = np.maximum(margin * height, above_px)[:, None]
    inside = ((u[:, None] >= bx[None, :, 0]) & (u[:, None] <= bx[None, :, 2])
              & (v[:, None] >= bx[None, :, 1] - gap))
    return np.any(nearer & inside, axis=1)


def box_agreement(keypoints_px: FloatArray, boxes: FloatArray) -> FloatArray:
    """(N,) IoU of each detection box (N, 4) with the box its keypoints (N, 12, 2) imply.

    A quality signal for the keypoints that needs no labels: where the network found the
    vehicle the box frames, the two agree (simulator, PCK@0.1 of keypoints: 0.95 above
    0.7 against 0.49 below, with true boxes; 0.74-0.79 against 0.39-0.64 with the
    CenterNet's). A loose, shifted or cut box, or a vehicle hidden behind another, lowers
    it. A vehicle with fewer than 4 finite keypoints gets 0.
    """
    bx = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    kp = np.asarray(keypoints_px, dtype=np.float64)
    if kp.shape != (len(bx), 12, 2):
        raise InputError(
            f"box_agreement: keypoints expected shape ({len(bx)}, 12, 2), got {kp.shape}")
    implied = implied_box(kp)
    tl = np.maximum(implied[:, :2], bx[:, :2])
    br = np.minimum(implied[:, 2:], bx[:, 2:])
    with np.errstate(invalid="ignore"):
        inter = np.prod(np.clip(br - tl, 0, None), axis=1)
        iou = inter / (_area(implied) + _area(bx) - inter)
    return np.where(np.isfinite(iou), iou, 0.0)


def box_ground_points(camera: Camera, boxes: FloatArray) -> FloatArray:
    """(N, 2) ground points under the bottom-centre of boxes (N, 4) x1, y1, x2, y2 px."""
    bottom = np.column_stack([(boxes[:, 0] + boxes[:, 2]) / 2, boxes[:, 3]])
    return camera.intersect_plane(bottom, 0.0)[:, :2]


def _box_fix(
    camera: Camera, boxes: FloatArray, length: FloatArray, width: FloatArray,
    heading: FloatArray,
) -> FloatArray:
    """(N, 2) footprint centres from boxes (N, 4) px alone (the keypoint fallback).

    The box's bottom-centre ray meets the ground at the footprint's nearest edge, so the
    centre is pushed back along the viewing direction by :func:`_view_depth`. A bus
    standing broadside was pushed 3.8 m for its half-width of 1.3 m before the heading
    was used. Matching a cuboid of the track's heading to the box was tried and dropped:
    at long range it made the fixes jitter (highway speed error up by a third).
    """
    ground = box_ground_points(camera, boxes)
    view = _unit_view(camera, ground)
    return ground + view * _view_depth(view, length, width, heading)[:, None]


def box_top_fix(
    camera: Camera, boxes: FloatArray, length: FloatArray, width: FloatArray,
    height: FloatArray, heading: FloatArray, image_height: float,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Footprint centres (N, 2) from the top edge of boxes (N, 4) px whose bottom is out of
    the picture (cut by the image's bottom border, ``image_height`` px: a vehicle just
    below the camera), and (N,) whether the fix is plausible.

    The mirror of the box fallback: the top-centre's ray meets the plane at the vehicle's
    height (N,) m at the far top edge of its body, so the centre lies nearer the camera
    along the viewing direction by the same :func:`_view_depth`. On the simulated
    intersection with the true camera, CenterNet's boxes of cars stopped at the bottom
    edge (seed 1, 599 crops): the truth lay a median 1.87 m (10th-90th percentile
    1.39-2.29 m) nearer than the ray's point, against the 1.92 m that the depth gives a
    car seen along its axis.

    The height comes from the class, and a bus taken for a car meets the ray 1.5 m too
    low, metres too far. So a fix counts as plausible only where the body there, seen at
    its heading (without one: end-on, broadside or 30° or 60° between), would reach the
    bottom border as the box does (``TOP_FIX_REACH``) and be about as wide as the box
    (``TOP_FIX_WIDTH``).
    """
    bx = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    n = len(bx)
    dims = [np.asarray(v, dtype=np.float64).reshape(-1) for v in (length, width, height)]
    for name, v in zip(("length", "width", "height"), dims, strict=True):
        if v.shape != (n,):
            raise InputError(f"box_top_fix: {name} expected shape ({n},), got {v.shape}")
    length, width, height = dims
    head = np.asarray(heading, dtype=np.float64).reshape(-1)
    top = np.column_stack([(bx[:, 0] + bx[:, 2]) / 2, bx[:, 1]])
    # NaN where the ray does not come down to that height
    roof = camera.intersect_plane(top, height)[:, :2]
    view = _unit_view(camera, roof)
    centre = roof - view * _view_depth(view, length, width, head)[:, None]
    end_on = np.arctan2(view[:, 1], view[:, 0])
    box_w = bx[:, 2] - bx[:, 0]
    reach = bx[:, 1] + TOP_FIX_REACH * (float(image_height) - bx[:, 1])
    w_lo, w_hi = TOP_FIX_WIDTH
    ok = np.zeros(n, bool)
    for turn in np.radians([0.0, 30.0, 60.0, 90.0]):
        psi = np.where(np.isfinite(head), head, end_on + turn)
        u_lo, u_hi, v_hi = _projected_extent(camera, centre, length, width, height, psi)
        w = u_hi - u_lo
        ok |= (v_hi >= reach) & (box_w >= w_lo * w) & (box_w <= w_hi * w)
    ok &= np.isfinite(centre).all(axis=1)
    return centre, ok


def _projected_extent(
    camera: Camera, centre: FloatArray, length: FloatArray, width: FloatArray,
    height: FloatArray, heading: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Leftmost and rightmost column and lowest row (each (N,), px) of the image of N
    cuboids (footprint centre (N, 2), heading (N,)); NaN where the centre is."""
    n = len(centre)
    if n == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    a, b, z = np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [0.0, 1.0], indexing="ij")
    a, b, z = a.ravel(), b.ravel(), z.ravel()
    fwd = np.column_stack([np.cos(heading), np.sin(heading)])
    right = np.column_stack([np.sin(heading), -np.cos(heading)])
    xy = (centre[:, None, :] + (a[None, :, None] * length[:, None, None]) * fwd[:, None, :]
          + (b[None, :, None] * width[:, None, None]) * right[:, None, :])
    world = np.concatenate([xy, (z[None, :] * height[:, None])[..., None]], axis=-1)
    uv = camera.project(np.nan_to_num(world.reshape(-1, 3))).reshape(n, 8, 2)
    uv = np.where(np.isfinite(centre).all(axis=1)[:, None, None], uv, np.nan)
    return uv[..., 0].min(axis=1), uv[..., 0].max(axis=1), uv[..., 1].max(axis=1)


def _unit_view(camera: Camera, ground: FloatArray) -> FloatArray:
    """(N, 2) unit horizontal directions from the camera to ground points (N, 2)."""
    view = ground - camera.center[:2]
    return view / np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-9)


def _view_depth(
    view: FloatArray, length: FloatArray, width: FloatArray, heading: FloatArray
) -> FloatArray:
    """(N,) how far a box's edge ray lands from the footprint centre along the view: the
    footprint's extent along the viewing direction, L |cos φ| + W |sin φ| for the angle φ
    between the heading and the view, times ``BOX_DEPTH_FACTOR`` (π/8); without a heading
    (NaN) a quarter of length + width (the same mean over headings)."""
    h = np.asarray(heading, dtype=np.float64)
    along = np.abs(np.cos(h) * view[:, 0] + np.sin(h) * view[:, 1])
    across = np.sqrt(np.maximum(1.0 - along**2, 0.0))
    return np.where(np.isfinite(h), BOX_DEPTH_FACTOR * (length * along + width * across),
                    (length + width) / 4)


def localize(
    camera: Camera,
    keypoints_px: FloatArray,
    scores: FloatArray,
    classes: Sequence[str],
    boxes: FloatArray,
    *,
    heading_prior: FloatArray | None = None,
    position_prior: FloatArray | None = None,
    position_prior_std: FloatArray | None = None,
    templates: dict[str, VehicleTemplate] | None = None,
    hidden_weight: float = HIDDEN_WEIGHT,
) -> Localization:
    """Fit the class templates to N vehicles' keypoints.

    Args:
        camera: the current camera (world frame = the ground frame of the results).
        keypoints_px: (N, 12, 2) detected keypoints, full-image distorted pixels.
        scores: (N, 12) keypoint confidences in [0, 1] (probability of being visible);
            below ``MIN_SCORE`` a keypoint is hidden: it weighs ``hidden_weight`` in the fit
            (NaN coordinates: missing).
        classes: N class names; unknown classes use the "car" template.
        boxes: (N, 4) detection boxes x1, y1, x2, y2 px (fallback, sanity check of the
            keypoints and the keypoint noise scale).
        heading_prior: optional (N,) headings (rad, NaN = unknown), e.g. from the track;
            a robust prior of σ ``HEADING_PRIOR_STD`` and a start of the fit.
        position_prior: optional (N, 2) footprint centres, m (NaN rows = unknown), e.g. the
            track's predicted position; a robust prior of σ ``position_prior_std``.
        position_prior_std: (N,) σ of the position prior, m (required with it, > 0).
        templates: class templates (default: the built-in ones).
        hidden_weight: weight of a hidden keypoint in [0, 1] (:data:`HIDDEN_WEIGHT`; 0:
            hidden keypoints are not used). A fit still needs ``MIN_KEYPOINTS`` visible ones.

    Returns:
        A :class:`Localization`.
    """
    if not 0.0 <= hidden_weight <= 1.0:
        raise InputError(f"localize: hidden_weight must be in [0, 1], got {hidden_weight}")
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
    head = np.full(n, np.nan) if heading_prior is None else np.asarray(
        heading_prior, dtype=np.float64).reshape(-1)
    if head.shape != (n,):
        raise InputError(f"localize: heading_prior expected shape ({n},), got {head.shape}")
    pos = np.full((n, 2), np.nan)
    pos_sd = np.ones(n)
    if position_prior is not None:
        pos = np.array(position_prior, dtype=np.float64)
        if pos.shape != (n, 2):
            raise InputError(f"localize: position_prior expected shape ({n}, 2), got {pos.shape}")
        if position_prior_std is None:
            raise InputError("localize: position_prior needs position_prior_std")
        pos_sd = np.asarray(position_prior_std, dtype=np.float64).reshape(-1)
        if pos_sd.shape != (n,):
            raise InputError(
                f"localize: position_prior_std expected shape ({n},), got {pos_sd.shape}")
        given = np.all(np.isfinite(pos), axis=1)
        if np.any(given & ~(pos_sd > 0)):
            raise InputError("localize: position_prior_std must be > 0 where a prior is given")
        pos[~given] = np.nan
        pos_sd = np.where(given, pos_sd, 1.0)
    if n == 0:
        z = np.zeros(0)
        return Localization(np.zeros((0, 2)), z, z, z, z, np.zeros(0, dtype=bool),
                            np.zeros((0, 2, 2)), z)

    tpl = [templates.get(c) or templates["car"] for c in classes]
    kp3 = np.stack([t.keypoints for t in tpl]).astype(np.float64)
    mid_y = (kp3[:, 4, 1] + kp3[:, 6, 1]) / 2
    kpc = kp3.copy()
    kpc[..., 1] -= mid_y[:, None]  # template relative to the footprint centre
    length = np.array([t.length_m for t in tpl])
    width = np.array([t.width_m for t in tpl])

    bw = bx[:, 2] - bx[:, 0]
    bh = bx[:, 3] - bx[:, 1]
    inside = (
        (kp_px[..., 0] >= bx[:, 0, None] - BOX_MARGIN * bw[:, None])
        & (kp_px[..., 0] <= bx[:, 2, None] + BOX_MARGIN * bw[:, None])
        & (kp_px[..., 1] >= bx[:, 1, None] - BOX_MARGIN * bh[:, None])
        & (kp_px[..., 1] <= bx[:, 3, None] + BOX_MARGIN * bh[:, None])
    )
    finite = np.all(np.isfinite(kp_px), axis=-1)
    seen = (sc >= MIN_SCORE) & finite & inside
    good = np.count_nonzero(seen, axis=1) >= MIN_KEYPOINTS
    w0 = np.where(seen, sc, np.where(finite & inside, hidden_weight, 0.0))

    heading = head.copy()
    xy = np.full((n, 2), np.nan)
    pos_std = np.full(n, FALLBACK_POS_STD)
    rmse = np.full(n, np.nan)
    scale = np.ones(n)
    used = np.zeros(n, dtype=bool)
    cov_xy = np.zeros((n, 2, 2))
    fit_cost = np.full(n, np.nan)

    idx = np.flatnonzero(good)
    if len(idx):
        m = len(idx)
        obs_px = np.where(w0[idx, :, None] > 0, kp_px[idx], camera.cx)
        und = camera.undistort_pixels(obs_px.reshape(-1, 2)).reshape(m, 12, 2)
        # offsets from the principal point, x in units of f (the pinhole of _project)
        obs = np.stack([(und[..., 0] - camera.cx) / camera.sx, und[..., 1] - camera.cy], -1)
        sigma = np.maximum(KEYPOINT_NOISE_PX, KEYPOINT_NOISE_FRACTION * np.hypot(bw, bh))[idx]
        prob = _Problem(kpc[idx], obs, w0[idx], sigma, head[idx], pos[idx], pos_sd[idx])
        psi0, centre0 = _initial_pose(camera, kp_px[idx], kpc[idx], w0[idx])
        # One batch of starts: the closed-form pose for every vehicle, plus a second start
        # where that one is doubtful — the track's heading where the closed form is far
        # from it, the reverse heading where there is no track heading (against a network
        # that swapped front and back). The lower robust cost wins.
        prior_ok = np.isfinite(head[idx])
        far = prior_ok & (np.abs(_wrap(psi0 - head[idx])) > _RETRY_HEADING_RAD)
        extra = np.flatnonzero(far | ~prior_ok)
        alt = np.where(prior_ok[extra], head[idx[extra]], psi0[extra] + np.pi)
        owner = np.r_[np.arange(m), extra]
        p0 = np.column_stack([centre0[owner], np.r_[psi0, alt], np.ones(len(owner))])
        p, cost, info, res = _gauss_newton(p0, prob.take(owner), camera, _GN_STEPS)
        best = np.arange(m)
        if len(extra):
            second = np.arange(m, len(owner))
            better = cost[second] < cost[extra]
            best[extra[better]] = second[better]
        p, info, res, cost = p[best], info[best], res[best], cost[best]
        fit_cost[idx] = cost
        r2 = np.sum(res**2, -1)
        usable = prob.w0 > 0
        inlier = usable & (r2 < CAUCHY_C**2)
        n_in = np.count_nonzero(inlier, axis=1)
        n_use = np.count_nonzero(usable, axis=1)
        keep = (n_in >= MIN_KEYPOINTS) & (n_in >= MIN_INLIER_FRACTION * n_use)
        keep &= np.all(np.isfinite(p), axis=1)
        # noise-unit χ² per coordinate of the agreeing keypoints: > 1 means the keypoints
        # are worse than assumed, and the position is that much less certain
        chi = np.sum(np.where(inlier, r2, 0.0), 1) / np.maximum(2 * n_in - 4, 1)
        try:
            cov = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            cov = np.linalg.pinv(info)
        var_xy = np.maximum(cov[:, 0, 0] + cov[:, 1, 1], 0.0) / 2
        inflate = np.maximum(chi, 1.0) * n_use / np.maximum(n_in, 1)
        std = np.sqrt(var_xy * inflate)
        k_idx = idx[keep]
        xy[k_idx] = p[keep, :2]
        heading[k_idx] = _wrap(p[keep, 2])
        scale[k_idx] = p[keep, 3]
        pos_std[k_idx] = std[keep]
        cov_xy[k_idx] = cov[keep, :2, :2] * inflate[keep, None, None]
        px2 = np.where(inlier, r2, 0.0) * sigma[:, None] ** 2
        rmse[k_idx] = np.sqrt(np.sum(px2, 1) / np.maximum(n_in, 1))[keep]
        used[k_idx] = True

    fb = ~used
    if np.any(fb):
        xy[fb] = _box_fix(camera, bx[fb], length[fb], width[fb], head[fb])
        heading[fb] = np.nan_to_num(head[fb], nan=0.0)
    cov_xy[~used] = np.eye(2) * pos_std[~used, None, None] ** 2
    return Localization(xy, heading, scale, pos_std, rmse, used, cov_xy, fit_cost)


def class_fits(
    camera: Camera,
    keypoints_px: FloatArray,
    scores: FloatArray,
    boxes: FloatArray,
    candidates: Sequence[str],
    *,
    heading_prior: FloatArray | None = None,
    templates: dict[str, VehicleTemplate] | None = None,
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """(N, K) robust cost of fitting each of K candidate class templates to N vehicles'
    keypoints (one batched :func:`localize` of N·K fits; a vehicle with too few keypoints
    for any fit has NaN throughout), and (N, K) whether each fit was kept (enough of the
    keypoints agree with it). The costs of one vehicle are half χ² values of the same
    keypoints, so their differences are log-likelihood ratios of the classes' shapes: a
    far bus the class head calls a car keeps its roof high above long-spaced wheels,
    which no car template at any plausible scale reproduces."""
    n = len(np.asarray(keypoints_px))
    _, cost, kept = localize_with_class_fits(
        camera, keypoints_px, scores, None, boxes, np.arange(n), candidates,
        heading_prior=heading_prior, templates=templates)
    return cost, kept


def localize_with_class_fits(
    camera: Camera,
    keypoints_px: FloatArray,
    scores: FloatArray,
    classes: Sequence[str] | None,
    boxes: FloatArray,
    check: ArrayLike,
    candidates: Sequence[str],
    *,
    heading_prior: FloatArray | None = None,
    templates: dict[str, VehicleTemplate] | None = None,
) -> tuple[Localization, FloatArray, NDArray[np.bool_]]:
    """:func:`localize` of N vehicles with their own ``classes`` and, in the same batch,
    :func:`class_fits` of the rows ``check`` (C indices into the N) with every candidate.

    One batched fit costs little more than its rows' arithmetic: the edge pipeline's
    class checks, a separate batch of one or two vehicles, cost as much as the fits of
    every vehicle in the frame and made the frames that had them the slowest.

    Returns:
        The N vehicles' :class:`Localization` (``classes`` None: no own fits, an empty
        one), and the (C, K) costs and kept flags of :func:`class_fits`.
    """
    kp = np.asarray(keypoints_px, dtype=np.float64)
    rows_check = np.asarray(check, dtype=np.intp).reshape(-1)
    k = len(candidates)
    if k == 0:
        raise InputError("class fits: no candidate classes")
    n = 0 if classes is None else len(classes)
    if classes is not None and n != len(kp):
        raise InputError(f"localize: {n} classes for {len(kp)} vehicles")
    if len(rows_check) and (rows_check.min() < 0 or rows_check.max() >= len(kp)):
        raise InputError(f"class fits: check rows must index the {len(kp)} vehicles")
    rows = np.r_[np.arange(n), np.repeat(rows_check, k)].astype(np.intp)
    names = list(classes or []) + list(candidates) * len(rows_check)
    head = None if heading_prior is None else np.asarray(heading_prior, np.float64)[rows]
    loc = localize(camera, kp[rows], np.asarray(scores, np.float64)[rows], names,
                   np.asarray(boxes, np.float64)[rows], heading_prior=head, templates=templates)
    assert loc.cost is not None
    cost = loc.cost[n:].reshape(len(rows_check), k)
    kept = loc.from_keypoints[n:].reshape(len(rows_check), k)
    return loc.take(np.arange(n)), cost, kept

