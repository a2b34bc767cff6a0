"""Tsai camera calibration from known 3-D points and their pixels.

The solver follows Tsai (1987) as written up in the seed report (its Eq. 3-13 to 3-16) and in
Reg Willson's reference implementation, then refines everything by nonlinear least squares:

1. *Radial alignment constraint.* Radial distortion moves a pixel along the ray from the
   principal point, so the ratio ``x_d / y_d`` of the distorted offsets equals
   ``sx X_c / Y_c`` whatever k1 is. For non-coplanar points this is linear in the seven
   unknowns ``sx r1/Ty, sx r2/Ty, sx r3/Ty, sx Tx/Ty, r4/Ty, r5/Ty, r6/Ty`` (seed Eq. 3-15,
   3-16); for coplanar points (Z = 0) in the five unknowns ``r1/Ty, r2/Ty, Tx/Ty, r4/Ty,
   r5/Ty``. From them follow ``|Ty|``, its sign, ``sx`` (non-coplanar only), the first two rows
   of R and Tx; the third row is their cross product, and R is projected onto the nearest
   rotation (:func:`calibration.camera.orthonormalize`).
2. *f and Tz* from ``y_d (r7 X + r8 Y + r9 Z + Tz) = f (r4 X + r5 Y + r6 Z + Ty)`` and the
   matching x equations, linear in (f, Tz) when k1 = 0. A negative f means the sign choice of
   the coplanar solve was wrong (the other rotation is tried) or, for non-coplanar points, a
   left-handed world frame.
3. *Refinement* with :func:`scipy.optimize.least_squares` of the distorted-pixel residuals:
   first f, Tz (and k1) with the rotation fixed (Tsai's own step), then every requested
   parameter of f, k1, cx, cy, sx, R (a rotation vector about the current R), T.

The divisions by Ty need the world origin away from the camera's ``Y_c = 0`` plane (the
seed's "origin away from the Y_c axis"); where the given origin is too close, the world frame
is translated to the calibration point farthest from the image row ``v = cy``, the problem is
solved there and the translation undone. Coplanar points on a plane ``Z = z0 != 0`` are
translated to Z = 0 the same way.

Camera model: the project's contract (DESIGN.md, :mod:`calibration.camera`) — pixels,
``x_u = f X_c / Z_c``, ``x_u = x_d (1 + k1 r_d²)``, ``u = cx + sx x_d``, ``v = cy + y_d``.

Willson's conventions and the conversion to this model. Willson works on the sensor in mm:
``Xu = f_mm X_c / Z_c``, ``Xu = Xd (1 + kappa1 (Xd² + Yd²))`` and frame-buffer pixels
``Xf = Cx + sx Xd / dpx``, ``Yf = Cy + Yd / dpy`` with ``dpx = dx Ncx / Nfx``, ``dpy = dy``.
Measuring the sensor offsets in units of ``dpy`` (``x_d = Xd / dpy``, ``y_d = Yd / dpy``)
turns his model into the contract one exactly, with ``u = Xf``, ``v = Yf`` and::

    f = f_mm / dpy      k1 = kappa1 · dpy²      cx = Cx      cy = Cy
    sx(contract) = sx(Willson) · dpy / dpx      R, T unchanged (his world units, mm)

For his Photometrics Star I data ``Ncx = Nfx = 576`` and ``dx = dy = 0.023 mm`` so
``dpx = dpy`` and sx carries over unchanged (:func:`camera_from_willson`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Collection
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.camera import Camera, orthonormalize
from calibration.errors import CalibrationError

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Least points for the 7-unknown (non-coplanar) and 5-unknown (coplanar) linear solves.
MIN_POINTS_NONCOPLANAR = 7
MIN_POINTS_COPLANAR = 5

#: Parameter names accepted by :func:`refine`.
REFINABLE = ("f", "k1", "cx", "cy", "sx", "R", "T")

# Relative singular-value floor below which point sets count as collinear / planar, and
# the spread of Z (relative to the X/Y spread) below which points count as coplanar.
_DEGENERATE_RTOL = 1e-9
# The world origin counts as "on the camera's Y_c = 0 plane" when its |Y_c| is below this
# fraction of the largest |Y_c| of the points; the linear solve then divides by a Ty that
# is mostly noise, so the origin is moved.
_TY_MIN_RATIO = 0.1
_TY_UNRECOVERABLE = 1e-9
# A world origin farther than this many RMS point spreads from the points' centroid is moved
# next to them for the linear solve (conditioning).
_FAR_ORIGIN = 20.0
# Fixed Newton steps inverting the distortion inside the optimiser: a fixed count keeps the
# residual a smooth function of the parameters (finite-difference Jacobians); from r_u the
# iteration converges monotonically and quadratically, ~5 steps to 1e-12 for |k1 r²| < 0.2.
_NEWTON_STEPS = 12


# --- conversions -------------------------------------------------------------------------
def camera_from_willson(
    f_mm: float,
    kappa1: float,
    Cx: float,
    Cy: float,
    sx: float,
    R: ArrayLike,
    T: ArrayLike,
    *,
    dx: float = 0.023,
    dy: float = 0.023,
    Ncx: float = 576.0,
    Nfx: float = 576.0,
    image_size: tuple[int, int] | None = None,
) -> Camera:
    """Camera of the project's model equal to Willson's Tsai camera (see module docstring).

    Args:
        f_mm: focal length, mm. kappa1: 1/mm². Cx, Cy: frame-buffer pixels. sx: Willson's
            scale factor. R (3, 3), T (3,): world→camera, world units.
        dx, dy: sensor element size, mm; Ncx, Nfx: sensor elements / frame-buffer pixels in x
            (defaults: Photometrics Star I of his reference data).
    """
    dpx = dx * Ncx / Nfx
    dpy = dy
    return Camera(
        f=f_mm / dpy,
        cx=Cx,
        cy=Cy,
        R=np.asarray(R, dtype=np.float64),
        T=np.asarray(T, dtype=np.float64),
        k1=kappa1 * dpy**2,
        sx=sx * dpy / dpx,
        image_size=image_size,
    )


# --- input validation --------------------------------------------------------------------
def _as_points(a: ArrayLike, dim: int, name: str) -> FloatArray:
    try:
        arr = np.array(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{name}: not a numeric (N, {dim}) array: {exc}") from exc
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise CalibrationError(f"{name}: expected shape (N, {dim}), got {arr.shape}")
    bad = ~np.all(np.isfinite(arr), axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)[:5].tolist()
        raise CalibrationError(f"{name}: non-finite values (NaN/inf) in rows {rows}")
    return arr


def _principal_point(
    image_size: tuple[int, int] | None, principal_point: ArrayLike | None
) -> tuple[float, float]:
    if principal_point is not None:
        pp = np.asarray(principal_point, dtype=np.float64).reshape(-1)
        if pp.shape != (2,) or not np.all(np.isfinite(pp)):
            raise CalibrationError(f"principal_point: expected 2 finite numbers, got {pp}")
        return float(pp[0]), float(pp[1])
    if image_size is None:
        raise CalibrationError("need image_size or principal_point to place the principal point")
    return image_size[0] / 2.0, image_size[1] / 2.0


def _image_size(image_size: ArrayLike | None) -> tuple[int, int] | None:
    if image_size is None:
        return None
    size = np.asarray(image_size).reshape(-1)
    if size.shape != (2,) or not np.all(np.isfinite(size.astype(float))) or np.any(size <= 0):
        raise CalibrationError(f"image_size: expected (W, H) positive, got {size.tolist()}")
    return int(size[0]), int(size[1])


def classify_points(world: ArrayLike) -> bool:
    """Whether (N, 3) world points are coplanar on ``Z = const`` (True) or spread in 3-D.

    Raises CalibrationError for collinear points and for points on a plane other than
    ``Z = const`` (the coplanar solve needs the plane ``Z = z0``).
    """
    pts = _as_points(world, 3, "world")
    centred = pts - pts.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if len(pts) < 3 or s[0] == 0.0 or s[1] <= _DEGENERATE_RTOL * s[0]:
        raise CalibrationError("world: points are collinear (or identical); no camera follows")
    xy_spread = float(np.max(np.ptp(pts[:, :2], axis=0)))
    if float(np.ptp(pts[:, 2])) <= _DEGENERATE_RTOL * max(xy_spread, 1e-300):
        return True
    if s[2] <= _DEGENERATE_RTOL * s[0]:
        raise CalibrationError(
            "world: points lie on a plane that is not Z = const; coplanar calibration needs "
            "the plane Z = z0 (rotate the world frame so the plane is horizontal)"
        )
    return False


def _check_inputs(world: ArrayLike, image: ArrayLike) -> tuple[FloatArray, FloatArray, bool]:
    w = _as_points(world, 3, "world")
    i = _as_points(image, 2, "image")
    if len(w) != len(i):
        raise CalibrationError(
            f"world and image: different numbers of points ({len(w)} vs {len(i)})"
        )
    if len(w) < MIN_POINTS_COPLANAR:
        raise CalibrationError(
            f"world: need at least {MIN_POINTS_COPLANAR} coplanar or "
            f"{MIN_POINTS_NONCOPLANAR} non-coplanar points, got {len(w)}"
        )
    coplanar = classify_points(w)
    if not coplanar and len(w) < MIN_POINTS_NONCOPLANAR:
        raise CalibrationError(
            f"world: need at least {MIN_POINTS_NONCOPLANAR} non-coplanar points, got {len(w)}"
        )
    si = np.linalg.svd(i - i.mean(axis=0), compute_uv=False)
    if si[0] == 0.0 or si[1] <= _DEGENERATE_RTOL * si[0]:
        raise CalibrationError(
            "image: points are collinear (the camera centre lies in the points' plane?)"
        )
    return w, i, coplanar


# --- linear stages -----------------------------------------------------------------------
def _lstsq(M: FloatArray, b: FloatArray, what: str) -> FloatArray:
    """Column-scaled least squares ``M x ≈ b``; refuses a (numerically) singular ``M``."""
    scale = np.linalg.norm(M, axis=0)
    if np.any(scale == 0.0):
        raise CalibrationError(f"{what}: a column of the linear system is zero (degenerate)")
    Ms = M / scale
    sol, _, rank, sv = np.linalg.lstsq(Ms, b, rcond=None)
    if rank < M.shape[1] or sv[-1] <= 1e-10 * sv[0]:
        raise CalibrationError(
            f"{what}: the linear system is rank-deficient (points in a degenerate "
            "configuration: too few distinct points or all on a line/plane in the image)"
        )
    return sol / scale


def _seven_unknowns(world: FloatArray, xp: FloatArray, yp: FloatArray) -> FloatArray:
    """Seed Eq. 3-16: ``U = [sx r1, sx r2, sx r3, sx Tx, r4, r5, r6] / Ty`` (7,)."""
    X, Y, Z = world.T
    M = np.column_stack([yp * X, yp * Y, yp * Z, yp, -xp * X, -xp * Y, -xp * Z])
    return _lstsq(M, xp, "non-coplanar Tsai solve")


def _five_unknowns(world: FloatArray, xp: FloatArray, yp: FloatArray) -> FloatArray:
    """Coplanar variant (Z = 0): ``U = [r1, r2, Tx, r4, r5] / Ty`` (5,)."""
    X, Y = world[:, 0], world[:, 1]
    M = np.column_stack([yp * X, yp * Y, yp, -xp * X, -xp * Y])
    return _lstsq(M, xp, "coplanar Tsai solve")


def _ty_ratio(world: FloatArray, u_y: FloatArray) -> float:
    """``|Ty| / max_i |Y_c,i|`` from ``(r4, r5, r6) / Ty`` — small when the origin is near
    the camera's ``Y_c = 0`` plane, where the 1/Ty normalisation amplifies noise."""
    yc_over_ty = world @ u_y + 1.0
    return float(1.0 / max(np.max(np.abs(yc_over_ty)), 1e-300))


