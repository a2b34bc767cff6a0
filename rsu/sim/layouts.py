"""Road layouts: lanes as arc-length paths, markings, crosswalks, signals.

All coordinates are metres in the scene frame of the scenario's camera (DESIGN.md: ground
z = 0, origin below the camera, y along the optical axis). A layout is built in its own
frame and placed with a rigid transform (``origin``, ``rotation_deg``). Traffic drives on
the right.

Three kinds:

- ``straight``: a multi-lane road, both directions, optional median.
- ``curve``: the same cross-section along straight–arc–straight (constant-radius bend).
- ``intersection``: two such roads crossing, with stop lines, crosswalks, a signal cycle
  and turning movements (left, through, right) whose connectors are cubic Bézier curves
  from the stop line to the far side of the crossing (near-circular arcs: about 8 m for a
  right turn, 20 m for a left turn with two lanes, like real kerb returns).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rsu.errors import ConfigError

FloatArray = NDArray[np.float64]


class Path:
    """A polyline parametrised by arc length, with heading and curvature.

    Args:
        points: (N, 2) m, N ≥ 2, consecutive points distinct (sampled densely for curves).
    """

    def __init__(self, points: FloatArray) -> None:
        pts = np.asarray(points, dtype=np.float64)
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6
        pts = pts[keep]
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ConfigError(f"path: need (N >= 2, 2) distinct points, got {pts.shape}")
        self.points = pts
        seg = np.diff(pts, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
        h = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        # Heading at vertices: mean of the adjacent segments' headings.
        hv = np.concatenate([[h[0]], (h[:-1] + h[1:]) / 2, [h[-1]]])
        self._heading = hv
        ds = np.gradient(self.s)
        self._curv = np.gradient(hv) / np.maximum(ds, 1e-9)
        # Plain lists for the scalar fast path used by the traffic loop.
        self._length = float(self.s[-1])
        self._sl = self.s.tolist()
        self._xl = pts[:, 0].tolist()
        self._yl = pts[:, 1].tolist()
        self._hl = hv.tolist()
        self._kl = self._curv.tolist()

    def sample(self, s: float) -> tuple[float, float, float, float]:
        """(x, y, heading, curvature) at one arc length (scalar fast path of the methods
        below; straight extrapolation beyond the ends)."""
        sl = self._sl
        if s < 0.0 or s > sl[-1]:
            end = 0 if s < 0.0 else -1
            h = self._hl[end]
            ds = s - sl[end]
            return (self._xl[end] + ds * math.cos(h), self._yl[end] + ds * math.sin(h), h,
                    0.0)
        i = min(bisect.bisect_right(sl, s) - 1, len(sl) - 2)
        f = (s - sl[i]) / (sl[i + 1] - sl[i])
        x = self._xl[i] + f * (self._xl[i + 1] - self._xl[i])
        y = self._yl[i] + f * (self._yl[i + 1] - self._yl[i])
        h = self._hl[i] + f * (self._hl[i + 1] - self._hl[i])
        k = self._kl[i] + f * (self._kl[i + 1] - self._kl[i])
        return x, y, h, k

    @property
    def length(self) -> float:
        """Total arc length, m."""
        return self._length

    def point(self, s: FloatArray | float) -> FloatArray:
        """(M, 2) m at arc lengths ``s`` (clamped to the path; linear beyond its ends)."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        out = np.column_stack([x, y])
        # Extrapolate straight beyond the ends so spawn/exit margins are well defined.
        for end, sel in ((0, s < 0), (-1, s > self.length)):
            if np.any(sel):
                h = self._heading[end]
                ref = self.s[end]
                out[sel] = self.points[end] + (s[sel] - ref)[:, None] * np.array(
                    [np.cos(h), np.sin(h)]
                )
        return out

    def heading(self, s: FloatArray | float) -> FloatArray:
        """(M,) rad, counter-clockwise from +x."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        return np.interp(s, self.s, self._heading)

    def curvature(self, s: FloatArray | float) -> FloatArray:
        """(M,) 1/m, positive turning left."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        return np.interp(s, self.s, self._curv)

    def offset(self, d: float) -> Path:
        """The parallel path ``d`` m to the left."""
        n = np.column_stack([-np.sin(self._heading), np.cos(self._heading)])
        return Path(self.points + d * n)

    def reversed(self) -> Path:
        return Path(self.points[::-1].copy())

    def project(self, xy: FloatArray) -> tuple[float, float]:
        """Arc length of the nearest point to ``xy`` (2,) and the signed lateral offset (m,
        positive left)."""
        p = self.points
        a, b = p[:-1], p[1:]
        ab = b - a
        t = np.clip(np.sum((xy - a) * ab, axis=1) / np.sum(ab * ab, axis=1), 0, 1)
        q = a + t[:, None] * ab
        d2 = np.sum((xy - q) ** 2, axis=1)
        k = int(np.argmin(d2))
        s = self.s[k] + t[k] * np.linalg.norm(ab[k])
        h = np.arctan2(ab[k, 1], ab[k, 0])
        lat = -np.sin(h) * (xy[0] - q[k, 0]) + np.cos(h) * (xy[1] - q[k, 1])
        return float(s), float(lat)


