"""Ground truth: per-frame road-user records and per-scenario conflicts (TTC, PET).

Conflict measures use **extents**, not point masses: every road user is its oriented
footprint rectangle (length × width, centred on the footprint centre, along its heading;
pedestrians 0.5 m × 0.5 m).

- **TTC** at time t: both users keep their current velocity vectors (and headings); TTC is
  the first τ ∈ [0, 10 s] at which the rectangles overlap. It is exact: by the separating
  axis theorem the rectangles overlap iff their projections overlap on the four edge
  normals, and on each axis the overlap condition ``|c + d τ| ≤ R`` is an interval in τ.
  The scenario's TTC is the minimum over time (sampled every simulation step).
- **PET** for two users whose centre paths cross at a point X at more than 20°: the time
  from the first user's footprint leaving X to the second's footprint reaching X
  (occupancy boundaries interpolated linearly between steps). 0 means both covered X at
  once (a collision or a sideswipe).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration.camera import Camera
from rsu.sim.traffic import Track

FloatArray = NDArray[np.float64]

TTC_HORIZON_S = 10.0
PEDESTRIAN_EXTENT_M = 0.5


@dataclass(frozen=True)
class RoadUserTruth:
    """One road user in one frame.

    Attributes:
        id: track id; cls: class name.
        box: (4,) px x1, y1, x2, y2 clipped to the image, or None when out of view.
        keypoints: (12, 2) px distorted (vehicles; None for pedestrians).
        visibility: (12,) int8 2 visible / 1 occluded (self or other) / 0 out of view.
        xy: (2,) m footprint centre in the scene frame; origin_xy: (2,) m vehicle-frame
            origin (midway between the back wheels).
        heading: rad, body forward axis, counter-clockwise from scene +x.
        heading_deg: compass bearing, degrees clockwise from north.
        latlon: (2,) degrees.
        speed: m/s of the footprint centre; accel: m/s², rate of change of speed.
        length, width, height: m.
    """

    id: int
    cls: str
    box: FloatArray | None
    keypoints: FloatArray | None
    visibility: NDArray[np.int8] | None
    xy: FloatArray
    origin_xy: FloatArray
    heading: float
    heading_deg: float
    latlon: FloatArray
    speed: float
    accel: float
    length: float
    width: float
    height: float

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "id": self.id,
            "class": self.cls,
            "box": None if self.box is None else [round(float(v), 2) for v in self.box],
            "x_m": round(float(self.xy[0]), 4),
            "y_m": round(float(self.xy[1]), 4),
            "origin_m": [round(float(v), 4) for v in self.origin_xy],
            "heading_rad": round(float(self.heading), 6),
            "heading_deg": round(float(self.heading_deg), 3),
            "lat": float(self.latlon[0]),
            "lon": float(self.latlon[1]),
            "speed_mps": round(float(self.speed), 4),
            "accel_mps2": round(float(self.accel), 4),
            "length_m": round(self.length, 3),
            "width_m": round(self.width, 3),
            "height_m": round(self.height, 3),
        }
        if self.keypoints is not None and self.visibility is not None:
            d["keypoints"] = [
                [round(float(u), 2) if np.isfinite(u) else None,
                 round(float(v), 2) if np.isfinite(v) else None, int(s)]
                for (u, v), s in zip(self.keypoints, self.visibility, strict=True)
            ]
        return d


@dataclass(frozen=True)
class FrameTruth:
    """Everything true about one frame: its index, scenario time ``t`` (s), UTC epoch ``ts``
    (s), the camera that took it (sway included) and the road users."""

    index: int
    t: float
    camera: Camera
    users: list[RoadUserTruth] = field(default_factory=list)
    ts: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame": self.index,
            "t": round(self.t, 6),
            "ts": round(self.ts, 6),
            "camera": self.camera.to_dict(),
            "objects": [u.to_dict() for u in self.users],
        }

    def by_id(self, uid: int) -> RoadUserTruth | None:
        return next((u for u in self.users if u.id == uid), None)


@dataclass(frozen=True)
class Conflict:
    """A pair of road users' minimum TTC or PET over the scenario.

    Attributes:
        kind: "ttc" or "pet".
        ids: (a, b) road-user ids (for PET, a passes first).
        value_s: the minimum TTC / the PET, s.
        t: when (TTC: the time of the minimum; PET: when the second user reached X), s.
        xy: (2,) m, where (TTC: midpoint of the two users then; PET: the crossing point).
    """

    kind: str
    ids: tuple[int, int]
    value_s: float
    t: float
    xy: FloatArray

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "ids": list(self.ids), "value_s": round(self.value_s, 4),
                "t": round(self.t, 4), "x_m": round(float(self.xy[0]), 3),
                "y_m": round(float(self.xy[1]), 3)}


def _extents(track: Track) -> tuple[float, float]:
    a = track.agent
    if a.kind == "pedestrian":
        return PEDESTRIAN_EXTENT_M, PEDESTRIAN_EXTENT_M
    return a.length, a.width


def ttc_series(pa: FloatArray, ha: FloatArray, va: FloatArray, la: float, wa: float,
               pb: FloatArray, hb: FloatArray, vb: FloatArray, lb: float, wb: float,
               horizon: float = TTC_HORIZON_S) -> FloatArray:
    """TTC (s) of two oriented rectangles under constant velocity, for N instants.

    Args:
        pa, pb: (N, 2) m centres; ha, hb: (N,) rad headings; va, vb: (N, 2) m/s velocities;
        la, wa, lb, wb: lengths and widths, m.

    Returns:
        (N,) s; 0 where they overlap now, ``inf`` where they do not meet within ``horizon``.
    """
    p = pb - pa
    w = vb - va
    ua = np.column_stack([np.cos(ha), np.sin(ha)])
    na = np.column_stack([-ua[:, 1], ua[:, 0]])
    ub = np.column_stack([np.cos(hb), np.sin(hb)])
    nb = np.column_stack([-ub[:, 1], ub[:, 0]])
    lo = np.zeros(len(p))
    hi = np.full(len(p), horizon)
    for e in (ua, na, ub, nb):
        R = (np.abs(np.sum(e * ua, 1)) * la / 2 + np.abs(np.sum(e * na, 1)) * wa / 2
             + np.abs(np.sum(e * ub, 1)) * lb / 2 + np.abs(np.sum(e * nb, 1)) * wb / 2)
        c = np.sum(e * p, 1)
        d = np.sum(e * w, 1)
        moving = np.abs(d) > 1e-9
        dd = np.where(moving, d, 1.0)
        t1, t2 = (-R - c) / dd, (R - c) / dd
        a_lo = np.where(moving, np.minimum(t1, t2), np.where(np.abs(c) <= R, -np.inf, np.inf))
        a_hi = np.where(moving, np.maximum(t1, t2), np.where(np.abs(c) <= R, np.inf, -np.inf))
        lo = np.maximum(lo, a_lo)
        hi = np.minimum(hi, a_hi)
    return np.where(lo <= hi, lo, np.inf)


def _common(a: Track, b: Track, dt: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    if len(a.t) == 0 or len(b.t) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    t0, t1 = max(a.t[0], b.t[0]), min(a.t[-1], b.t[-1])
    if t1 < t0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ia = np.arange(round((t0 - a.t[0]) / dt), round((t1 - a.t[0]) / dt) + 1)
    ib = np.arange(round((t0 - b.t[0]) / dt), round((t1 - b.t[0]) / dt) + 1)
    n = min(len(ia), len(ib))
    return ia[:n], ib[:n]


def min_ttc(a: Track, b: Track, dt: float) -> tuple[float, float, FloatArray] | None:
    """Minimum TTC over the common lifetime of two tracks: (value s, time s, midpoint)."""
    ia, ib = _common(a, b, dt)
    if len(ia) == 0:
        return None
    near = np.linalg.norm(a.xy[ia] - b.xy[ib], axis=1) < 80.0
    ia, ib = ia[near], ib[near]
    if len(ia) == 0:
        return None
    la, wa = _extents(a)
    lb, wb = _extents(b)
    ttc = ttc_series(a.xy[ia], a.heading[ia], a.velocity[ia], la, wa,
                     b.xy[ib], b.heading[ib], b.velocity[ib], lb, wb)
    k = int(np.argmin(ttc))
    if not np.isfinite(ttc[k]):
        return None
    return float(ttc[k]), float(a.t[ia[k]]), (a.xy[ia[k]] + b.xy[ib[k]]) / 2


def _occupancy(track: Track, x: FloatArray, k_near: int) -> tuple[float, float] | None:
    """Time interval (s) during which ``track``'s footprint covers point ``x``, for the
    visit around row ``k_near``; boundaries interpolated linearly."""
    la, wa = _extents(track)
    rel = x - track.xy
    u = np.column_stack([np.cos(track.heading), np.sin(track.heading)])
    along = np.abs(np.sum(rel * u, 1)) - la / 2
    lat = np.abs(rel[:, 0] * -u[:, 1] + rel[:, 1] * u[:, 0]) - wa / 2
    m = np.maximum(along, lat)  # <= 0 inside
    inside = m <= 0
    if not inside[k_near]:
        # The crossing of centre paths is always covered; search the nearest inside row.
        cand = np.nonzero(inside)[0]
        if len(cand) == 0:
            return None
        k_near = int(cand[np.argmin(np.abs(cand - k_near))])
    i0 = k_near
    while i0 > 0 and inside[i0 - 1]:
        i0 -= 1
    i1 = k_near
    while i1 + 1 < len(m) and inside[i1 + 1]:
        i1 += 1
    t = track.t

    def cross(i_out: int, i_in: int) -> float:
        f = m[i_out] / (m[i_out] - m[i_in])
        return float(t[i_out] + f * (t[i_in] - t[i_out]))

    t_in = cross(i0 - 1, i0) if i0 > 0 else float(t[i0])
    t_out = cross(i1 + 1, i1) if i1 + 1 < len(m) else float(t[i1])
    return t_in, t_out


def _decimate(xy: FloatArray, spacing: float) -> NDArray[np.int64]:
    """Row indices keeping a point every ``spacing`` m of travel (plus the last)."""
    if len(xy) == 0:
        return np.zeros(0, np.int64)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(step)])
    bins = np.floor(s / spacing).astype(np.int64)
    keep = np.nonzero(np.diff(bins, prepend=-1))[0]
    if keep[-1] != len(xy) - 1:
        keep = np.append(keep, len(xy) - 1)
    return keep


def pet(a: Track, b: Track, min_angle_deg: float = 20.0) -> tuple[float, float, FloatArray,
                                                                   tuple[int, int]] | None:
    """Smallest PET over the crossings of two tracks' centre paths.

    Returns:
        (PET s, time the second reached X s, X (2,), (first id, second id)), or None.
    """
    if len(a.t) < 2 or len(b.t) < 2:
        return None
    # Crossings are found on the paths decimated to ~1 m spacing (cheap), then refined on
    # the full-rate samples around each hit.
    ia_, ib_ = _decimate(a.xy, 1.0), _decimate(b.xy, 1.0)
    pa, pb = a.xy[ia_], b.xy[ib_]
    if len(pa) < 2 or len(pb) < 2:
        return None
    lo_a, hi_a = pa.min(axis=0), pa.max(axis=0)
    lo_b, hi_b = pb.min(axis=0), pb.max(axis=0)
    if np.any(lo_a > hi_b + 1) or np.any(lo_b > hi_a + 1):
        return None
    r, s = pa[1:] - pa[:-1], pb[1:] - pb[:-1]
    denom = r[:, None, 0] * s[None, :, 1] - r[:, None, 1] * s[None, :, 0]
    nr = np.linalg.norm(r, axis=1)[:, None] * np.linalg.norm(s, axis=1)[None, :]
    ok = np.abs(denom) > np.sin(np.radians(min_angle_deg)) * np.maximum(nr, 1e-12)
    den = np.where(ok, denom, 1.0)
    ca = pb[:-1][None, :, :] - pa[:-1][:, None, :]
    ta = (ca[..., 0] * s[None, :, 1] - ca[..., 1] * s[None, :, 0]) / den
    tb = (ca[..., 0] * r[:, None, 1] - ca[..., 1] * r[:, None, 0]) / den
    hits = np.argwhere(ok & (ta >= 0) & (ta < 1) & (tb >= 0) & (tb < 1))
    best = None
    for i, j in hits:
        x = pa[i] + ta[i, j] * r[i]
        oa = _occupancy(a, x, int(ia_[i]))
        ob = _occupancy(b, x, int(ib_[j]))
        if oa is None or ob is None:
            continue
        if oa[1] <= ob[0]:
            val, t2, order = ob[0] - oa[1], ob[0], (a.agent.id, b.agent.id)
        elif ob[1] <= oa[0]:
            val, t2, order = oa[0] - ob[1], oa[0], (b.agent.id, a.agent.id)
        else:
            val, t2, order = 0.0, max(oa[0], ob[0]), (a.agent.id, b.agent.id)
        if best is None or val < best[0]:
            best = (float(val), float(t2), x, order)
    return best


def find_conflicts(tracks: dict[int, Track], dt: float, ttc_max: float = 5.0,
                   pet_max: float = 3.0) -> list[Conflict]:
    """All pairs with minimum TTC below ``ttc_max`` or PET below ``pet_max``, sorted by value."""
    ids = [k for k, tr in tracks.items() if len(tr.t) > 1]
    lo = {k: tracks[k].xy.min(axis=0) for k in ids}
    hi = {k: tracks[k].xy.max(axis=0) for k in ids}
    out: list[Conflict] = []
    for ii, ka in enumerate(ids):
        for kb in ids[ii + 1 :]:
            a, b = tracks[ka], tracks[kb]
            # Paths whose bounding boxes are far apart can have neither measure: the TTC
            # search only looks at instants closer than 80 m, PET needs a crossing.
            if np.any(lo[ka] > hi[kb] + 80.0) or np.any(lo[kb] > hi[ka] + 80.0):
                continue
            together = a.t[0] <= b.t[-1] and b.t[0] <= a.t[-1]
            r = min_ttc(a, b, dt) if together else None
            if r is not None and r[0] < ttc_max:
                out.append(Conflict("ttc", (ka, kb), r[0], r[1], r[2]))
            if np.any(lo[ka] > hi[kb] + 1.0) or np.any(lo[kb] > hi[ka] + 1.0):
                continue
            p = pet(a, b)
            if p is not None and p[0] < pet_max:
                out.append(Conflict("pet", p[3], p[0], p[1], p[2]))
    return sorted(out, key=lambda c: (c.kind, c.value_s))