def _origin_candidate(world: FloatArray, yp: FloatArray) -> FloatArray:
    """The calibration point farthest from the image row ``v = cy``: its |Y_c| is large, so
    moving the world origin there gives a well-determined Ty."""
    return world[int(np.argmax(np.abs(yp)))].copy()


def _solve_moving_origin(
    solve: Callable[[FloatArray], FloatArray],
    ratio: Callable[[FloatArray, FloatArray], float],
    world: FloatArray,
    origin: FloatArray,
    fallback: FloatArray,
    what: str,
) -> tuple[FloatArray, FloatArray]:
    """Run a radial-alignment solve, moving the world origin when Ty ~ 0 (seed's trick).

    With Ty = 0 exactly the system is singular (the true solution has a zero Ty component);
    with Ty small it is solvable but noise-dominated. Either way the origin moves to
    ``fallback`` (a calibration point far from the image row v = cy), keeping whichever
    origin gives the better-determined Ty.
    Returns (origin used, unknowns U).
    """
    first: tuple[FloatArray, FloatArray, float] | None = None
    centred = world - world.mean(axis=0)
    spread = float(np.sqrt(np.mean(np.sum(centred**2, axis=1))))
    if np.linalg.norm(origin - world.mean(axis=0)) > _FAR_ORIGIN * spread:
        # Map-sized coordinates: the columns X·y_d and y_d of the system become nearly
        # parallel and T a difference of huge numbers; a nearby origin avoids both.
        log.info("%s: world origin far from the points; moving it to %s", what, fallback.tolist())
        return fallback, solve(world - fallback)
    try:
        U = solve(world - origin)
        first = (origin, U, ratio(world - origin, U))
        if first[2] >= _TY_MIN_RATIO:
            return origin, U
    except CalibrationError as exc:
        log.debug("%s: singular at the given origin (%s)", what, exc)
    log.info("%s: Ty ~ 0 at the given world origin; moving it to %s", what, fallback.tolist())
    try:
        U2 = solve(world - fallback)
    except CalibrationError:
        if first is None:
            raise
        return first[0], first[1]
    second = (fallback, U2, ratio(world - fallback, U2))
    best = second if first is None or second[2] >= first[2] else first
    if best[2] < _TY_UNRECOVERABLE:
        raise CalibrationError(
            f"{what}: Ty ~ 0 even after moving the world origin (all points near the "
            "camera's Y_c = 0 plane, which images onto the row v = cy)"
        )
    return best[0], best[1]