def _line(a: FloatArray, b: FloatArray, step: float = 2.0) -> FloatArray:
    n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
    return a + np.linspace(0, 1, n)[:, None] * (b - a)


def _bezier(p0: FloatArray, h0: float, p3: FloatArray, h3: float, step: float = 0.4) -> FloatArray:
    """Cubic Bézier from ``p0`` heading ``h0`` to ``p3`` heading ``h3`` with the handle
    length of the best circular-arc approximation, ``(4/3) tan(θ/4) r`` (θ the heading
    change, r the radius of the arc through both ends)."""
    chord = np.linalg.norm(p3 - p0)
    theta = abs(float(np.angle(np.exp(1j * (h3 - h0)))))
    if theta < 1e-6:
        k = chord / 3
    else:
        r = chord / (2 * np.sin(theta / 2))
        k = 4 / 3 * np.tan(theta / 4) * r
    p1 = p0 + k * np.array([np.cos(h0), np.sin(h0)])
    p2 = p3 - k * np.array([np.cos(h3), np.sin(h3)])
    n = max(8, int(np.ceil(1.6 * chord / step)))
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3


@dataclass
class Lane:
    """A drivable segment: vehicles move along ``path`` in increasing arc length.

    Attributes:
        id: unique name, e.g. ``"N1"`` (northbound lane 1) or ``"S>W"`` (a connector).
        path: centre line.
        width: m.
        speed_limit: m/s.
        stop_s: arc length of the stop line, or None.
        signal: signal group name controlling the stop line, or None.
        next: lanes a route may continue on.
        left, right: neighbouring lanes in the same direction (lane changes).
        kind: "lane" | "connector".
        movement: for connectors, "left" | "through" | "right".
    """

    id: str
    path: Path
    width: float
    speed_limit: float
    stop_s: float | None = None
    signal: str | None = None
    next: list[str] = field(default_factory=list)
    left: str | None = None
    right: str | None = None
    kind: str = "lane"
    movement: str | None = None


@dataclass(frozen=True)
class Marking:
    """A painted line: ``points`` (N, 2), ``width`` m, ``dashed``, ``color`` "white"/"yellow"."""

    points: FloatArray
    width: float = 0.15
    dashed: bool = False
    color: str = "white"


@dataclass(frozen=True)
class Crosswalk:
    """A zebra crossing: centre line ``a → b`` (kerb to kerb) and ``width`` m."""

    a: FloatArray
    b: FloatArray
    width: float = 4.0


@dataclass
class SignalPlan:
    """Fixed-time signal cycle: phases of (groups that are green, green seconds).

    Each phase is followed by ``yellow`` s of yellow and ``all_red`` s of red for all.
    """

    phases: list[tuple[tuple[str, ...], float]]
    yellow: float = 3.0
    all_red: float = 2.0
    offset: float = 0.0

    @property
    def cycle(self) -> float:
        return sum(g + self.yellow + self.all_red for _, g in self.phases)

    def state(self, group: str, t: float) -> str:
        """"green", "yellow" or "red" for ``group`` at time ``t`` (s)."""
        tc = (t + self.offset) % self.cycle
        for groups, g in self.phases:
            if tc < g:
                return "green" if group in groups else "red"
            tc -= g
            if tc < self.yellow:
                return "yellow" if group in groups else "red"
            tc -= self.yellow
            if tc < self.all_red:
                return "red"
            tc -= self.all_red
        return "red"


