"""Predicted post-encroachment time (PET) at the crossing of two road users' paths.

Each moving road user sweeps a straight strip along its direction of travel, as wide as its
box measured across that direction. Two strips that are not parallel cross in a
parallelogram, the *conflict area*. A user's box spans its whole strip, so it occupies the
conflict area exactly while the box's along-track interval overlaps the parallelogram's
along-track extent: from the moment its front reaches the nearest vertex until its rear
passes the farthest one. PET is the time between the first user leaving the area and the
second arriving (clipped at 0 when their occupancy overlaps). Along-track motion is constant
speed ("cv") or constant along-track acceleration that stops rather than reverses ("ca").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rsu.safety.state import RoadUsers
from rsu.safety.ttc import IntArray, MotionModel, check_pairs, quadratic_roots

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PetResult:
    """PET of M pairs; NaN / inf fields where a pair has no crossing ahead of both.

    Attributes:
        pet_s: (M,) s, time from the first leaving to the second arriving (≥ 0); NaN where
            the paths do not cross ahead, or either never reaches (or never clears) the area.
        t_leave_s: (M,) s, when the first user's rear clears the conflict area.
        t_arrive_s: (M,) s, when the second user's front reaches it.
        first_is_i: (M,) bool, True where user i reaches the area first.
        point: (M, 2) m, centre of the conflict area (where the two centre lines cross).
    """

    pet_s: FloatArray
    t_leave_s: FloatArray
    t_arrive_s: FloatArray
    first_is_i: npt.NDArray[np.bool_]
    point: FloatArray


def time_to_travel(
    distance: FloatArray, speed: FloatArray, accel: FloatArray | None = None
) -> FloatArray:
    """Time to cover ``distance`` m along track from ``speed`` m/s with ``accel`` m/s².

    Arrays broadcast together. 0 where distance ≤ 0 (already there); inf where the user
    stops first (braking until rest, never reversing) or never gets there. ``accel=None`` is
    constant speed.
    """
    d = np.asarray(distance, dtype=np.float64)
    v = np.broadcast_to(np.asarray(speed, dtype=np.float64), d.shape)
    if accel is None:
        with np.errstate(divide="ignore"):
            t = np.where(v > 0.0, d / np.where(v > 0.0, v, 1.0), np.inf)
        return np.where(d <= 0.0, 0.0, t)
    acc = np.broadcast_to(np.asarray(accel, dtype=np.float64), d.shape)
    roots = quadratic_roots(0.5 * acc, v, -d)
    # a braking user is only valid before it stops (at speed/|accel|)
    with np.errstate(divide="ignore"):
        t_stop = np.where(acc < 0.0, v / np.where(acc < 0.0, -acc, 1.0), np.inf)
    ok = (roots >= 0.0) & (roots <= t_stop[..., None] + 1e-12)  # NaN compares False
    t = np.where(ok, roots, np.inf).min(axis=-1)
    return np.where(d <= 0.0, 0.0, t)


def predicted_pet(
    users: RoadUsers,
    i: IntArray,
    j: IntArray,
    *,
    model: MotionModel = "cv",
    min_speed_mps: float = 0.5,
    min_angle_deg: float = 10.0,
) -> PetResult:
    """PET at the crossing point of each pair's predicted straight paths.

    Args:
        users: the road users.
        i, j: (M,) pair indices.
        model: "cv" (current speed) or "ca" (along-track acceleration, stop at rest).
        min_speed_mps: a user slower than this has no path (PET NaN).
        min_angle_deg: paths closer to parallel than this (or antiparallel) do not cross
            in a useful area; those pairs get NaN (TTC covers them).

    Returns:
        :class:`PetResult` for the M pairs.
    """
    i, j = check_pairs(users, i, j)
    m = i.size
    speed = users.speed
    moving = speed >= min_speed_mps
    u = np.zeros_like(users.v)
    u[moving] = users.v[moving] / speed[moving, None]
    # sin of the angle between the two paths
    det = u[i, 0] * u[j, 1] - u[i, 1] * u[j, 0]
    crossing = moving[i] & moving[j] & (np.abs(det) >= np.sin(np.radians(min_angle_deg)))
    pet = np.full(m, np.nan)
    t_leave = np.full(m, np.nan)
    t_arrive = np.full(m, np.nan)
    first_is_i = np.zeros(m, dtype=bool)
    point = np.full((m, 2), np.nan)
    rows = np.nonzero(crossing)[0]
    if rows.size:
        res = _pet_crossing(users, i[rows], j[rows], u, speed, det[rows], model)
        pet[rows], t_leave[rows], t_arrive[rows], first_is_i[rows], point[rows] = res
    return PetResult(
        pet_s=pet, t_leave_s=t_leave, t_arrive_s=t_arrive, first_is_i=first_is_i, point=point
    )


def _pet_crossing(
    users: RoadUsers,
    i: IntArray,
    j: IntArray,
    u: FloatArray,
    speed: FloatArray,
    det: FloatArray,
    model: MotionModel,
) -> tuple[FloatArray, FloatArray, FloatArray, npt.NDArray[np.bool_], FloatArray]:
    """PET fields of pairs whose paths cross (all rows valid for the geometry)."""
    # box extents along and across the direction of travel
    theta = users.heading - np.arctan2(u[:, 1], u[:, 0])
    c, s = np.abs(np.cos(theta)), np.abs(np.sin(theta))
    e_par = 0.5 * (users.length * c + users.width * s)
    e_perp = 0.5 * (users.length * s + users.width * c)
    ui, uj = u[i], u[j]
    ni = np.stack([-ui[:, 1], ui[:, 0]], axis=1)
    nj = np.stack([-uj[:, 1], uj[:, 0]], axis=1)
    xi, xj = users.xy[i], users.xy[j]
    # the strips |n·(x − x0)| ≤ e_perp; their corners solve ni·x = ri, nj·x = rj
    bi = np.einsum("md,md->m", ni, xi)
    bj = np.einsum("md,md->m", nj, xj)
    si = np.array([-1.0, -1.0, 1.0, 1.0, 0.0])  # four corners, then the centre
    sj = np.array([-1.0, 1.0, -1.0, 1.0, 0.0])
    ri = bi[:, None] + si * e_perp[i, None]
    rj = bj[:, None] + sj * e_perp[j, None]
    d = det[:, None]
    px = (ri * nj[:, 1:2] - ni[:, 1:2] * rj) / d
    py = (ni[:, 0:1] * rj - ri * nj[:, 0:1]) / d  # (M, 5) Cramer's rule
    sig_i = (px[:, :4] - xi[:, 0:1]) * ui[:, 0:1] + (py[:, :4] - xi[:, 1:2]) * ui[:, 1:2]
    sig_j = (px[:, :4] - xj[:, 0:1]) * uj[:, 0:1] + (py[:, :4] - xj[:, 1:2]) * uj[:, 1:2]
    # along-track distances: front to the near edge (enter), rear past the far edge (leave)
    dist = np.stack(
        [
            sig_i.min(axis=1) - e_par[i],
            sig_i.max(axis=1) + e_par[i],
            sig_j.min(axis=1) - e_par[j],
            sig_j.max(axis=1) + e_par[j],
        ],
        axis=1,
    )
    sp = np.stack([speed[i], speed[i], speed[j], speed[j]], axis=1)
    if model == "ca":
        ai = np.einsum("md,md->m", users.a[i], ui)
        aj = np.einsum("md,md->m", users.a[j], uj)
        times = time_to_travel(dist, sp, np.stack([ai, ai, aj, aj], axis=1))
    else:
        times = time_to_travel(dist, sp)
    t_in_i, t_out_i, t_in_j, t_out_j = times.T
    # a user already past the area (rear beyond it) has no conflict ahead
    ahead = (dist[:, 1] > 0.0) & (dist[:, 3] > 0.0)
    first_is_i = t_in_i <= t_in_j
    t_leave = np.where(first_is_i, t_out_i, t_out_j)
    t_arrive = np.where(first_is_i, t_in_j, t_in_i)
    valid = ahead & np.isfinite(t_leave) & np.isfinite(t_arrive)
    with np.errstate(invalid="ignore"):
        pet = np.where(valid, np.maximum(t_arrive - t_leave, 0.0), np.nan)
    point = np.stack([px[:, 4], py[:, 4]], axis=1)
    return (
        pet,
        np.where(valid, t_leave, np.nan),
        np.where(valid, t_arrive, np.nan),
        first_is_i,
        point,
    )