def _ty_sign(
    world: FloatArray, xp: FloatArray, yp: FloatArray, rows12: FloatArray, t12: FloatArray
) -> float:
    """+1 or -1: the sign of Ty that puts (X_c, Y_c) on the same side as (x_d, y_d).

    ``rows12`` (2, 3) and ``t12`` (2,) are computed with Ty = +|Ty|; flipping Ty flips both,
    so one vote over all points (weighted by their distance from the centre) decides — more
    robust to noise than Tsai's single far point.
    """
    xc = world @ rows12[0] + t12[0]
    yc = world @ rows12[1] + t12[1]
    agreement = float(np.sum(xc * xp + yc * yp))
    return 1.0 if agreement >= 0.0 else -1.0


def solve_focal_and_tz(
    world: ArrayLike,
    image: ArrayLike,
    R: ArrayLike,
    tx: float,
    ty: float,
    principal_point: ArrayLike,
    sx: float = 1.0,
) -> tuple[float, float]:
    """Linear (f, Tz) of Tsai's second stage, assuming k1 = 0.

    From ``x_d Z_c = f X_c`` and ``y_d Z_c = f Y_c`` with ``Z_c = w + Tz``,
    ``w = r7 X + r8 Y + r9 Z``: ``[X_c, -x_d] (f, Tz)ᵀ = w x_d`` and likewise for y.

    Args:
        world: (N, 3). image: (N, 2) px. R: (3, 3). tx, ty: world units.
        principal_point: (cx, cy) px. sx: horizontal scale.
    Returns:
        (f px, Tz world units); f may come out negative (see :func:`solve_coplanar_linear`).
    """
    w = _as_points(world, 3, "world")
    i = _as_points(image, 2, "image")
    R = np.asarray(R, dtype=np.float64)
    cx, cy = (float(v) for v in np.asarray(principal_point, dtype=np.float64).reshape(2))
    xd = (i[:, 0] - cx) / sx
    yd = i[:, 1] - cy
    xc = w @ R[0] + tx
    yc = w @ R[1] + ty
    wz = w @ R[2]
    M = np.vstack([np.column_stack([xc, -xd]), np.column_stack([yc, -yd])])
    b = np.concatenate([wz * xd, wz * yd])
    f, tz = _lstsq(M, b, "f/Tz solve")
    return float(f), float(tz)