@dataclass
class Layout:
    """Everything static about a scene's road.

    Attributes:
        kind: "straight" | "curve" | "intersection".
        lanes: by id.
        entries: lane ids where traffic enters (first lanes of routes).
        surfaces: asphalt polygons (list of (N, 2)).
        markings: painted lines.
        crosswalks: zebra crossings.
        kerbs: kerb polylines (list of (N, 2)).
        signals: the signal plan, or None.
        bounds: (xmin, ymin, xmax, ymax) m of the modelled ground.
    """

    kind: str
    lanes: dict[str, Lane]
    entries: list[str]
    surfaces: list[FloatArray]
    markings: list[Marking]
    crosswalks: list[Crosswalk]
    kerbs: list[FloatArray]
    signals: SignalPlan | None
    bounds: tuple[float, float, float, float]

    def routes_from(self, lane_id: str, max_len: int = 6) -> list[list[str]]:
        """All lane sequences from ``lane_id`` to a lane with no successor."""
        out: list[list[str]] = []

        def walk(route: list[str]) -> None:
            nxt = self.lanes[route[-1]].next
            if not nxt or len(route) >= max_len:
                out.append(route)
                return
            for n in nxt:
                walk([*route, n])

        walk([lane_id])
        return out

    def transformed(self, origin: tuple[float, float], rotation_deg: float) -> Layout:
        """The layout rotated by ``rotation_deg`` (counter-clockwise) then moved to ``origin``."""
        a = np.radians(rotation_deg)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        o = np.asarray(origin, dtype=np.float64)

        def tf(p: FloatArray) -> FloatArray:
            return np.asarray(p) @ R.T + o

        lanes = {
            k: Lane(ln.id, Path(tf(ln.path.points)), ln.width, ln.speed_limit, ln.stop_s,
                    ln.signal, list(ln.next), ln.left, ln.right, ln.kind, ln.movement)
            for k, ln in self.lanes.items()
        }
        pts = np.concatenate([tf(s) for s in self.surfaces]) if self.surfaces else o[None]
        lo, hi = pts.min(axis=0) - 30, pts.max(axis=0) + 30
        return Layout(
            self.kind, lanes, list(self.entries), [tf(s) for s in self.surfaces],
            [Marking(tf(m.points), m.width, m.dashed, m.color) for m in self.markings],
            [Crosswalk(tf(c.a), tf(c.b), c.width) for c in self.crosswalks],
            [tf(k) for k in self.kerbs], self.signals,
            (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
        )


def _road(centre: Path, lanes_fwd: int, lanes_back: int, lane_w: float, speed: float,
          prefix_fwd: str, prefix_back: str, median: float = 0.0,
          ) -> tuple[dict[str, Lane], list[Marking], list[FloatArray], list[FloatArray]]:
    """Lanes, markings, surface and kerbs of a two-way road along ``centre`` (left side =
    the opposite direction). Lane 1 is the innermost (next to the centre line)."""
    lanes: dict[str, Lane] = {}
    marks: list[Marking] = []
    half = median / 2
    for side, n, prefix, sign in ((0, lanes_fwd, prefix_fwd, -1.0), (1, lanes_back, prefix_back,
                                                                    1.0)):
        for i in range(n):
            off = sign * (half + (i + 0.5) * lane_w)
            p = centre.offset(off)
            if side == 1:
                p = p.reversed()
            lanes[f"{prefix}{i + 1}"] = Lane(f"{prefix}{i + 1}", p, lane_w, speed)
        for i in range(n):  # neighbours: lane i+1 is to the right of lane i
            lane = lanes[f"{prefix}{i + 1}"]
            lane.right = f"{prefix}{i + 2}" if i + 1 < n else None
            lane.left = f"{prefix}{i}" if i > 0 else None
        for i in range(1, n):
            marks.append(Marking(centre.offset(sign * (half + i * lane_w)).points, 0.15, True))
        edge = centre.offset(sign * (half + n * lane_w + 0.3))
        marks.append(Marking(edge.points, 0.18, False))
    if median > 0:
        for sign in (-1.0, 1.0):
            marks.append(Marking(centre.offset(sign * (half + 0.2)).points, 0.15, False, "yellow"))
    else:
        marks.append(Marking(centre.points, 0.15, False, "yellow"))
        marks.append(Marking(centre.offset(0.3).points, 0.15, False, "yellow"))
    right = centre.offset(-(half + lanes_fwd * lane_w + 0.8)).points
    left = centre.offset(half + lanes_back * lane_w + 0.8).points
    surface = np.concatenate([right, left[::-1]])
    return lanes, marks, [surface], [right, left]


def straight_layout(lanes_per_direction: int = 2, lane_width: float = 3.5,
                    length: float = 260.0, start: float = -20.0, speed_limit: float = 22.0,
                    median: float = 0.0) -> Layout:
    """A straight two-way road along +y (northbound = +y on the right, x > 0 side)."""
    centre = Path(_line(np.array([0.0, start]), np.array([0.0, start + length]), 5.0))
    lanes, marks, surf, kerbs = _road(centre, lanes_per_direction, lanes_per_direction,
                                      lane_width, speed_limit, "N", "S", median)
    entries = [k for k in lanes]
    xs = lanes_per_direction * lane_width + 30
    return Layout("straight", lanes, entries, surf, marks, [], kerbs, None,
                  (-xs, start - 10, xs, start + length + 10))


def curve_layout(lanes_per_direction: int = 2, lane_width: float = 3.5, radius: float = 120.0,
                 angle_deg: float = 60.0, lead_in: float = 40.0, lead_out: float = 80.0,
                 start: float = -20.0, speed_limit: float = 20.0, turn: str = "right") -> Layout:
    """A bend: straight ``lead_in`` along +y, an arc of ``radius`` turning ``turn`` by
    ``angle_deg``, straight ``lead_out``."""
    sgn = -1.0 if turn == "right" else 1.0
    a = np.array([0.0, start])
    b = np.array([0.0, start + lead_in])
    pts = [_line(a, b, 2.0)]
    centre_c = b + np.array([-sgn * radius, 0.0])  # arc centre to the turning side
    ang0 = np.pi if sgn < 0 else 0.0  # angle of the arc start seen from its centre
    th = np.linspace(0, np.radians(angle_deg), max(8, int(radius * np.radians(angle_deg) / 1.0)))
    arc = centre_c + radius * np.column_stack(
        [np.cos(ang0 + sgn * th), np.sin(ang0 + sgn * th)]
    )
    pts.append(arc)
    h_end = np.pi / 2 + sgn * np.radians(angle_deg)
    end = arc[-1] + lead_out * np.array([np.cos(h_end), np.sin(h_end)])
    pts.append(_line(arc[-1], end, 2.0))
    centre = Path(np.concatenate(pts))
    lanes, marks, surf, kerbs = _road(centre, lanes_per_direction, lanes_per_direction,
                                      lane_width, speed_limit, "N", "S")
    allp = np.concatenate(surf)
    lo, hi = allp.min(axis=0) - 30, allp.max(axis=0) + 30
    return Layout("curve", lanes, list(lanes), surf, marks, [], kerbs, None,
                  (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])))


