"""Ground control points: the image ↔ ground-plane homography and cameras from clicked points.

The seed-003 path (Roy, Gaweesh et al., "CCTV trajectory estimation"): a user clicks ≥ 4
image points whose ground coordinates are known (surveyed metres, or latitude/longitude from
an aerial image, converted through :mod:`calibration.geo`). From these:

* :func:`fit_ground_homography` — normalised DLT (Hartley 1997), a deterministic RANSAC
  (MSAC scoring, seeded), and Levenberg–Marquardt refinement of the inliers' reprojection
  error in pixels. The result, :class:`GroundHomography`, maps pixels ↔ ground metres
  (vectorised; pixels above the horizon map to NaN).
* :func:`focal_from_homography` / :func:`camera_from_homography` — a full
  :class:`~calibration.camera.Camera` from a ground homography, given the principal point and
  either f or nothing (f then follows from the orthonormality of the rotation's first two
  columns, Zhang 2000 with a one-parameter K); :func:`camera_from_ground_points` does it all
  and refines the camera on the inliers.
* :func:`calibrate_camera_dlt` — a full camera from ≥ 6 non-coplanar 3-D points: DLT of the
  3×4 projection matrix, RQ decomposition into K, R, T, then nonlinear refinement.
* :func:`grid_search_pixels_per_metre` and :func:`percent_errors` — the seed's scale check:
  a grid search (from 1.0 px/m in 0.1 steps) for the pixels-per-metre ratio minimising the
  mean absolute error of known distances, and its Table 1 percentage error
  ``(observed − true) / true × 100``; :func:`distance_check` measures known distances through
  a fitted homography.

Convention: a ground homography ``H`` maps ground points ``(X, Y, 1)`` (metres, plane Z = 0)
to *undistorted* pixels, like :meth:`Camera.ground_homography`, and is oriented so that the
third coordinate ``w`` (the depth up to a positive factor) is positive for ground points in
front of the camera. Distorted pixels should go through ``Camera.undistort_pixels`` first.
"""

from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import rq
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.camera import Camera, as_points, orthonormalize
from calibration.errors import CalibrationError

if TYPE_CHECKING:  # geo.py needs pyproj; this module stays numpy/scipy-only at import
    from calibration.geo import GeoReference

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Relative size of the second singular value of centred points below which they count as
#: collinear (and of the third for 3-D points as coplanar). Points clicked along one road
#: edge sit far above this; a real spread of ground points is of order 0.1-1.
_COLLINEAR_TOL = 1e-6
_COPLANAR_TOL = 1e-6
#: Minimal RANSAC samples with a triangle thinner than this (area over squared longest side)
#: are skipped: they give wildly wrong homographies that only waste scoring time.
_THIN_TRIANGLE = 1e-3
#: Pixels this close to the horizon (relative |w|) are treated as on it.
_HORIZON_EPS = 1e-12


# --------------------------------------------------------------------------------------
# input checks and small helpers
# --------------------------------------------------------------------------------------
def _check_pairs(
    image_uv: ArrayLike, world: ArrayLike, dim: int, world_name: str, minimum: int
) -> tuple[FloatArray, FloatArray]:
    uv = as_points(image_uv, 2, "image points")
    xw = as_points(world, dim, world_name)
    if len(uv) != len(xw):
        raise CalibrationError(
            f"image points and {world_name}: need the same number of points, got {len(uv)} "
            f"and {len(xw)}"
        )
    if len(uv) < minimum:
        raise CalibrationError(f"{world_name}: need at least {minimum} points, got {len(uv)}")
    if not np.all(np.isfinite(uv)):
        raise CalibrationError("image points: contain NaN or infinite values")
    if not np.all(np.isfinite(xw)):
        raise CalibrationError(f"{world_name}: contain NaN or infinite values")
    return uv, xw


def _spread(points: FloatArray) -> FloatArray:
    """Singular values of the centred points, largest first, divided by the largest."""
    s = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return s / s[0] if s[0] > 0 else np.zeros_like(s)


def _check_not_collinear(points: FloatArray, name: str) -> None:
    s = _spread(points)
    if s[0] == 0.0:
        raise CalibrationError(f"{name}: all points coincide")
    if s[1] < _COLLINEAR_TOL:
        raise CalibrationError(f"{name}: points are collinear; a homography needs a 2-D spread")


def normalizing_transform(points: ArrayLike) -> FloatArray:
    """Hartley normalisation of (N, d) points: a (d+1, d+1) similarity moving the centroid to
    the origin and scaling the mean distance from it to √d."""
    p = np.asarray(points, dtype=np.float64)
    d = p.shape[1]
    c = p.mean(axis=0)
    mean_dist = float(np.mean(np.linalg.norm(p - c, axis=1)))
    s = math.sqrt(d) / mean_dist if mean_dist > 0 else 1.0
    t = np.eye(d + 1)
    t[:d, :d] *= s
    t[:d, d] = -s * c
    return t


def _homogeneous(p: FloatArray) -> FloatArray:
    return np.column_stack([p, np.ones(len(p))])