def _finish_linear(
    w: FloatArray,
    i: FloatArray,
    R: FloatArray,
    tx: float,
    ty: float,
    pp: tuple[float, float],
    sx: float,
    image_size: tuple[int, int] | None,
    flip: bool,
) -> Camera:
    """f/Tz stage; for a negative f try the other rotation (coplanar sign ambiguity)."""
    f, tz = solve_focal_and_tz(w, i, R, tx, ty, pp, sx)
    if f < 0 and flip:
        # The coplanar solve only fixes r3, r6 up to a common sign; the other choice mirrors
        # the camera through its image plane and shows up as f < 0.
        rows = R[:2].copy()
        rows[:, 2] *= -1.0
        R = orthonormalize(np.vstack([rows, np.cross(rows[0], rows[1])]))
        f, tz = solve_focal_and_tz(w, i, R, tx, ty, pp, sx)
    if f <= 0:
        raise CalibrationError(
            "linear Tsai solve: the focal length came out negative — the world frame is "
            "probably left-handed, the image axes mirrored (u right, v down, X×Y = Z), or "
            "the world/image correspondences mismatched"
        )
    cam = Camera(f=f, cx=pp[0], cy=pp[1], R=R, T=[tx, ty, tz], sx=sx, image_size=image_size)
    depth = cam.world_to_camera(w)[:, 2]
    if np.any(depth <= 0):
        raise CalibrationError(
            f"linear Tsai solve: {int(np.sum(depth <= 0))} points end up behind the camera "
            "(inconsistent world/image correspondences?)"
        )
    return cam


