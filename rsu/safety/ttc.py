"""Time to collision (TTC) between pairs of road users, with their extents.

Two families, both vectorised over M pairs:

**Closed forms for discs** (point masses grown by a radius). With relative position
``p = x_j - x_i``, relative velocity ``w`` and relative acceleration ``b``, contact happens when
``|d(t)| = R`` (R = r_i + r_j):

- constant velocity (CV): ``d(t) = p + w t`` gives the quadratic
  ``(w·w) t² + 2 (p·w) t + (p·p − R²) = 0`` (:func:`ttc_disc_cv`);
- constant acceleration (CA, seed 000's generalised TTC, equations of motion
  ``s = u t + ½ a t²``): ``d(t) = p + w t + ½ b t²`` gives the quartic
  ``¼(b·b) t⁴ + (b·w) t³ + (w·w + p·b) t² + 2(p·w) t + (p·p − R²) = 0``
  (:func:`ttc_disc_ca`).

The TTC is the smallest root t ≥ 0 (0 when the discs already overlap, ``inf`` when they never
touch).

**Oriented rectangles** (:func:`ttc_boxes`, the one the engine uses). Two boxes that translate
without turning overlap exactly when their centre offset ``d(t)`` lies in the Minkowski sum of
the two boxes, a convex octagon whose edge normals are the four box axes. By the
separating-axis theorem the overlap condition is ``|n_k · d(t)| ≤ h_k`` for the four axes
``n_k`` with ``h_k`` the sum of the two boxes' half-extents along ``n_k``. For CV and CA each
``n_k · d(t)`` is a polynomial of degree ≤ 2, so the first instant of contact is either 0 or
one of the (at most 16) roots of ``n_k · d(t) = ±h_k``: the smallest root at which all four
conditions hold is the exact first contact time (no time stepping, no iteration).

With a velocity margin δ (``ttc_boxes(..., velocity_margin_mps=δ)``) the half-widths shrink
as ``h_k − δ t``: the Minkowski sum eroded by a disc of radius δ t, so the root is the first
instant at which contact holds for *any* relative-velocity error up to δ — still exact, the
roots of ``n_k · d(t) = ±(h_k − δ t)`` are quadratics again.

Motion model under CA: a road user whose acceleration opposes its velocity (``v·a < 0``)
brakes; rather than let it reverse (what a constant acceleration would predict), it follows
CA until ``t_stop = −(v·a)/|a|²`` — the instant its speed stops falling, exactly zero when
``a`` is antiparallel to ``v`` — and then stays where it is (``stop_at_rest=True``). This
splits a pair's horizon into at most three segments, each a CA polynomial again. Headings are
held fixed over the horizon (boxes translate, they do not turn).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt

from rsu.errors import InputError
from rsu.safety.state import RoadUsers, stop_times

__all__ = [
    "check_pairs",
    "circumradius",
    "first_contact_slabs",
    "minkowski_slabs",
    "motion_segments",
    "predict_xy",
    "quadratic_roots",
    "stop_times",
    "ttc_boxes",
    "ttc_disc_ca",
    "ttc_disc_cv",
    "ttc_discs",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
MotionModel = Literal["cv", "ca"]

#: Slack in metres when checking that a candidate root satisfies every slab condition; it
#: absorbs rounding of the root itself (roots are exact up to float error).
_SLAB_TOL_M = 1e-7


def quadratic_roots(a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """Real roots of ``a t² + b t + c = 0``, elementwise.

    Args:
        a, b, c: (...) coefficients; ``a = 0`` degrades to the linear root.

    Returns:
        (..., 2) real roots, NaN where a root does not exist (complex pair, or a = b = 0).
        Uses the cancellation-free form ``q = −½(b + sign(b)√Δ)``, roots ``q/a`` and ``c/q``.
    """
    a, b, c = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float), np.asarray(c, float))
    disc = b * b - 4.0 * a * c
    sign_b = np.where(b >= 0.0, 1.0, -1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = -0.5 * (b + sign_b * np.sqrt(np.where(disc >= 0.0, disc, np.nan)))
        r1 = np.where(a != 0.0, q / a, np.nan)
        r2 = np.where(q != 0.0, c / q, np.where(a != 0.0, 0.0, np.nan))
    # a = 0: the only root is the linear one, c/q = −c/b (r2); disc < 0 leaves both NaN.
    r = np.stack([r1, r2], axis=-1)
    r[~np.isfinite(r)] = np.nan
    return r


def _poly_eval(coeffs: FloatArray, t: FloatArray) -> FloatArray:
    """Horner evaluation; coeffs (M, K+1) highest power first, t (M, R) -> (M, R)."""
    out = np.zeros_like(t)
    for k in range(coeffs.shape[1]):
        out = out * t + coeffs[:, k : k + 1]
    return out


def _smallest_nonneg_root(coeffs: FloatArray, t_max: float) -> FloatArray:
    """Smallest real root in [0, t_max] of each row's polynomial, ``inf`` where none.

    Args:
        coeffs: (M, K+1) coefficients, highest power first, K ≤ 4.
        t_max: s, upper end of the interval of interest (scales the degree test).

    Rows whose leading coefficients are negligible over [0, t_max] are solved at the lower
    degree (the CA quartic becomes the CV quadratic when b = 0). Degrees 3 and 4 use the
    eigenvalues of the batched companion matrix, then two Newton steps on the real parts.
    """
    m, k1 = coeffs.shape
    deg_max = k1 - 1
    out = np.full(m, np.inf)
    scale = np.maximum(t_max, 1e-9) ** np.arange(deg_max, -1, -1)
    mag = np.abs(coeffs) * scale
    big = mag > 1e-12 * np.max(mag, axis=1, keepdims=True)
    # effective degree: highest power whose term is not negligible on [0, t_max]
    first = np.argmax(big, axis=1)
    degree = np.where(np.any(big, axis=1), deg_max - first, 0)
    for d in range(1, deg_max + 1):
        rows = np.nonzero(degree == d)[0]
        if rows.size == 0:
            continue
        c = coeffs[rows, deg_max - d :]
        if d <= 2:
            a = c[:, 0] if d == 2 else np.zeros(rows.size)
            roots = quadratic_roots(a, c[:, -2], c[:, -1])
        else:
            monic = c[:, 1:] / c[:, :1]
            comp = np.zeros((rows.size, d, d))
            comp[:, 0, :] = -monic
            comp[:, np.arange(1, d), np.arange(d - 1)] = 1.0
            ev = np.linalg.eigvals(comp)
            real = np.abs(ev.imag) <= 1e-6 * np.maximum(1.0, np.abs(ev.real))
            roots = np.where(real, ev.real, np.nan)
            deriv = c[:, :-1] * np.arange(d, 0, -1)
            for _ in range(2):
                f = _poly_eval(c, np.nan_to_num(roots))
                df = _poly_eval(deriv, np.nan_to_num(roots))
                with np.errstate(invalid="ignore", divide="ignore"):
                    step = np.where(np.abs(df) > 0, f / df, 0.0)
                roots = roots - np.where(np.abs(step) < 1e-3 * (1.0 + np.abs(roots)), step, 0.0)
            # a complex pair with a tiny imaginary part is only a root if f really vanishes
            # there (grazing contact), not a near miss
            fval = np.abs(_poly_eval(c, np.nan_to_num(roots)))
            tol = 1e-9 * np.max(np.abs(c) * scale[deg_max - d :], axis=1, keepdims=True)
            roots = np.where(fval <= tol, roots, np.nan)
        ok = np.isfinite(roots) & (roots >= 0.0) & (roots <= t_max)
        out[rows] = np.min(np.where(ok, roots, np.inf), axis=1)
    return out


def _check_relative(p: FloatArray, *others: FloatArray) -> FloatArray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise InputError(f"relative position: expected shape (M, 2), got {p.shape}")
    for o in others:
        if np.shape(o) != p.shape:
            raise InputError(f"relative motion: expected shape {p.shape}, got {np.shape(o)}")
    return p


def ttc_disc_cv(p: FloatArray, w: FloatArray, radius: FloatArray | float) -> FloatArray:
    """TTC of two discs under constant velocity (closed-form quadratic).

    Args:
        p: (M, 2) m, centre of j minus centre of i.
        w: (M, 2) m/s, velocity of j minus velocity of i.
        radius: (M,) or scalar m, sum of the two radii.

    Returns:
        (M,) s, first time ``|p + w t| = radius`` with t ≥ 0; 0 if overlapping now; inf if
        never.
    """
    p = _check_relative(p, w)
    w = np.asarray(w, dtype=np.float64)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), p.shape[:1])
    c = np.einsum("md,md->m", p, p) - r * r
    roots = quadratic_roots(np.einsum("md,md->m", w, w), 2.0 * np.einsum("md,md->m", p, w), c)
    ok = np.isfinite(roots) & (roots >= 0.0)
    ttc = np.min(np.where(ok, roots, np.inf), axis=1)
    return np.where(c <= 0.0, 0.0, ttc)


def ttc_disc_ca(
    p: FloatArray,
    w: FloatArray,
    b: FloatArray,
    radius: FloatArray | float,
    horizon_s: float = 10.0,
) -> FloatArray:
    """TTC of two discs under constant acceleration (closed-form quartic, seed 000).

    Args:
        p: (M, 2) m, relative position (j − i).
        w: (M, 2) m/s, relative velocity.
        b: (M, 2) m/s², relative acceleration.
        radius: (M,) or scalar m, sum of the two radii.
        horizon_s: s, roots beyond it are ignored (and it sets the scale that decides when
            the quartic degrades to lower degree).

    Returns:
        (M,) s, first t in [0, horizon_s] with ``|p + w t + ½ b t²| = radius``; 0 if
        overlapping now; inf if none. Pure CA: no stopping (see :func:`ttc_boxes`).
    """
    p = _check_relative(p, w, b)
    w = np.asarray(w, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), p.shape[:1])

    def dot(x: FloatArray, y: FloatArray) -> FloatArray:
        return np.einsum("md,md->m", x, y)

    c0 = dot(p, p) - r * r
    coeffs = np.stack(
        [0.25 * dot(b, b), dot(b, w), dot(w, w) + dot(p, b), 2.0 * dot(p, w), c0], axis=1
    )
    ttc = _smallest_nonneg_root(coeffs, horizon_s)
    return np.where(c0 <= 0.0, 0.0, ttc)


def minkowski_slabs(users: RoadUsers, i: IntArray, j: IntArray) -> tuple[FloatArray, FloatArray]:
    """Separating axes of box pairs and the half-widths of their Minkowski sum.

    Args:
        users: the road users.
        i, j: (M,) indices of the pairs.

    Returns:
        normals (M, 4, 2) unit axes (forward and left of i, then of j); half (M, 4) m, the
        sum of both boxes' half-extents along each axis. The boxes overlap iff
        ``|normals[m, k] · (x_j − x_i)| ≤ half[m, k]`` for all k.
    """
    f = users.forward
    left = np.stack([-f[:, 1], f[:, 0]], axis=1)
    normals = np.stack([f[i], left[i], f[j], left[j]], axis=1)
    hl, hw = 0.5 * users.length, 0.5 * users.width

    def support(idx: IntArray) -> FloatArray:
        # half-extent of box idx along each of the 4 axes
        return hl[idx, None] * np.abs(np.einsum("mkd,md->mk", normals, f[idx])) + hw[
            idx, None
        ] * np.abs(np.einsum("mkd,md->mk", normals, left[idx]))

    return normals, support(i) + support(j)


def first_contact_slabs(
    normals: FloatArray,
    half: FloatArray,
    c0: FloatArray,
    c1: FloatArray,
    c2: FloatArray,
    duration: FloatArray,
    shrink_mps: FloatArray | float = 0.0,
) -> FloatArray:
    """First τ in [0, duration] at which ``d(τ) = c0 + c1 τ + c2 τ²`` is inside all slabs.

    Args:
        normals: (M, K, 2) unit slab normals; half: (M, K) m slab half-widths at τ = 0.
        c0, c1, c2: (M, 2) polynomial coefficients of the centre offset (m, m/s, m/s²).
        duration: (M,) s, length of the interval.
        shrink_mps: (M,) or scalar m/s ≥ 0, the half-widths shrink as ``h_k − shrink τ``
            (see :func:`ttc_boxes`' ``velocity_margin_mps``); 0: fixed slabs.

    Returns:
        (M,) s, first contact time τ, inf where none in the interval. Exact: candidates are
        τ = 0 and the roots of ``n_k · d(τ) = ±(h_k − shrink τ)``; the first candidate
        satisfying every slab is the first contact (the inside set is closed, so contact
        starts on a root).
    """
    q0 = np.einsum("mkd,md->mk", normals, c0)
    q1 = np.einsum("mkd,md->mk", normals, c1)
    q2 = np.einsum("mkd,md->mk", normals, c2)
    rate = np.broadcast_to(np.asarray(shrink_mps, dtype=np.float64), q0.shape[:1])[:, None]
    inside0 = np.all(np.abs(q0) <= half + _SLAB_TOL_M, axis=1)
    # one quadratic per axis and sign: n_k·d(τ) = +(h_k − rate τ) and = −(h_k − rate τ)
    roots = quadratic_roots(
        np.concatenate([q2, q2], axis=1),
        np.concatenate([q1 + rate, q1 - rate], axis=1),
        np.concatenate([q0 - half, q0 + half], axis=1),
    ).reshape(q0.shape[0], -1)  # (M, 4K)
    cand_ok = (roots >= 0.0) & (roots <= duration[:, None])  # NaN compares False
    tau = np.where(cand_ok, roots, 0.0)[:, :, None]
    q = q0[:, None, :] + tau * (q1[:, None, :] + tau * q2[:, None, :])  # (M, 4K, K)
    h = half[:, None, :] - rate[:, :, None] * tau
    inside = (np.abs(q) <= h + _SLAB_TOL_M).all(axis=2) & cand_ok
    first = np.where(inside, roots, np.inf).min(axis=1)
    return np.where(inside0, 0.0, first)


def _may_touch(
    c0: FloatArray, c1: FloatArray, c2: FloatArray, duration: FloatArray, radius: FloatArray
) -> npt.NDArray[np.bool_]:
    """(M,) bool, False where the offset provably stays farther than ``radius`` on
    [0, duration]: ``|d(τ)| ≥ |c0 + c1 τ| − |c2| τ² ≥ (closest approach of the linear part)
    − |c2| duration²``."""
    w2 = np.einsum("md,md->m", c1, c1)
    with np.errstate(invalid="ignore", divide="ignore"):
        tau = np.where(w2 > 0.0, -np.einsum("md,md->m", c0, c1) / w2, 0.0)
    tau = np.clip(tau, 0.0, duration)
    dmin = np.hypot(*(c0 + c1 * tau[:, None]).T)
    return dmin - np.hypot(*c2.T) * duration * duration <= radius + 1e-6


def _state_at(
    x: FloatArray, v: FloatArray, a: FloatArray, t_stop: FloatArray, t: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Position, velocity, acceleration (M, 2) at times t (M,) under CA-until-stop."""
    te = np.minimum(t, t_stop)[:, None]
    moving = (t < t_stop)[:, None]
    pos = x + v * te + 0.5 * a * te * te
    vel = np.where(moving, v + a * t[:, None], 0.0)
    acc = np.where(moving, a, 0.0)
    return pos, vel, acc


def motion_segments(
    users: RoadUsers,
    i: IntArray,
    j: IntArray,
    *,
    model: MotionModel,
    horizon_s: float,
    stop_at_rest: bool = True,
) -> list[tuple[IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]]:
    """Split each pair's horizon into pieces on which the centre offset is a polynomial.

    Returns:
        up to three tuples ``(rows (R,), t_start (R,), duration (R,), c0, c1, c2 (R, 2))`` in
        time order: for pairs ``rows`` (indices into i, j),
        ``x_j(t) − x_i(t) = c0 + c1 τ + c2 τ²`` for ``τ = t − t_start`` in ``[0, duration]``.
        The first piece covers every pair; later ones only pairs where a user stops inside
        the horizon.
    """
    m = i.shape[0]
    if model == "cv":
        a = np.zeros_like(users.a)
        t_stop = np.full(len(users), np.inf)
    elif model == "ca":
        a = users.a
        t_stop = users.stop_time if stop_at_rest else np.full(len(users), np.inf)
    else:
        raise InputError(f"motion model: expected 'cv' or 'ca', got {model!r}")
    if model == "cv" or not stop_at_rest:
        edges = [np.zeros(m), np.full(m, horizon_s)]
    else:
        s1 = np.minimum(np.minimum(t_stop[i], t_stop[j]), horizon_s)
        s2 = np.minimum(np.maximum(t_stop[i], t_stop[j]), horizon_s)
        edges = [np.zeros(m), s1, s2, np.full(m, horizon_s)]
    segments = []
    for k in range(len(edges) - 1):
        rows = np.arange(m) if k == 0 else np.nonzero(edges[k + 1] > edges[k])[0]
        if rows.size == 0:
            continue
        t0, ii, jj = edges[k][rows], i[rows], j[rows]
        if k == 0:  # at t = 0 everyone still has its current state (stop times are > 0)
            pi, vi, ai = users.xy[ii], users.v[ii], a[ii]
            pj, vj, aj = users.xy[jj], users.v[jj], a[jj]
        else:
            pi, vi, ai = _state_at(users.xy[ii], users.v[ii], a[ii], t_stop[ii], t0)
            pj, vj, aj = _state_at(users.xy[jj], users.v[jj], a[jj], t_stop[jj], t0)
        dur = edges[k + 1][rows] - t0
        segments.append((rows, t0, dur, pj - pi, vj - vi, 0.5 * (aj - ai)))
    return segments


def check_pairs(users: RoadUsers, i: IntArray, j: IntArray) -> tuple[IntArray, IntArray]:
    """Validated (M,) int64 pair index arrays into ``users``."""
    i = np.asarray(i, dtype=np.int64).reshape(-1)
    j = np.asarray(j, dtype=np.int64).reshape(-1)
    if i.shape != j.shape:
        raise InputError(f"pair indices: i has shape {i.shape}, j has {j.shape}")
    n = len(users)
    if i.size and (min(i.min(), j.min()) < 0 or max(i.max(), j.max()) >= n):
        raise InputError(f"pair indices: out of range for {n} road users")
    return i, j


def ttc_boxes(
    users: RoadUsers,
    i: IntArray,
    j: IntArray,
    *,
    model: MotionModel = "ca",
    horizon_s: float = 10.0,
    stop_at_rest: bool = True,
    velocity_margin_mps: float = 0.0,
) -> FloatArray:
    """Exact first-contact time of pairs of oriented boxes.

    Args:
        users: the road users (boxes ``length`` × ``width`` along ``heading``).
        i, j: (M,) indices of the pairs.
        model: "cv" ignores accelerations; "ca" uses them (seed 000).
        horizon_s: s, contacts later than this are reported as inf.
        stop_at_rest: under "ca", a braking user stops instead of reversing.
        velocity_margin_mps: m/s ≥ 0, δ. With δ > 0 the result is the first time at which
            the boxes overlap *whatever* error up to δ the relative velocity has: an error e
            moves the offset by e t, so contact is certain when d(t) lies in the Minkowski
            sum eroded by a disc of radius δ t — for a convex polygon, every edge moved in
            by δ t, i.e. the slabs ``|n_k · d(t)| ≤ h_k − δ t``. A contact that needs the
            velocities to be exact to better than δ (a side-swipe from a few tenths of a
            m/s of sideways filter noise) comes later or not at all; a head-on closing at
            speed c is delayed by only the factor c / (c − δ). 0: the plain TTC.

    Returns:
        (M,) s, time of first contact in [0, horizon_s]; 0 if the boxes overlap now; inf if
        none within the horizon.
    """
    i, j = check_pairs(users, i, j)
    if not (np.isfinite(velocity_margin_mps) and velocity_margin_mps >= 0.0):
        raise InputError(
            f"ttc_boxes: velocity_margin_mps must be finite and >= 0, got {velocity_margin_mps}"
        )
    if i.size == 0:
        return np.zeros(0)
    r = circumradius(users)
    radius = r[i] + r[j]  # the Minkowski sum of the boxes lies inside this disc
    rows, starts, parts = [], [], []
    for seg_rows, t0, dur, c0, c1, c2 in motion_segments(
        users, i, j, model=model, horizon_s=horizon_s, stop_at_rest=stop_at_rest
    ):
        # only where the circumscribed discs can meet
        idx = np.nonzero(_may_touch(c0, c1, c2, dur, radius[seg_rows]))[0]
        rows.append(seg_rows[idx])
        starts.append(t0[idx])
        parts.append((dur[idx], c0[idx], c1[idx], c2[idx]))
    out = np.full(i.size, np.inf)
    idx = np.concatenate(rows)
    if idx.size == 0:
        return out
    # all pieces of all pairs in one vectorised call; the earliest contact wins
    normals, half = minkowski_slabs(users, i[idx], j[idx])
    dur, c0, c1, c2 = (np.concatenate(x) for x in zip(*parts, strict=True))
    t0 = np.concatenate(starts)
    # a piece starting at t0 sees slabs already shrunk by δ t0 (the margin grows with the
    # time from now, not from the start of the piece)
    half = half - velocity_margin_mps * t0[:, None]
    t = t0 + first_contact_slabs(normals, half, c0, c1, c2, dur, velocity_margin_mps)
    np.minimum.at(out, idx, t)
    return out


def circumradius(users: RoadUsers) -> FloatArray:
    """(N,) m, radius of the disc circumscribing each box (½√(L² + W²))."""
    return 0.5 * np.hypot(users.length, users.width)


def ttc_discs(
    users: RoadUsers,
    i: IntArray,
    j: IntArray,
    *,
    model: MotionModel = "ca",
    horizon_s: float = 10.0,
    stop_at_rest: bool = True,
) -> FloatArray:
    """TTC of the boxes' circumscribed discs: a lower bound of :func:`ttc_boxes`.

    Same arguments and motion model as :func:`ttc_boxes`; each segment uses the closed-form
    quartic (quadratic for CV). The disc contains the box, so discs touch no later than boxes.
    """
    i, j = check_pairs(users, i, j)
    if i.size == 0:
        return np.zeros(0)
    r = circumradius(users)
    radius = r[i] + r[j]
    out = np.full(i.size, np.inf)
    for rows, t0, dur, c0, c1, c2 in motion_segments(
        users, i, j, model=model, horizon_s=horizon_s, stop_at_rest=stop_at_rest
    ):
        t = ttc_disc_ca(c0, c1, 2.0 * c2, radius[rows], horizon_s=horizon_s)
        np.minimum.at(out, rows, np.where(t <= dur, t0 + t, np.inf))
    return out


def predict_xy(
    users: RoadUsers,
    idx: IntArray,
    t: FloatArray,
    *,
    model: MotionModel = "ca",
    stop_at_rest: bool = True,
) -> FloatArray:
    """(M, 2) m, predicted centres of users ``idx`` (M,) at times ``t`` (M,) s, with the same
    motion model as :func:`ttc_boxes`."""
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    t = np.broadcast_to(np.asarray(t, dtype=np.float64), idx.shape)
    if model == "cv":
        return users.xy[idx] + users.v[idx] * t[:, None]
    t_stop = users.stop_time if stop_at_rest else np.full(len(users), np.inf)
    pos, _, _ = _state_at(users.xy[idx], users.v[idx], users.a[idx], t_stop[idx], t)
    return pos