def _apply(h: FloatArray, p: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Projective map of (N, 2) points: (mapped (N, 2), third coordinate w (N,))."""
    q = _homogeneous(p) @ h.T
    w = q[:, 2]
    safe = np.where(np.abs(w) > 0, w, np.nan)
    return q[:, :2] / safe[:, None], w


# --------------------------------------------------------------------------------------
# DLT
# --------------------------------------------------------------------------------------
def _dlt_normalized(src: FloatArray, dst: FloatArray) -> tuple[FloatArray, float]:
    """DLT of already-normalised points; returns (H (3, 3) with ‖H‖ = 1, null-space gap).

    The gap is σ₈/σ₇ of the design matrix — near 1 when the solution is not unique.
    """
    n = len(src)
    x, y = src[:, 0], src[:, 1]
    u, v = dst[:, 0], dst[:, 1]
    zeros, ones = np.zeros(n), np.ones(n)
    a = np.empty((2 * n, 9))
    a[0::2] = np.column_stack([-x, -y, -ones, zeros, zeros, zeros, u * x, u * y, u])
    a[1::2] = np.column_stack([zeros, zeros, zeros, -x, -y, -ones, v * x, v * y, v])
    _, s, vt = np.linalg.svd(a)
    h = vt[-1].reshape(3, 3)
    # With 4 points the last singular value is absent (8 rows): then σ₈ of a 9-column
    # matrix is 0 by construction and the gap is σ₇'s size relative to σ₁.
    smallest = s[8] if len(s) > 8 else 0.0
    gap = smallest / s[7] if s[7] > 0 else 1.0
    if s[7] < 1e-10 * s[0]:
        gap = 1.0
    return h, float(gap)


def dlt_homography(src: ArrayLike, dst: ArrayLike) -> FloatArray:
    """Normalised DLT homography mapping ``src`` (N, 2) to ``dst`` (N, 2), N ≥ 4.

    Returns:
        (3, 3) H with ``dst ~ H · (src, 1)``, scaled to unit Frobenius norm (sign arbitrary).

    Raises:
        CalibrationError: fewer than 4 points, NaN, collinear points, or a configuration
            that does not fix a unique homography.
    """
    dst_, src_ = _check_pairs(dst, src, 2, "source points", 4)
    _check_not_collinear(src_, "source points")
    _check_not_collinear(dst_, "destination points")
    ts, td = normalizing_transform(src_), normalizing_transform(dst_)
    hn, gap = _dlt_normalized(_homogeneous(src_) @ ts.T[:, :2], _homogeneous(dst_) @ td.T[:, :2])
    if gap > 0.5:
        raise CalibrationError("points do not determine a unique homography (degenerate layout)")
    h = np.linalg.solve(td, hn @ ts)
    return h / np.linalg.norm(h)


def _orient(h: FloatArray, ground: FloatArray) -> FloatArray:
    """Flip the sign of ``h`` so that most ``ground`` points have positive depth w."""
    w = _homogeneous(ground) @ h[2]
    return -h if np.sum(np.sign(w)) < 0 else h


# --------------------------------------------------------------------------------------
# pixel ↔ ground mapping
# --------------------------------------------------------------------------------------
def ground_to_image(h: ArrayLike, ground_xy: ArrayLike) -> FloatArray:
    """(N, 2) ground points (m) → (N, 2) undistorted pixels through an oriented homography.

    Rows are NaN for points at or behind the camera (w ≤ 0).
    """
    hm = np.asarray(h, dtype=np.float64)
    xy = as_points(ground_xy, 2, "ground points")
    uv, w = _apply(hm, xy)
    scale = np.linalg.norm(hm[2]) * (1.0 + np.linalg.norm(xy, axis=1))
    uv[~(w > _HORIZON_EPS * scale)] = np.nan
    return uv


def image_to_ground(h: ArrayLike, image_uv: ArrayLike) -> FloatArray:
    """(N, 2) undistorted pixels → (N, 2) ground points (m) through an oriented homography.

    Rows are NaN for pixels on or above the horizon: their rays never meet the ground in
    front of the camera. (Inverting gives q = H⁻¹(u, v, 1); the ground point is q₁₂/q₃ and
    its depth is 1/q₃, so the pixel sees the ground iff q₃ > 0.)
    """
    hm = np.asarray(h, dtype=np.float64)
    uv = as_points(image_uv, 2, "image points")
    hinv = np.linalg.inv(hm)
    q = _homogeneous(uv) @ hinv.T
    xy = q[:, :2] / np.where(q[:, 2] != 0, q[:, 2], np.nan)[:, None]
    xy[~(q[:, 2] > _HORIZON_EPS * np.linalg.norm(q, axis=1))] = np.nan
    return xy


def reprojection_errors(h: ArrayLike, image_uv: ArrayLike, ground_xy: ArrayLike) -> FloatArray:
    """(N,) pixel distances between ``image_uv`` and the ground points mapped through ``h``
    (inf for points the homography puts behind the camera)."""
    uv = as_points(image_uv, 2, "image points")
    pred = ground_to_image(h, ground_xy)
    err = np.linalg.norm(pred - uv, axis=1)
    return np.where(np.isfinite(err), err, np.inf)


@dataclass(frozen=True)
class GroundHomography:
    """A fitted image ↔ ground-plane homography.

    Attributes:
        H: (3, 3) ground (X, Y, 1) metres → undistorted pixels, unit norm, oriented so that
            the depth w is positive in front of the camera.
        inliers: (N,) bool, the control points RANSAC kept.
        errors_px: (N,) reprojection error of every control point, px.
        rmse_px: RMS reprojection error over the inliers, px.
    """

    H: FloatArray
    inliers: BoolArray
    errors_px: FloatArray
    rmse_px: float

    def __post_init__(self) -> None:
        h = np.array(self.H, dtype=np.float64)
        if h.shape != (3, 3) or not np.all(np.isfinite(h)):
            raise CalibrationError(f"H: expected a finite (3, 3) matrix, got shape {h.shape}")
        h.setflags(write=False)
        object.__setattr__(self, "H", h)
        for name in ("inliers", "errors_px"):
            arr = np.array(getattr(self, name))
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_inliers(self) -> int:
        return int(np.sum(self.inliers))

    def image_to_ground(self, image_uv: ArrayLike) -> FloatArray:
        """(N, 2) undistorted pixels → (N, 2) ground metres; NaN above the horizon."""
        return image_to_ground(self.H, image_uv)

    def ground_to_image(self, ground_xy: ArrayLike) -> FloatArray:
        """(N, 2) ground metres → (N, 2) undistorted pixels; NaN behind the camera."""
        return ground_to_image(self.H, ground_xy)

    def horizon(self) -> FloatArray:
        """(3,) image line ``l`` (``l · (u, v, 1) = 0``) of the ground's vanishing points,
        oriented so that ``l · (u, v, 1) > 0`` for pixels that see the ground."""
        # A pixel p sees the ground iff (H⁻¹ p)₃ > 0: the line is H⁻¹'s third row.
        line = np.linalg.inv(self.H)[2]
        return line / np.linalg.norm(line[:2])

    def bev_matrix(self, pixels_per_metre: float, x_min: float, y_max: float) -> FloatArray:
        """(3, 3) image pixels → bird's-eye-view pixels (seed 003's BEV transformation).

        The BEV image has its origin at ground (x_min, y_max), u growing with x and v growing
        with −y (north-up for a scene whose y points away from the camera), at
        ``pixels_per_metre``. Feed it to an image warper (e.g. cv2.warpPerspective).
        """
        if not pixels_per_metre > 0:
            raise CalibrationError(f"pixels_per_metre: must be positive, got {pixels_per_metre}")
        k = pixels_per_metre
        ground_to_bev = np.array([[k, 0.0, -k * x_min], [0.0, -k, k * y_max], [0.0, 0.0, 1.0]])
        return ground_to_bev @ np.linalg.inv(self.H)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict: H, inliers, errors_px, rmse_px."""
        return {
            "H": self.H.tolist(),
            "inliers": [bool(v) for v in self.inliers],
            "errors_px": [float(v) if np.isfinite(v) else None for v in self.errors_px],
            "rmse_px": float(self.rmse_px),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GroundHomography:
        """Inverse of :meth:`to_dict`; a missing or malformed field raises CalibrationError."""
        try:
            h = np.asarray(d["H"], dtype=np.float64)
            inl = np.asarray(d.get("inliers", []), dtype=bool)
            err = np.asarray(
                [np.inf if v is None else v for v in d.get("errors_px", [])], dtype=np.float64
            )
            return cls(H=h, inliers=inl, errors_px=err, rmse_px=float(d.get("rmse_px", 0.0)))
        except KeyError as exc:
            raise CalibrationError(f"homography: missing field {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"homography: malformed field: {exc}") from exc


# --------------------------------------------------------------------------------------
# RANSAC + refinement
# --------------------------------------------------------------------------------------
def _thin(points: FloatArray) -> bool:
    """True when some triple of the 4 points (normalised coordinates) is nearly collinear."""
    for i, j, k in itertools.combinations(range(4), 3):
        a, b, c = points[i], points[j], points[k]
        area2 = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
        longest = max(np.sum((b - a) ** 2), np.sum((c - a) ** 2), np.sum((c - b) ** 2))
        if longest == 0 or area2 < _THIN_TRIANGLE * longest:
            return True
    return False


def _ransac_iterations(inlier_ratio: float, confidence: float, sample: int) -> float:
    if inlier_ratio >= 1.0:
        return 0.0
    if inlier_ratio <= 0.0:
        return math.inf
    return math.log(1.0 - confidence) / math.log(1.0 - inlier_ratio**sample)


def _refine_homography(h: FloatArray, image_uv: FloatArray, ground_xy: FloatArray) -> FloatArray:
    """Levenberg–Marquardt on the pixel reprojection error of the given correspondences.

    Works on the normalised homography and moves it only in the 8-dimensional tangent space
    orthogonal to itself (the 9th direction is the free overall scale), so the problem is
    well-posed and well-conditioned for any pose, including H₃₃ = 0.
    """
    ti, tg = normalizing_transform(image_uv), normalizing_transform(ground_xy)
    hn = ti @ h @ np.linalg.inv(tg)
    hn = hn / np.linalg.norm(hn)
    # Basis of the vectors orthogonal to vec(hn).
    basis = np.linalg.svd(hn.reshape(1, 9))[2][1:].T  # (9, 8)
    ti_inv = np.linalg.inv(ti)

    def model(delta: FloatArray) -> FloatArray:
        hd = hn + (basis @ delta).reshape(3, 3)
        return ti_inv @ hd @ tg

    def residuals(delta: FloatArray) -> FloatArray:
        pred, _ = _apply(model(delta), ground_xy)
        r = (pred - image_uv).ravel()
        return np.where(np.isfinite(r), r, 1e6)

    if 2 * len(image_uv) < 8:
        return h
    sol = least_squares(residuals, np.zeros(8), method="lm", xtol=1e-12, ftol=1e-12)
    hr = model(sol.x)
    hr = hr / np.linalg.norm(hr)
    return _orient(hr, ground_xy)


def fit_ground_homography(
    image_uv: ArrayLike,
    ground_xy: ArrayLike,
    *,
    ransac_threshold_px: float = 3.0,
    confidence: float = 0.999,
    max_iterations: int = 2000,
    seed: int = 0,
    min_inliers: int | None = None,
    refine: bool = True,
) -> GroundHomography:
    """Ground homography from ≥ 4 clicked control points, robust to blunders.

    Args:
        image_uv: (N, 2) undistorted pixel positions of the control points.
        ground_xy: (N, 2) their ground coordinates, metres (a right-handed x, y with z up
            puts the camera above the ground in :func:`camera_from_homography`).
        ransac_threshold_px: reprojection error (px) below which a point is an inlier.
        confidence: probability of drawing at least one all-inlier sample; sets the adaptive
            number of RANSAC iterations.
        max_iterations: cap on RANSAC samples.
        seed: seed of the sampler — the same input always gives the same result.
        min_inliers: fewest inliers accepted; default ``max(4, ceil(N / 2))`` (a majority
            must agree — with exactly 4 inliers nothing checks them).
        refine: refine the inliers' reprojection error with Levenberg–Marquardt.

    Returns:
        The fitted :class:`GroundHomography`.

    Raises:
        CalibrationError: fewer than 4 points, mismatched shapes, NaN, collinear points, no
            non-degenerate sample, or fewer inliers than ``min_inliers``.
    """
    uv, xy = _check_pairs(image_uv, ground_xy, 2, "ground points", 4)
    _check_not_collinear(xy, "ground points")
    _check_not_collinear(uv, "image points")
    if not ransac_threshold_px > 0:
        raise CalibrationError(f"ransac_threshold_px: must be positive, got {ransac_threshold_px}")
    if not 0.0 < confidence < 1.0:
        raise CalibrationError(f"confidence: must be in (0, 1), got {confidence}")
    if max_iterations < 1:
        raise CalibrationError(f"max_iterations: must be at least 1, got {max_iterations}")
    n = len(uv)
    need = max(4, math.ceil(n / 2)) if min_inliers is None else max(4, int(min_inliers))

    ti, tg = normalizing_transform(uv), normalizing_transform(xy)
    uv_n = _homogeneous(uv) @ ti.T[:, :2]
    xy_n = _homogeneous(xy) @ tg.T[:, :2]
    ti_inv = np.linalg.inv(ti)
    thr2 = ransac_threshold_px**2

    def denormalize(hn: FloatArray) -> FloatArray:
        h = ti_inv @ hn @ tg
        return h / np.linalg.norm(h)

    best_h: FloatArray | None = None
    best_score = math.inf
    if n == 4:
        hn, gap = _dlt_normalized(xy_n, uv_n)
        if gap > 0.5 or _thin(xy_n) or _thin(uv_n):
            raise CalibrationError("ground points: three of the four points are (nearly) collinear")
        best_h = _orient(denormalize(hn), xy)
    else:
        rng = np.random.default_rng(seed)
        limit = float(max_iterations)
        it = 0
        while it < min(limit, max_iterations):
            it += 1
            idx = rng.choice(n, size=4, replace=False)
            if _thin(xy_n[idx]) or _thin(uv_n[idx]):
                continue
            hn, gap = _dlt_normalized(xy_n[idx], uv_n[idx])
            if gap > 0.5:
                continue
            h = denormalize(hn)
            w = _homogeneous(xy[idx]) @ h[2]
            if not (np.all(w > 0) or np.all(w < 0)):
                continue  # the sample straddles the horizon: no real camera sees it so
            h = -h if w[0] < 0 else h
            err = reprojection_errors(h, uv, xy)
            score = float(np.sum(np.minimum(err**2, thr2)))  # MSAC: truncated squares
            if score < best_score:
                best_score, best_h = score, h
                ratio = float(np.mean(err**2 < thr2))
                limit = _ransac_iterations(ratio, confidence, 4)
        if best_h is None:
            raise CalibrationError(
                "ground points: every RANSAC sample was degenerate (points nearly collinear)"
            )

    h = best_h
    inliers = reprojection_errors(h, uv, xy) ** 2 < thr2
    # Re-fit on the inliers until the set stops changing (usually once or twice).
    for _ in range(5):
        if inliers.sum() < 4:
            break
        try:
            h_new = _orient(dlt_homography(xy[inliers], uv[inliers]), xy[inliers])
        except CalibrationError:
            break
        if refine:
            h_new = _refine_homography(h_new, uv[inliers], xy[inliers])
        new_inliers = reprojection_errors(h_new, uv, xy) ** 2 < thr2
        h = h_new
        if np.array_equal(new_inliers, inliers):
            break
        if new_inliers.sum() < 4:
            break
        inliers = new_inliers
    errors = reprojection_errors(h, uv, xy)
    inliers = errors**2 < thr2
    if inliers.sum() < need:
        raise CalibrationError(
            f"ground points: only {int(inliers.sum())} of {n} points agree within "
            f"{ransac_threshold_px} px; need at least {need} (check the clicks or raise "
            "ransac_threshold_px)"
        )
    rmse = float(np.sqrt(np.mean(errors[inliers] ** 2)))
    logger.debug("ground homography: %d/%d inliers, rmse %.3f px", inliers.sum(), n, rmse)
    return GroundHomography(H=h, inliers=inliers, errors_px=errors, rmse_px=rmse)


def fit_ground_homography_latlon(
    image_uv: ArrayLike,
    latlon: ArrayLike,
    reference: GeoReference | None = None,
    **kwargs: Any,
) -> tuple[GroundHomography, GeoReference]:
    """:func:`fit_ground_homography` for control points given as WGS84 latitude/longitude.

    Args:
        image_uv: (N, 2) undistorted pixels.
        latlon: (N, 2) latitude, longitude in degrees.
        reference: the scene frame to express the ground in; by default the local tangent
            plane (x east, y north) at the control points' mean position.
        **kwargs: passed to :func:`fit_ground_homography`.

    Returns:
        (homography in that scene frame, the reference used).
    """
    from calibration.geo import GeoReference, mean_position

    if reference is None:
        lat0, lon0 = mean_position(latlon)
        reference = GeoReference(lat0=lat0, lon0=lon0)
    xy = reference.to_scene(latlon)
    if xy.shape[1] != 2:
        raise CalibrationError(f"latlon: expected shape (N, 2), got {np.shape(latlon)}")
    return fit_ground_homography(image_uv, xy, **kwargs), reference


# --------------------------------------------------------------------------------------
# cameras from a ground homography
# --------------------------------------------------------------------------------------
def _homography_matrix(h: ArrayLike | GroundHomography) -> FloatArray:
    hm = h.H if isinstance(h, GroundHomography) else np.asarray(h, dtype=np.float64)
    if hm.shape != (3, 3) or not np.all(np.isfinite(hm)):
        raise CalibrationError(f"H: expected a finite (3, 3) matrix, got shape {hm.shape}")
    return hm


def focal_from_homography(h: ArrayLike | GroundHomography, cx: float, cy: float) -> float:
    """Focal length (px) from a ground homography, a known principal point and zero skew.

    With ``K = diag(f, f, 1)`` after moving the principal point to the origin, the columns
    h₁, h₂ of ``H ∝ K [r₁ r₂ t]`` satisfy r₁ · r₂ = 0 and |r₁| = |r₂|::

        (h₁ₓh₂ₓ + h₁ᵧh₂ᵧ)/f² + h₁_z h₂_z = 0
        (|h₁ₓᵧ|² − |h₂ₓᵧ|²)/f² + h₁_z² − h₂_z² = 0

    solved together in least squares for 1/f².

    Raises:
        CalibrationError: the constraints do not fix f — the ground plane is (nearly)
            parallel to the image plane (camera looking straight down), or the homography
            is inconsistent with any real f.
    """
    hm = _homography_matrix(h)
    shift = np.array([[1.0, 0.0, -cx], [0.0, 1.0, -cy], [0.0, 0.0, 1.0]])
    hc = shift @ hm
    hc = hc / np.linalg.norm(hc)
    h1, h2 = hc[:, 0], hc[:, 1]
    a = np.array([h1[0] * h2[0] + h1[1] * h2[1], h1[0] ** 2 + h1[1] ** 2 - h2[0] ** 2 - h2[1] ** 2])
    b = np.array([h1[2] * h2[2], h1[2] ** 2 - h2[2] ** 2])
    denom = float(a @ a)
    inv_f2 = -float(a @ b) / denom if denom > 0 else math.nan
    if not (math.isfinite(inv_f2) and inv_f2 > 0):
        raise CalibrationError(
            "homography: the focal length is not determined (ground plane parallel to the "
            "image plane, or the homography is not a camera's); give f explicitly"
        )
    f = 1.0 / math.sqrt(inv_f2)
    # Observability: for a camera-made H, (h₁_z² + h₂_z²) f² / (|h₁ₓᵧ|² + |h₂ₓᵧ|²) equals
    # sin²θ / (1 + cos²θ), θ the angle between the optical axis and the ground normal. Near
    # θ = 0 f is unobservable; 2° is where a 0.1 % homography error already moves f by ~10 %.
    obs = (h1[2] ** 2 + h2[2] ** 2) * f**2 / (h1[0] ** 2 + h1[1] ** 2 + h2[0] ** 2 + h2[1] ** 2)
    if obs < math.sin(math.radians(2.0)) ** 2 / 2.0:
        raise CalibrationError(
            "homography: the camera looks (nearly) straight down on the ground plane, so f "
            "is not observable from it; give f explicitly"
        )
    return f


def camera_from_homography(
    h: ArrayLike | GroundHomography,
    *,
    cx: float,
    cy: float,
    f: float | None = None,
    image_size: tuple[int, int] | None = None,
) -> Camera:
    """Decompose an oriented ground homography into a :class:`Camera` (k1 = 0, sx = 1).

    ``K⁻¹ H = λ [r₁ r₂ t]``: λ from the mean length of the first two columns, r₃ = r₁ × r₂,
    R the nearest rotation to [r₁ r₂ r₃]. ``f`` defaults to :func:`focal_from_homography`.
    """
    hm = _homography_matrix(h)
    if f is None:
        f = focal_from_homography(hm, cx, cy)
    if not (math.isfinite(f) and f > 0):
        raise CalibrationError(f"f: must be positive and finite, got {f}")
    k = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    a = np.linalg.solve(k, hm)
    lam = 2.0 / (np.linalg.norm(a[:, 0]) + np.linalg.norm(a[:, 1]))
    r1, r2, t = lam * a[:, 0], lam * a[:, 1], lam * a[:, 2]
    R = orthonormalize(np.column_stack([r1, r2, np.cross(r1, r2)]))
    cam = Camera(f=f, cx=cx, cy=cy, R=R, T=t, image_size=image_size)
    if cam.center[2] < 0:
        logger.warning(
            "camera from homography lies below the ground plane: the ground coordinates "
            "form a left-handed frame seen from above (z down)"
        )
    return cam


# --------------------------------------------------------------------------------------
# camera refinement (shared by the ground-point and the 3-D DLT paths)
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraFit:
    """A camera fitted to control points.

    Attributes:
        camera: the fitted camera.
        residuals_px: (N, 2) reprojection residuals (projected − observed), px; NaN rows for
            points the camera puts behind itself.
        rmse_px: RMS reprojection error over the points used, px.
        used: (N,) bool, the points used in the fit (RANSAC inliers on the ground path).
        homography: the ground homography, on the ground-point path.
    """

    camera: Camera
    residuals_px: FloatArray
    rmse_px: float
    used: BoolArray
    homography: GroundHomography | None = None

    @property
    def n_points(self) -> int:
        return int(np.sum(self.used))


def _refine_camera(
    cam: Camera,
    world: FloatArray,
    image_uv: FloatArray,
    *,
    estimate_f: bool,
    estimate_pp: bool,
    estimate_sx: bool,
    estimate_k1: bool,
) -> Camera:
    """Least-squares refinement of a camera on the reprojection error of world points."""
    free = [
        ("f", estimate_f, cam.f),
        ("cx", estimate_pp, cam.cx),
        ("cy", estimate_pp, cam.cy),
        ("sx", estimate_sx, cam.sx),
        ("k1", estimate_k1, cam.k1),
    ]
    names = [name for name, on, _ in free if on]
    x0 = np.concatenate(
        [[v for _, on, v in free if on], Rotation.from_matrix(cam.R).as_rotvec(), cam.T]
    )
    if 2 * len(world) < len(x0):
        raise CalibrationError(
            f"control points: {len(world)} points cannot fix {len(x0)} camera parameters"
        )
    # Parameter scales make the problem well-conditioned for the trust region: pixels for
    # f/cx/cy, 1/r_max² for k1, radians, and the scene size for T.
    r_max2 = float(np.max(np.sum((image_uv - [cam.cx, cam.cy]) ** 2, axis=1))) or 1.0
    size = float(np.linalg.norm(cam.T)) or 1.0
    scales = {"f": cam.f, "cx": cam.f, "cy": cam.f, "sx": 1.0, "k1": 1.0 / r_max2}
    x_scale = np.concatenate([[scales[nm] for nm in names], np.ones(3), np.full(3, size)])

    def unpack(x: FloatArray) -> Camera:
        changes = dict(zip(names, x[: len(names)], strict=True))
        k = len(names)
        R = Rotation.from_rotvec(x[k : k + 3]).as_matrix()
        return cam.replace(R=R, T=x[k + 3 : k + 6], **{n: float(v) for n, v in changes.items()})

    def residuals(x: FloatArray) -> FloatArray:
        try:
            c = unpack(x)
        except CalibrationError:
            return np.full(2 * len(world), 1e6)
        r = (c.project(world) - image_uv).ravel()
        return np.where(np.isfinite(r), r, 1e6)

    sol = least_squares(residuals, x0, x_scale=x_scale, method="trf", xtol=1e-12, ftol=1e-12)
    return unpack(sol.x)


def _fit_result(
    cam: Camera,
    world: FloatArray,
    image_uv: FloatArray,
    used: BoolArray,
    homography: GroundHomography | None = None,
) -> CameraFit:
    res = cam.project(world) - image_uv
    err2 = np.sum(res[used] ** 2, axis=1)
    rmse = float(np.sqrt(np.mean(err2))) if np.all(np.isfinite(err2)) else math.inf
    return CameraFit(camera=cam, residuals_px=res, rmse_px=rmse, used=used, homography=homography)


def _principal_point(
    principal_point: tuple[float, float] | None, image_size: tuple[int, int] | None
) -> tuple[float, float]:
    if principal_point is not None:
        cx, cy = (float(v) for v in principal_point)
    elif image_size is not None:
        cx, cy = image_size[0] / 2.0, image_size[1] / 2.0
    else:
        raise CalibrationError("principal_point: give it or image_size (its default centre)")
    if not (math.isfinite(cx) and math.isfinite(cy)):
        raise CalibrationError(f"principal_point: must be finite, got ({cx}, {cy})")
    return cx, cy


def camera_from_ground_points(
    image_uv: ArrayLike,
    ground_xy: ArrayLike,
    *,
    principal_point: tuple[float, float] | None = None,
    image_size: tuple[int, int] | None = None,
    f: float | None = None,
    refine: bool = True,
    **ransac: Any,
) -> CameraFit:
    """Full camera from ≥ 4 ground control points (coplanar, Z = 0).

    Fits the homography (RANSAC), takes f from it unless given, decomposes it
    (:func:`camera_from_homography`) and refines f (when estimated), R and T on the inliers'
    reprojection error. The principal point is held fixed (default: image centre) — one
    plane cannot separate it from the pose.

    Args:
        image_uv: (N, 2) undistorted pixels.
        ground_xy: (N, 2) ground metres.
        principal_point: (cx, cy) px; default the centre of ``image_size``.
        image_size: (W, H) px, stored in the camera.
        f: known focal length, px; None to estimate it.
        refine: nonlinear refinement after the decomposition.
        **ransac: options of :func:`fit_ground_homography`.
    """
    uv, xy = _check_pairs(image_uv, ground_xy, 2, "ground points", 4)
    cx, cy = _principal_point(principal_point, image_size)
    hom = fit_ground_homography(uv, xy, **ransac)
    cam = camera_from_homography(hom, cx=cx, cy=cy, f=f, image_size=image_size)
    world = np.column_stack([xy, np.zeros(len(xy))])
    used = hom.inliers.copy()
    if refine:
        cam = _refine_camera(
            cam,
            world[used],
            uv[used],
            estimate_f=f is None,
            estimate_pp=False,
            estimate_sx=False,
            estimate_k1=False,
        )
    return _fit_result(cam, world, uv, used, hom)


# --------------------------------------------------------------------------------------
# full camera from non-coplanar 3-D points
# --------------------------------------------------------------------------------------
def dlt_projection_matrix(world: ArrayLike, image_uv: ArrayLike) -> FloatArray:
    """Normalised DLT of the 3×4 projection matrix from ≥ 6 non-coplanar points.

    Args:
        world: (N, 3) world points.
        image_uv: (N, 2) undistorted pixels.

    Returns:
        (3, 4) P with ``(u, v, 1) ~ P (X, Y, Z, 1)``, unit Frobenius norm, oriented so that
        det P[:, :3] > 0.

    Raises:
        CalibrationError: fewer than 6 points, NaN, mismatched shapes, coplanar points, or a
            layout that does not fix P.
    """
    uv, xw = _check_pairs(image_uv, world, 3, "world points", 6)
    s = _spread(xw)
    if s[0] == 0.0:
        raise CalibrationError("world points: all points coincide")
    if s[2] < _COPLANAR_TOL:
        raise CalibrationError(
            "world points: coplanar; use camera_from_ground_points (or the coplanar Tsai "
            "solve) for points on one plane"
        )
    _check_not_collinear(uv, "image points")
    ti, tw = normalizing_transform(uv), normalizing_transform(xw)
    p2 = _homogeneous(uv) @ ti.T[:, :2]
    p3 = np.column_stack([xw, np.ones(len(xw))]) @ tw.T[:, :3]
    n = len(xw)
    xh = np.column_stack([p3, np.ones(n)])
    zeros = np.zeros((n, 4))
    a = np.empty((2 * n, 12))
    a[0::2] = np.hstack([-xh, zeros, p2[:, :1] * xh])
    a[1::2] = np.hstack([zeros, -xh, p2[:, 1:2] * xh])
    _, sv, vt = np.linalg.svd(a)
    smallest = sv[11] if len(sv) > 11 else 0.0
    if sv[10] < 1e-10 * sv[0] or smallest > 0.5 * sv[10]:
        raise CalibrationError("world points: layout does not determine a unique camera")
    pn = vt[-1].reshape(3, 4)
    p = np.linalg.solve(ti, pn @ tw)
    p = p / np.linalg.norm(p)
    return -p if np.linalg.det(p[:, :3]) < 0 else p


def decompose_projection(p: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """RQ decomposition ``P = λ K [R | T]``.

    Returns:
        K (3, 3) upper triangular with positive diagonal and K₃₃ = 1 (K₁₂ is the skew),
        R (3, 3) proper rotation, T (3,).
    """
    pm = np.asarray(p, dtype=np.float64)
    if pm.shape != (3, 4) or not np.all(np.isfinite(pm)):
        raise CalibrationError(f"P: expected a finite (3, 4) matrix, got shape {pm.shape}")
    if np.linalg.det(pm[:, :3]) < 0:
        pm = -pm
    k_raw, q = rq(pm[:, :3])
    d = np.diag(np.sign(np.diag(k_raw)))
    if np.any(np.diag(d) == 0):
        raise CalibrationError("P: singular left 3×3 block, not a finite camera")
    k_raw, q = k_raw @ d, d @ q
    T = np.linalg.solve(k_raw, pm[:, 3])
    return k_raw / k_raw[2, 2], q, T


def calibrate_camera_dlt(
    world: ArrayLike,
    image_uv: ArrayLike,
    *,
    image_size: tuple[int, int] | None = None,
    principal_point: tuple[float, float] | None = None,
    estimate_sx: bool = False,
    estimate_distortion: bool = False,
    refine: bool = True,
) -> CameraFit:
    """Full camera from ≥ 6 non-coplanar control points: DLT, RQ, nonlinear refinement.

    Args:
        world: (N, 3) world points (metres).
        image_uv: (N, 2) observed pixels.
        image_size: (W, H) px, stored in the camera.
        principal_point: hold (cx, cy) fixed at this; None estimates it (from the DLT).
        estimate_sx: estimate the horizontal scale factor (else sx = 1).
        estimate_distortion: estimate the Tsai k1 in the refinement (the DLT assumes none).
        refine: refine on the reprojection error (the DLT alone minimises an algebraic one
            and ignores skew-free/square-pixel structure).

    Raises:
        CalibrationError: degenerate input (see :func:`dlt_projection_matrix`), or points
            that the DLT camera puts behind itself (a mirrored, left-handed world frame).
    """
    uv, xw = _check_pairs(image_uv, world, 3, "world points", 6)
    k, R, T = decompose_projection(dlt_projection_matrix(xw, uv))
    depth = xw @ R[2] + T[2]
    if np.sum(depth > 0) < len(xw) / 2:
        raise CalibrationError(
            "world points: the fitted camera sees them from behind; the world frame is "
            "left-handed or the correspondences are wrong"
        )
    fx, fy, skew = k[0, 0], k[1, 1], k[0, 1]
    if abs(skew) > 0.05 * fy:
        logger.warning("DLT found a large skew (%.3g px); the pinhole model has none", skew)
    if principal_point is not None:
        cx, cy = _principal_point(principal_point, None)
    else:
        cx, cy = float(k[0, 2]), float(k[1, 2])
    sx = fx / fy if estimate_sx else 1.0
    f = fy if estimate_sx else math.sqrt(fx * fy)
    cam = Camera(f=f, cx=cx, cy=cy, R=R, T=T, sx=sx, image_size=image_size)
    used = np.ones(len(xw), dtype=bool)
    if refine:
        cam = _refine_camera(
            cam,
            xw,
            uv,
            estimate_f=True,
            estimate_pp=principal_point is None,
            estimate_sx=estimate_sx,
            estimate_k1=estimate_distortion,
        )
    return _fit_result(cam, xw, uv, used)


# --------------------------------------------------------------------------------------
# the seed-003 scale check
# --------------------------------------------------------------------------------------
def percent_errors(observed: ArrayLike, true: ArrayLike) -> FloatArray:
    """Seed 003's percentage error ``(observed − true) / true × 100`` (signed), (N,)."""
    obs = np.asarray(observed, dtype=np.float64).reshape(-1)
    tru = np.asarray(true, dtype=np.float64).reshape(-1)
    if obs.shape != tru.shape:
        raise CalibrationError(
            f"observed and true: need the same length, got {obs.shape[0]} and {tru.shape[0]}"
        )
    if not (np.all(np.isfinite(obs)) and np.all(np.isfinite(tru))):
        raise CalibrationError("observed and true: contain NaN or infinite values")
    if np.any(tru <= 0):
        raise CalibrationError("true: distances must be positive")
    return (obs - tru) / tru * 100.0


@dataclass(frozen=True)
class ScaleSearch:
    """Result of :func:`grid_search_pixels_per_metre`.

    Attributes:
        pixels_per_metre: the grid value with the least mean absolute error, px/m.
        mae_m: that mean absolute error, metres.
        measured_m: (N,) the reference distances measured at that ratio, metres.
        errors_pct: (N,) their seed-003 percentage errors.
        at_boundary: True when the best value is the first or last grid value (the optimum
            may lie outside the searched range).
    """

    pixels_per_metre: float
    mae_m: float
    measured_m: FloatArray
    errors_pct: FloatArray
    at_boundary: bool


def grid_search_pixels_per_metre(
    pixel_distances: ArrayLike,
    true_distances_m: ArrayLike,
    *,
    start: float = 1.0,
    step: float = 0.1,
    stop: float | None = None,
) -> ScaleSearch:
    """Seed 003's scale calibration: the px/m ratio minimising the mean absolute error.

    Reference lines of known length are measured in pixels (in a bird's-eye view); ratios
    ``start, start + step, …`` are tried and the one with the least MAE between
    ``pixel_distances / ratio`` and the true lengths wins (the seed found 19.2 px/m starting
    at 1.0 in 0.1 steps). Ties go to the smaller ratio.

    Args:
        pixel_distances: (N,) measured lengths, px.
        true_distances_m: (N,) true lengths, metres.
        start, step: the grid.
        stop: last ratio tried; default just past the largest ``pixel / true`` (the MAE
            optimum lies between the smallest and the largest of these ratios).
    """
    px = np.asarray(pixel_distances, dtype=np.float64).reshape(-1)
    tru = np.asarray(true_distances_m, dtype=np.float64).reshape(-1)
    if px.shape != tru.shape or len(px) == 0:
        raise CalibrationError(
            f"pixel_distances and true_distances_m: need the same non-zero length, got "
            f"{px.shape[0]} and {tru.shape[0]}"
        )
    if not (np.all(np.isfinite(px)) and np.all(np.isfinite(tru))):
        raise CalibrationError("distances: contain NaN or infinite values")
    if np.any(px <= 0) or np.any(tru <= 0):
        raise CalibrationError("distances: must be positive")
    if not (step > 0 and start > 0):
        raise CalibrationError(f"grid: start and step must be positive, got {start}, {step}")
    if stop is None:
        stop = float(np.max(px / tru)) + step
    if stop < start:
        raise CalibrationError(f"grid: stop {stop} is below start {start}")
    # Integer steps, rounded: 1.0 + k·0.1 accumulates no drift this way (19.2 stays 19.2).
    count = math.floor((stop - start) / step + 1e-9) + 1
    ratios = np.round(start + step * np.arange(count), 10)
    mae = np.mean(np.abs(px[None, :] / ratios[:, None] - tru[None, :]), axis=1)
    best = int(np.argmin(mae))
    ratio = float(ratios[best])
    measured = px / ratio
    return ScaleSearch(
        pixels_per_metre=ratio,
        mae_m=float(mae[best]),
        measured_m=measured,
        errors_pct=percent_errors(measured, tru),
        at_boundary=best in (0, count - 1),
    )


@dataclass(frozen=True)
class DistanceCheck:
    """Known ground distances measured through a homography (seed 003's Table 1 check).

    Attributes:
        measured_m: (N,) measured lengths, metres (NaN where an end is above the horizon).
        true_m: (N,) the true lengths.
        errors_pct: (N,) signed percentage errors.
        mean_abs_pct, max_abs_pct: summary, percent.
    """

    measured_m: FloatArray
    true_m: FloatArray
    errors_pct: FloatArray
    mean_abs_pct: float
    max_abs_pct: float


def distance_check(
    h: GroundHomography | ArrayLike, segments_uv: ArrayLike, true_distances_m: ArrayLike
) -> DistanceCheck:
    """Measure known distances between pairs of clicked pixels through a ground homography.

    Args:
        h: the ground homography (or its oriented (3, 3) matrix).
        segments_uv: (N, 2, 2) pixel end points of N reference lines.
        true_distances_m: (N,) their true lengths, metres.
    """
    hm = _homography_matrix(h)
    seg = np.asarray(segments_uv, dtype=np.float64)
    if seg.ndim != 3 or seg.shape[1:] != (2, 2):
        raise CalibrationError(f"segments_uv: expected shape (N, 2, 2), got {seg.shape}")
    a = image_to_ground(hm, seg[:, 0])
    b = image_to_ground(hm, seg[:, 1])
    measured = np.linalg.norm(a - b, axis=1)
    tru = np.asarray(true_distances_m, dtype=np.float64).reshape(-1)
    if len(tru) != len(measured):
        raise CalibrationError(f"true_distances_m: expected {len(measured)} values, got {len(tru)}")
    if np.any(~np.isfinite(measured)):
        raise CalibrationError("segments_uv: an end point lies on or above the horizon")
    err = percent_errors(measured, tru)
    return DistanceCheck(
        measured_m=measured,
        true_m=tru,
        errors_pct=err,
        mean_abs_pct=float(np.mean(np.abs(err))),
        max_abs_pct=float(np.max(np.abs(err))),
    )