def _shift_camera(cam: Camera, origin: FloatArray) -> Camera:
    """Camera for world coordinates ``X`` from one solved for ``X - origin``."""
    return cam.replace(T=cam.T - cam.R @ origin)


def solve_noncoplanar_linear(
    world: ArrayLike,
    image: ArrayLike,
    principal_point: ArrayLike,
    *,
    sx: float | None = None,
    image_size: tuple[int, int] | None = None,
) -> Camera:
    """Tsai's linear calibration from >= 7 non-coplanar points (k1 = 0).

    Args:
        world: (N, 3) world points (any consistent unit; T comes out in it).
        image: (N, 2) distorted pixels (u right, v down).
        principal_point: (cx, cy) px, assumed known at this stage.
        sx: fix the horizontal scale to this value instead of estimating it.
        image_size: (W, H) px, stored on the camera.
    Returns:
        Camera with f (px), sx, R, T and k1 = 0.
    """
    w, i, coplanar = _check_inputs(world, image)
    if coplanar:
        raise CalibrationError("world: points are coplanar; use solve_coplanar_linear")
    pp = _principal_point(None, principal_point)
    xp = i[:, 0] - pp[0]  # = sx x_d
    yp = i[:, 1] - pp[1]

    origin, U = _solve_moving_origin(
        lambda wl: _seven_unknowns(wl, xp, yp),
        lambda wl, u: _ty_ratio(wl, u[4:7]),
        w,
        np.zeros(3),
        _origin_candidate(w, yp),
        "non-coplanar Tsai solve",
    )
    wl = w - origin
    ty_abs = 1.0 / np.linalg.norm(U[4:7])
    sx_est = float(np.linalg.norm(U[0:3]) * ty_abs)
    sx_used = sx_est if sx is None else float(sx)
    rows12 = np.vstack([U[0:3] * ty_abs / sx_est, U[4:7] * ty_abs])
    t12 = np.array([U[3] * ty_abs / sx_est, ty_abs])
    sign = _ty_sign(wl, xp, yp, rows12, t12)
    rows12, t12 = rows12 * sign, t12 * sign
    R = orthonormalize(np.vstack([rows12, np.cross(rows12[0], rows12[1])]))
    log.debug("non-coplanar linear stage: sx=%.6f Ty=%.6g", sx_est, t12[1])
    cam = _finish_linear(wl, i, R, t12[0], t12[1], pp, sx_used, image_size, flip=False)
    return _shift_camera(cam, origin)


def solve_coplanar_linear(
    world: ArrayLike,
    image: ArrayLike,
    principal_point: ArrayLike,
    *,
    sx: float = 1.0,
    image_size: tuple[int, int] | None = None,
) -> Camera:
    """Tsai's linear calibration from >= 5 coplanar points on ``Z = z0`` (k1 = 0).

    sx cannot be separated from the rotation with one plane and is held at ``sx``. ``|Ty|``
    is ``1 / σ_max`` of ``[[r1, r2], [r4, r5]] / Ty`` (the top-left 2×2 block of a rotation
    has singular values 1 and |r9|), which is Tsai's closed form and covers his special
    cases; r3, r6 follow from unit rows up to a common sign, chosen by the sign of f.

    Args/Returns: as :func:`solve_noncoplanar_linear`.
    """
    w, i, coplanar = _check_inputs(world, image)
    if not coplanar:
        raise CalibrationError("world: points are not coplanar; use solve_noncoplanar_linear")
    pp = _principal_point(None, principal_point)
    sx = float(sx)
    xp = (i[:, 0] - pp[0]) / sx  # x_d
    yp = i[:, 1] - pp[1]

    z0 = float(w[0, 2])  # the plane Z = z0 becomes Z = 0
    origin, U = _solve_moving_origin(
        lambda wl: _five_unknowns(wl, xp, yp),
        lambda wl, u: _ty_ratio(wl, np.array([u[3], u[4], 0.0])),
        w,
        np.array([0.0, 0.0, z0]),
        _origin_candidate(w, yp),
        "coplanar Tsai solve",
    )
    wl = w - origin
    C = np.array([[U[0], U[1]], [U[3], U[4]]])
    ty_abs = 1.0 / np.linalg.svd(C, compute_uv=False)[0]
    r12 = np.array([[U[0], U[1]], [U[3], U[4]]]) * ty_abs
    t12 = np.array([U[2] * ty_abs, ty_abs])
    rows3 = np.column_stack([r12, np.zeros(2)])
    sign = _ty_sign(wl, xp, yp, rows3, t12)
    r12, t12 = r12 * sign, t12 * sign
    r3 = np.sqrt(max(0.0, 1.0 - r12[0, 0] ** 2 - r12[0, 1] ** 2))
    r6 = np.sqrt(max(0.0, 1.0 - r12[1, 0] ** 2 - r12[1, 1] ** 2))
    # Rows 1 and 2 are orthogonal: r1 r4 + r2 r5 + r3 r6 = 0 fixes the sign of r3 r6.
    if r12[0] @ r12[1] > 0:
        r6 = -r6
    rows = np.array([[r12[0, 0], r12[0, 1], r3], [r12[1, 0], r12[1, 1], r6]])
    R = orthonormalize(np.vstack([rows, np.cross(rows[0], rows[1])]))
    cam = _finish_linear(wl, i, R, t12[0], t12[1], pp, sx, image_size, flip=True)
    return _shift_camera(cam, origin)