def intersection_layout(lanes_per_direction: int = 2, lane_width: float = 3.5,
                        arm: float = 90.0, centre_y: float = 45.0, speed_limit: float = 14.0,
                        green_ns: float = 18.0, green_ew: float = 14.0, green_left: float = 7.0,
                        ) -> Layout:
    """Four-way signalised intersection centred at (0, ``centre_y``).

    Approaches are named by the direction of travel: lanes ``N1..`` drive north (coming from
    the south), ``S..`` south, ``E..`` east, ``W..`` west; ``Xin_i`` end at the stop line,
    ``Xout_i`` leave the intersection. Connectors ``<from>><to>`` are named by approach and
    movement. Lane 1 (inner) turns left or goes through, the outer lane goes through or
    turns right. Signal groups: ``NS``, ``EW`` (through/right), ``NSL``, ``EWL`` (protected
    left turns).
    """
    n, w = lanes_per_direction, lane_width
    half = n * w  # half road width
    cw = 4.0  # crosswalk width
    box = half + 1.0  # kerb line of the crossing road
    stop = box + cw + 1.0  # stop line distance from the centre
    c = np.array([0.0, centre_y])
    # Travel directions: unit vectors and the right-hand normal.
    dirs = {"N": np.array([0.0, 1.0]), "S": np.array([0.0, -1.0]),
            "E": np.array([1.0, 0.0]), "W": np.array([-1.0, 0.0])}
    lanes: dict[str, Lane] = {}
    marks: list[Marking] = []
    cws: list[Crosswalk] = []
    surfaces: list[FloatArray] = []
    kerbs: list[FloatArray] = []
    left_of = {"N": "W", "W": "S", "S": "E", "E": "N"}
    right_of = {v: k for k, v in left_of.items()}
    for d, u in dirs.items():
        r = np.array([u[1], -u[0]])  # right of travel
        group = "NS" if d in "NS" else "EW"
        for i in range(n):
            off = (i + 0.5) * w
            a_in = c - u * (stop + arm) + r * off
            b_in = c - u * stop + r * off
            lid = f"{d}in{i + 1}"
            lanes[lid] = Lane(lid, Path(_line(a_in, b_in)), w, speed_limit,
                              stop_s=float(np.linalg.norm(b_in - a_in)) - 0.01, signal=group)
            a_out = c + u * stop + r * off
            b_out = c + u * (stop + arm) + r * off
            oid = f"{d}out{i + 1}"
            lanes[oid] = Lane(oid, Path(_line(a_out, b_out)), w, speed_limit)
        for i in range(n):
            lanes[f"{d}in{i + 1}"].left = f"{d}in{i}" if i > 0 else None
            lanes[f"{d}in{i + 1}"].right = f"{d}in{i + 2}" if i + 1 < n else None
            lanes[f"{d}out{i + 1}"].left = f"{d}out{i}" if i > 0 else None
            lanes[f"{d}out{i + 1}"].right = f"{d}out{i + 2}" if i + 1 < n else None
        # Markings along the arms: lane dividers (dashed), centre line (double yellow),
        # stop line; crosswalk across this arm on the approach side.
        for lo_, hi_ in ((stop, stop + arm), ):
            for i in range(1, n):
                marks.append(Marking(_line(c - u * hi_ + r * i * w, c - u * lo_ + r * i * w),
                                     0.15, True))
            marks.append(Marking(_line(c - u * hi_ + r * 0.15, c - u * (box + cw) + r * 0.15),
                                 0.12, False, "yellow"))
            marks.append(Marking(_line(c - u * hi_ + r * (half + 0.3),
                                       c - u * (box + cw) + r * (half + 0.3)), 0.18, False))
        marks.append(Marking(np.array([c - u * stop + r * 0.3, c - u * stop + r * (half - 0.1)]),
                             0.45, False))
        cw_c = c - u * (box + cw / 2)
        cws.append(Crosswalk(cw_c + r * (half + 0.8), cw_c - r * (half + 0.8), cw))
        # Surface of this arm (both directions) and its kerbs.
        far = c - u * (stop + arm)
        near = c - u * box
        surfaces.append(np.array([far + r * (half + 0.8), near + r * (half + 0.8),
                                  near - r * (half + 0.8), far - r * (half + 0.8)]))
        kerbs.append(np.array([far + r * (half + 0.8), near + r * (half + 0.8)]))
    # Intersection box.
    corners = np.array([[-box, -box], [box, -box], [box, box], [-box, box]])
    surfaces.append(c + corners)
    # Connectors.
    for d, u in dirs.items():
        r = np.array([u[1], -u[0]])
        for i in range(n):
            src = lanes[f"{d}in{i + 1}"]
            p0 = src.path.point(src.path.length)[0]
            h0 = float(np.arctan2(u[1], u[0]))
            moves = []
            moves.append(("through", d, i))
            if i == 0:
                moves.append(("left", left_of[d], 0))
            if i == n - 1:
                moves.append(("right", right_of[d], n - 1))
            for mv, to, j in moves:
                dst = lanes[f"{to}out{j + 1}"]
                p3 = dst.path.point(0.0)[0]
                uo = dirs[to]
                h3 = float(np.arctan2(uo[1], uo[0]))
                pts = _line(p0, p3, 1.0) if mv == "through" else _bezier(p0, h0, p3, h3)
                cid = f"{d}{i + 1}>{to}{j + 1}"
                lanes[cid] = Lane(cid, Path(pts), w, speed_limit * (1.0 if mv == "through" else
                                                                    0.55),
                                  kind="connector", movement=mv)
                src.next.append(cid)
                dst_id = f"{to}out{j + 1}"
                lanes[cid].next.append(dst_id)
    # The stop line's group is NS/EW; a vehicle about to turn left obeys the protected
    # left group instead (see movement_signal).
    plan = SignalPlan([(("NS",), green_ns), (("NSL",), green_left), (("EW",), green_ew),
                       (("EWL",), green_left)])
    entries = [f"{d}in{i + 1}" for d in dirs for i in range(n)]
    ext = stop + arm + 20
    return Layout("intersection", lanes, entries, surfaces, marks, cws, kerbs, plan,
                  (-ext, centre_y - ext, ext, centre_y + ext))


def movement_signal(lane: Lane, connector: Lane | None) -> str | None:
    """Signal group governing a vehicle at ``lane``'s stop line that will take ``connector``:
    protected left turns have their own group."""
    if lane.signal is None:
        return None
    if connector is not None and connector.movement == "left":
        return lane.signal + "L"
    return lane.signal


def build_layout(kind: str, **params: object) -> Layout:
    """Layout by kind name with keyword parameters; unknown kinds list the valid ones."""
    builders = {"straight": straight_layout, "curve": curve_layout,
                "intersection": intersection_layout}
    if kind not in builders:
        raise ConfigError(f"layout.kind: unknown {kind!r}; valid: {', '.join(builders)}")
    try:
        return builders[kind](**params)  # type: ignore[arg-type]
    except TypeError as exc:
        raise ConfigError(f"layout {kind!r}: bad parameters: {exc}") from exc