def linear_calibration(
    world: ArrayLike,
    image: ArrayLike,
    principal_point: ArrayLike,
    *,
    sx: float | None = None,
    image_size: tuple[int, int] | None = None,
) -> Camera:
    """The linear Tsai stages, choosing the coplanar or non-coplanar variant.

    ``sx=None`` estimates sx for non-coplanar points and holds 1 for coplanar ones.
    """
    coplanar = classify_points(world)
    if coplanar:
        return solve_coplanar_linear(
            world, image, principal_point, sx=1.0 if sx is None else sx, image_size=image_size
        )
    return solve_noncoplanar_linear(world, image, principal_point, sx=sx, image_size=image_size)


# --- nonlinear refinement ----------------------------------------------------------------
def _distort(xu: FloatArray, k1: float) -> FloatArray:
    """Distorted offsets (N, 2) from undistorted ones, smooth in k1 (fixed Newton steps).

    For k1 < 0 radii past the polynomial's maximum have no preimage; they are clamped to
    the maximum so that the residual stays finite (and large) instead of NaN.
    """
    if k1 == 0.0:
        return xu
    ru = np.hypot(xu[:, 0], xu[:, 1])
    rd = ru.copy()
    rd_max = 1.0 / np.sqrt(-3.0 * k1) if k1 < 0 else np.inf
    for _ in range(_NEWTON_STEPS):
        g = k1 * rd**3 + rd - ru
        dg = np.maximum(3.0 * k1 * rd**2 + 1.0, 1e-12)
        rd = np.clip(rd - g / dg, 0.0, rd_max)
    scale = np.divide(rd, ru, out=np.ones_like(ru), where=ru > 0)
    return xu * scale[:, None]


@dataclass(frozen=True)
class RefineResult:
    """Outcome of :func:`refine`: the camera and optimiser diagnostics."""

    camera: Camera
    sse_px2: float
    converged: bool
    nfev: int
    message: str


def _residuals_for(cam: Camera, world: FloatArray, image: FloatArray) -> FloatArray:
    uv = cam.project(world)
    return uv - image


def refine(
    camera: Camera,
    world: ArrayLike,
    image: ArrayLike,
    params: Collection[str] = REFINABLE,
    *,
    max_nfev: int | None = None,
) -> RefineResult:
    """Minimise the sum of squared distorted-pixel errors over the chosen parameters.

    Args:
        camera: starting camera (not modified).
        world: (N, 3) world points. image: (N, 2) measured (distorted) pixels.
        params: subset of ``("f", "k1", "cx", "cy", "sx", "R", "T")`` to optimise; "R" is a
            rotation vector applied on the left of the starting R, "T" all three components;
            ``"Tz"`` alone may be given to free only the third translation component.
        max_nfev: cap on residual evaluations (default: scipy's).
    Returns:
        RefineResult with the refined camera and its sse (px²).
    """
    w = _as_points(world, 3, "world")
    i = _as_points(image, 2, "image")
    if len(w) != len(i):
        raise CalibrationError(
            f"world and image: different numbers of points ({len(w)} vs {len(i)})"
        )
    unknown = set(params) - {*REFINABLE, "Tz"}
    if unknown:
        raise CalibrationError(f"refine: unknown parameters {sorted(unknown)}; valid: {REFINABLE}")

    # Work in a frame centred on the points: T is then ~ (0, 0, depth) and well scaled even
    # for far-away world origins (map coordinates).
    centre = w.mean(axis=0)
    wc = w - centre
    R0 = camera.R
    tc0 = camera.T + R0 @ centre
    # k1 is tiny in 1/px²; optimise the dimensionless k1·rn² instead.
    xd0 = np.column_stack([(i[:, 0] - camera.cx) / camera.sx, i[:, 1] - camera.cy])
    rn2 = max(float(np.mean(np.sum(xd0**2, axis=1))), 1.0)

    base = np.concatenate(
        [[camera.f, camera.k1 * rn2, camera.cx, camera.cy, camera.sx], np.zeros(3), tc0]
    )
    index = {"f": [0], "k1": [1], "cx": [2], "cy": [3], "sx": [4], "R": [5, 6, 7]}
    index["T"] = [8, 9, 10]
    index["Tz"] = [10]
    free = sorted({j for name in params for j in index[name]})
    if not free:
        sse = float(np.sum(_residuals_for(camera, w, i) ** 2))
        return RefineResult(camera, sse, True, 0, "nothing to refine")
    if 2 * len(w) < len(free):
        raise CalibrationError(
            f"refine: {len(free)} parameters need at least {(len(free) + 1) // 2} points, "
            f"got {len(w)}"
        )

    def unpack(p: FloatArray) -> FloatArray:
        full = base.copy()
        full[free] = p
        return full

    def residuals(p: FloatArray) -> FloatArray:
        full = unpack(p)
        f, k1n, cx, cy, sx = full[:5]
        R = Rotation.from_rotvec(full[5:8]).as_matrix() @ R0
        pc = wc @ R.T + full[8:11]
        z = np.maximum(pc[:, 2], 1e-9 * max(abs(full[10]), 1e-300))
        xu = f * pc[:, :2] / z[:, None]
        xd = _distort(xu, k1n / rn2)
        return np.column_stack([cx + sx * xd[:, 0] - i[:, 0], cy + xd[:, 1] - i[:, 1]]).ravel()

    p0 = base[free]
    # Levenberg-Marquardt (MINPACK, as Willson's lmdif); m >= n is guaranteed above.
    sol = least_squares(
        residuals,
        p0,
        method="lm",
        x_scale="jac",
        ftol=1e-15,
        xtol=1e-15,
        gtol=1e-15,
        max_nfev=max_nfev,
    )
    full = unpack(sol.x)
    R = orthonormalize(Rotation.from_rotvec(full[5:8]).as_matrix() @ R0)
    try:
        cam = Camera(
            f=full[0],
            cx=full[2],
            cy=full[3],
            R=R,
            T=full[8:11] - R @ centre,
            k1=full[1] / rn2,
            sx=full[4],
            image_size=camera.image_size,
        )
    except CalibrationError as exc:
        raise CalibrationError(f"refinement diverged to an invalid camera: {exc}") from exc
    sse = float(np.sum(_residuals_for(cam, w, i) ** 2))
    if not np.isfinite(sse):
        raise CalibrationError("refinement diverged: some points project behind the camera")
    log.debug("refine %s: sse=%.6g px² nfev=%d (%s)", sorted(params), sse, sol.nfev, sol.message)
    return RefineResult(cam, sse, bool(sol.success), int(sol.nfev), str(sol.message))


# --- the whole calibration ---------------------------------------------------------------
@dataclass(frozen=True)
class TsaiResult:
    """A Tsai calibration.

    Attributes:
        camera: the final camera (refined unless ``refine=False``).
        linear_camera: the camera of the linear stages (k1 = 0).
        sse_px2: sum over points of the squared distorted-pixel error of ``camera``, px².
        rmse_px: ``sqrt(sse_px2 / n_points)``, the RMS per-point reprojection distance, px.
        n_points: number of correspondences.
        coplanar: whether the 5-unknown coplanar variant was used.
        residuals_px: (N, 2) ``camera.project(world) - image``, px.
        estimated: names of the parameters the refinement optimised.
        converged: whether the optimiser reported convergence (True without refinement).
    """

    camera: Camera
    linear_camera: Camera
    sse_px2: float
    rmse_px: float
    n_points: int
    coplanar: bool
    residuals_px: FloatArray
    estimated: tuple[str, ...]
    converged: bool


def calibrate_points(
    world: ArrayLike,
    image: ArrayLike,
    image_size: tuple[int, int] | None = None,
    principal_point: ArrayLike | None = None,
    *,
    estimate_principal_point: bool = False,
    estimate_distortion: bool = False,
    estimate_sx: bool | None = None,
    estimate_focal: bool = True,
    refine_pose: bool = True,
    refine: bool = True,
    sx: float | None = None,
) -> TsaiResult:
    """Calibrate a camera from world points and their pixels (Tsai + full refinement).

    Args:
        world: (N, 3) world points; coplanar when all Z are equal (N >= 5), otherwise
            spread in 3-D (N >= 7). Any consistent length unit; T comes out in it.
        image: (N, 2) measured pixels (u right, v down), including lens distortion.
        image_size: (W, H) px; the principal point defaults to its centre (W/2, H/2).
        principal_point: (cx, cy) px, the fixed principal point or the starting value.
        estimate_principal_point: refine cx, cy (else held at the given/default value).
        estimate_distortion: refine k1 (else k1 = 0).
        estimate_sx: refine sx; default True for non-coplanar points, False for coplanar
            ones (one plane does not separate sx from the pose).
        estimate_focal: refine f (else keep the linear-stage value).
        refine_pose: refine R and T.
        refine: run the nonlinear refinement at all (``False``: linear stages only).
        sx: the value to hold sx at (non-coplanar default: the linear estimate; coplanar: 1).
    Returns:
        TsaiResult.
    Raises:
        CalibrationError: degenerate or malformed input (the message names it).
    """
    w, i, coplanar = _check_inputs(world, image)
    size = _image_size(image_size)
    pp = _principal_point(size, principal_point)
    if estimate_sx is None:
        estimate_sx = not coplanar
    if sx is not None and (not np.isfinite(sx) or sx <= 0):
        raise CalibrationError(f"sx: must be a positive number, got {sx}")

    if coplanar and refine and estimate_principal_point and not estimate_distortion:
        # A plane's homography fixes only two constraints on the intrinsics; f, cx, cy
        # together are then determined by the distortion centre alone (Tsai, Willson).
        log.warning(
            "coplanar points with the principal point free and k1 fixed: f, cx, cy are not "
            "jointly determined; the result is one of many exact fits"
        )
    lin = linear_calibration(w, i, pp, sx=sx, image_size=size)
    cam = lin
    converged = True
    params: list[str] = []
    if refine:
        if estimate_focal:
            params.append("f")
        if estimate_distortion:
            params.append("k1")
        if estimate_principal_point:
            params += ["cx", "cy"]
        if estimate_sx:
            params.append("sx")
        if refine_pose:
            params += ["R", "T"]
        # Tsai's own intermediate step first (f, Tz, k1 with R fixed): the linear f and Tz
        # ignore distortion, and starting the full problem closer to the basin helps LM.
        first = [p for p in ("f", "k1") if p in params] + (["Tz"] if refine_pose else [])
        if first:
            cam = _refine_or_keep(cam, w, i, first)
        if params:
            res = _refine_checked(cam, w, i, params)
            cam, converged = res.camera, res.converged
    resid = _residuals_for(cam, w, i)
    sse = float(np.sum(resid**2))
    n = len(w)
    log.info(
        "Tsai %s calibration of %d points: f=%.3f px, k1=%.4g, sse=%.6g px²",
        "coplanar" if coplanar else "non-coplanar",
        n,
        cam.f,
        cam.k1,
        sse,
    )
    return TsaiResult(
        camera=cam,
        linear_camera=lin,
        sse_px2=sse,
        rmse_px=float(np.sqrt(sse / n)),
        n_points=n,
        coplanar=coplanar,
        residuals_px=resid,
        estimated=tuple(params),
        converged=converged,
    )


def _refine_checked(cam: Camera, w: FloatArray, i: FloatArray, params: list[str]) -> RefineResult:
    res = refine(cam, w, i, params)
    if not res.converged:
        log.warning("Tsai refinement did not report convergence: %s", res.message)
    return res


def _refine_or_keep(cam: Camera, w: FloatArray, i: FloatArray, params: list[str]) -> Camera:
    """The intermediate step is only a better start: keep the input if it got worse."""
    before = float(np.sum(_residuals_for(cam, w, i) ** 2))
    try:
        res = refine(cam, w, i, params)
    except CalibrationError as exc:
        log.debug("intermediate refinement skipped: %s", exc)
        return cam
    return res.camera if res.sse_px2 <= before else cam
