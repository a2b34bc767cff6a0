"""Traffic: road users moving along lane routes, simulated once for a whole scenario.

Vehicles follow their route's lane centre lines with the Intelligent Driver Model (IDM,
Treiber et al. 2000): ``a = a_max [1 - (v/v0)^4 - (s*/s)^2]`` with desired gap
``s* = s0 + v T + v Δv / (2 sqrt(a_max b))``. Obstacles are the leader on the route ahead,
a stop line on red (or yellow when stopping is comfortable), and a crosswalk with a
pedestrian near the vehicle's path. A driver reaction time delays the applied
acceleration. Lane changes move to a parallel lane with a quintic lateral profile (3-4 s);
they are scripted or chosen when the leader is slow and the target lane has room.

Designed behaviour for conflicts: ``hard_brake`` events, red-light violators
(``ignore_signals``), drivers that do not yield (``ignore_pedestrians``), and ``scripted``
road users that keep their initial speed whatever happens (for conflicts with a designed
TTC/PET). Pedestrians walk along crosswalks at constant speed.

Reference point: the footprint centre moves along the path (``s`` is its arc length);
reported speed is the speed of that point, ``|d(xy)/dt|``, and the heading is the direction
of that velocity (no side slip).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from rsu.errors import ConfigError
from rsu.sim.layouts import Layout, Path, movement_signal

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Physical limit of braking, m/s².
MAX_DECEL = 9.0
_LOOKAHEAD_M = 150.0


@dataclass
class Event:
    """A scripted behaviour change.

    Attributes:
        kind: "hard_brake" (decelerate at ``value`` m/s² for ``duration`` s or to a stop),
            "lane_change" (to lane ``to`` over ``duration`` s), "stop" (come to a halt at
            ``value`` m/s² and stay stopped).
        t: start time, s.
    """

    kind: str
    t: float
    value: float = 0.0
    duration: float = 0.0
    to: str | None = None


@dataclass
class Agent:
    """One road user to simulate.

    Attributes:
        id: unique id.
        kind: "vehicle" or "pedestrian".
        cls: class name (vehicle classes, or "pedestrian").
        length, width, height: body extents, m.
        route: lane ids (vehicles); pedestrians use ``path``.
        path: pedestrian walking path.
        t_spawn: time it appears, s.
        v_init, v_des: initial and desired speed, m/s.
        a_max, b_comf, headway, s0: IDM parameters.
        reaction: driver reaction time, s.
        ignore_signals, ignore_pedestrians, scripted: designed misbehaviour (see module).
        events: scripted events.
        extra: free-form data carried to the truth (scale, paint...).
    """

    id: int
    kind: str
    cls: str
    length: float
    width: float
    height: float
    route: list[str] = field(default_factory=list)
    path: Path | None = None
    t_spawn: float = 0.0
    s_init: float = 0.0
    v_init: float = 10.0
    v_des: float = 13.0
    a_max: float = 1.6
    b_comf: float = 2.5
    headway: float = 1.3
    s0: float = 2.0
    reaction: float = 0.4
    ignore_signals: bool = False
    ignore_pedestrians: bool = False
    scripted: bool = False
    events: list[Event] = field(default_factory=list)
    extra: dict[str, object] = field(default_factory=dict)


@dataclass
class Track:
    """Sampled motion of one road user, one row per simulation step while present.

    Attributes:
        t: (K,) s; xy: (K, 2) m footprint centre; heading: (K,) rad (counter-clockwise from
        +x); speed: (K,) m/s; accel: (K,) m/s² (rate of change of speed); lane: (K,) lane ids.
    """

    agent: Agent
    t: FloatArray
    xy: FloatArray
    heading: FloatArray
    speed: FloatArray
    accel: FloatArray
    lane: list[str]

    def index_at(self, t: float, dt: float) -> int | None:
        """Row for time ``t`` (within dt/2), or None when absent then."""
        if len(self.t) == 0:
            return None
        k = round((t - self.t[0]) / dt)
        if 0 <= k < len(self.t) and abs(self.t[k] - t) < dt / 2:
            return k
        return None

    @property
    def velocity(self) -> FloatArray:
        """(K, 2) m/s."""
        return self.speed[:, None] * np.column_stack([np.cos(self.heading), np.sin(self.heading)])


@dataclass
class _State:
    agent: Agent
    ri: int = 0  # index into route
    s: float = 0.0
    v: float = 0.0
    a: float = 0.0
    d0: float = 0.0  # lateral offset at the start of a lane change (m, left +)
    lc_t0: float = -1.0
    lc_T: float = 0.0
    cmd_hist: list[float] = field(default_factory=list)
    braking_until: float = -1.0
    brake_decel: float = 0.0
    stopped_for_good: bool = False
    last_lc: float = -1e9
    prev_lane: str | None = None  # lane left by the current lane change
    done: bool = False
    rows: dict[str, list] = field(default_factory=lambda: {k: [] for k in
                                                           ("t", "xy", "h", "v", "a", "lane")})


@dataclass
class _Ghost:
    """A lane changer as seen by the lane it is leaving (until it has moved across)."""

    agent: Agent
    s: float
    v: float


def _smooth(x: float) -> tuple[float, float]:
    """Quintic smoothstep q(x) and dq/dx on [0, 1]."""
    x = min(max(x, 0.0), 1.0)
    return 10 * x**3 - 15 * x**4 + 6 * x**5, 30 * x**2 - 60 * x**3 + 30 * x**4


class TrafficSim:
    """Simulate ``agents`` on ``layout`` for ``duration`` s with step ``dt``.

    Args:
        layout: the road.
        agents: road users (not modified).
        duration: s.
        dt: simulation step, s (frames are sampled at multiples of it).
        rng: for lane-change decisions.
    """

    def __init__(self, layout: Layout, agents: Sequence[Agent], duration: float, dt: float,
                 rng: np.random.Generator, auto_lane_change: bool = True) -> None:
        self.layout = layout
        self.agents = list(agents)
        self.duration = duration
        self.dt = dt
        self.rng = rng
        self.auto_lane_change = auto_lane_change
        for a in self.agents:
            if a.kind == "vehicle":
                for lid in a.route:
                    if lid not in layout.lanes:
                        raise ConfigError(
                            f"agent {a.id}: unknown lane {lid!r}; valid: {sorted(layout.lanes)}"
                        )
        self._cross = self._crosswalk_points()

    def _crosswalk_points(self) -> dict[str, list[tuple[float, FloatArray, int]]]:
        """Per lane: (arc length, point, crosswalk index) where it crosses a crosswalk."""
        out: dict[str, list[tuple[float, FloatArray, int]]] = {}
        for lid, lane in self.layout.lanes.items():
            hits = []
            for ci, cw in enumerate(self.layout.crosswalks):
                p = _polyline_crossing(lane.path.points, np.array([cw.a, cw.b]))
                if p is not None:
                    s, _ = lane.path.project(p)
                    hits.append((s, p, ci))
            out[lid] = sorted(hits, key=lambda h: h[0])
        return out

    def run(self) -> dict[int, Track]:
        """Simulate; returns a :class:`Track` per agent id (empty tracks for agents that
        never entered)."""
        pending = sorted(self.agents, key=lambda a: a.t_spawn)
        active: list[_State] = []
        finished: list[_State] = []
        n_steps = round(self.duration / self.dt) + 1
        for k in range(n_steps):
            t = k * self.dt
            still = []
            for a in pending:
                if a.t_spawn <= t + 1e-9 and self._can_spawn(a, active):
                    st = _State(a, s=a.s_init, v=a.v_init)
                    active.append(st)
                else:
                    still.append(a)
            pending = still
            self._step(active, t)
            for st in active:
                self._record(st, t)
            keep = []
            for st in active:
                (finished if st.done else keep).append(st)
            active = keep
            self._advance(active, t)
        finished += active
        tracks = {}
        for st in finished:
            r = st.rows
            tracks[st.agent.id] = Track(
                st.agent, np.asarray(r["t"]), np.asarray(r["xy"]).reshape(-1, 2),
                np.asarray(r["h"]), np.asarray(r["v"]), np.asarray(r["a"]), list(r["lane"]),
            )
        for a in pending:
            tracks[a.id] = Track(a, np.zeros(0), np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                                 np.zeros(0), [])
        return tracks

    # --- helpers --------------------------------------------------------------------------
    def _can_spawn(self, a: Agent, active: list[_State]) -> bool:
        if a.kind != "vehicle" or a.scripted:
            return True
        lane0 = a.route[0]
        for st in active:
            if st.agent.kind == "vehicle" and st.agent.route[st.ri] == lane0:
                gap = st.s - a.s_init - (st.agent.length + a.length) / 2
                # Enough room to stop comfortably (4 m/s²) behind the last vehicle.
                closing = max(a.v_init - st.v, 0.0)
                if gap < max(4.0, a.v_init * 1.0, closing**2 / 8.0 + 0.5 * a.v_init):
                    return False
        return True

    def _lane(self, st: _State) -> str:
        return st.agent.route[st.ri]

    def _pose(self, st: _State, t: float) -> tuple[FloatArray, float, float]:
        """Centre (2,), heading, speed of a vehicle state, including lane-change offset."""
        x, y, h, kappa = self.layout.lanes[self._lane(st)].path.sample(st.s)
        d, dd = 0.0, 0.0
        if st.lc_t0 >= 0:
            q, dq = _smooth((t - st.lc_t0) / st.lc_T)
            d = st.d0 * (1 - q)
            dd = -st.d0 * dq / st.lc_T if q < 1 else 0.0
        vt = st.v * (1 - kappa * d)
        heading = h + math.atan2(dd, vt) if (vt > 1e-6 or dd != 0.0) else h
        return np.array([x - d * math.sin(h), y + d * math.cos(h)]), heading, math.hypot(vt, dd)

    def _pedestrian_pose(self, st: _State) -> tuple[FloatArray, float, float]:
        path = st.agent.path
        assert path is not None
        x, y, h, _ = path.sample(st.s)
        return np.array([x, y]), h, st.v

    def _record(self, st: _State, t: float) -> None:
        if st.agent.kind == "vehicle":
            xy, h, v = self._pose(st, t)
            lane = self._lane(st)
        else:
            xy, h, v = self._pedestrian_pose(st)
            lane = "crosswalk"
        r = st.rows
        r["t"].append(t)
        r["xy"].append(xy)
        r["h"].append(h)
        r["v"].append(v)
        r["a"].append(st.a)
        r["lane"].append(lane)

    def _leader_gap(self, st: _State, by_lane: dict[str, list[_State]]) -> tuple[float, float]:
        """Gap (m) and speed (m/s) of the nearest vehicle ahead along the route."""
        ag = st.agent
        offset = 0.0
        for j in range(st.ri, len(ag.route)):
            lid = ag.route[j]
            best = None  # (centre distance, gap, leader speed) of the nearest one ahead
            for o in by_lane.get(lid, ()):
                if o is st or o.agent.id == ag.id:
                    continue
                ds = o.s + offset - st.s
                if ds > 0 and (best is None or ds < best[0]):
                    best = (ds, ds - (o.agent.length + ag.length) / 2, o.v)
            if best is not None:
                return best[1], best[2]
            offset += self.layout.lanes[lid].path.length
            if offset - st.s > _LOOKAHEAD_M:
                break
        return math.inf, 0.0

    def _obstacles(self, st: _State, t: float, leader: tuple[float, float],
                   peds: list[tuple[float, float]]) -> list[tuple[float, float]]:
        ag = st.agent
        obs = [leader]
        lane = self.layout.lanes[self._lane(st)]
        half = ag.length / 2
        if lane.stop_s is not None and not ag.ignore_signals:
            nxt = self.layout.lanes[ag.route[st.ri + 1]] if st.ri + 1 < len(ag.route) else None
            group = movement_signal(lane, nxt)
            plan = self.layout.signals
            if group is not None and plan is not None:
                dist = lane.stop_s - st.s - half
                state = plan.state(group, t)
                if dist > -0.5 and (
                    state == "red" or (state == "yellow" and dist > st.v**2 / (2 * 3.5))
                ):
                    obs.append((dist, 0.0))
        if not ag.ignore_pedestrians and peds:
            offset = -st.s
            for j in range(st.ri, len(ag.route)):
                lid = ag.route[j]
                for s_c, p_c, _ in self._cross.get(lid, ()):
                    dist = s_c + offset - half - 2.5
                    if -half - 2.0 < dist < 40.0:
                        cx, cy = float(p_c[0]), float(p_c[1])
                        for px_, py_ in peds:
                            if (px_ - cx) ** 2 + (py_ - cy) ** 2 < 6.0**2:
                                obs.append((max(dist, 0.0), 0.0))
                                break
                offset += self.layout.lanes[lid].path.length
                if offset > 60:
                    break
        return obs

    def _idm(self, st: _State, obstacles: list[tuple[float, float]]) -> float:
        ag = st.agent
        v = st.v
        free = (v / max(ag.v_des, 0.1)) ** 4
        a = ag.a_max * (1 - free)
        root = 2 * math.sqrt(ag.a_max * ag.b_comf)
        for gap, v_lead in obstacles:
            if gap == math.inf:
                continue
            dv = v - v_lead
            s_star = ag.s0 + max(0.0, v * ag.headway + v * dv / root)
            a = min(a, ag.a_max * (1 - free - (s_star / max(gap, 0.1)) ** 2))
        return max(a, -MAX_DECEL)

    def _step(self, active: list[_State], t: float) -> None:
        """Compute each vehicle's acceleration for the step starting at ``t``."""
        by_lane: dict[str, list[_State]] = {}
        peds = []
        for st in active:
            if st.agent.kind == "vehicle":
                by_lane.setdefault(self._lane(st), []).append(st)
                if st.prev_lane is not None:
                    # Still partly in the old lane: its followers there keep seeing it.
                    q, _ = _smooth((t - st.lc_t0) / st.lc_T)
                    if abs(st.d0 * (1 - q)) > 0.3:
                        xy, _, _ = self._pose(st, t)
                        s_old, _ = self.layout.lanes[st.prev_lane].path.project(xy)
                        by_lane.setdefault(st.prev_lane, []).append(
                            _Ghost(st.agent, s_old, st.v)  # type: ignore[arg-type]
                        )
                    else:
                        st.prev_lane = None
            else:
                pp = self._pedestrian_pose(st)[0]
                peds.append((float(pp[0]), float(pp[1])))
        for st in active:
            ag = st.agent
            if ag.kind != "vehicle":
                st.a = 0.0
                continue
            for ev in ag.events:
                if abs(ev.t - t) < self.dt / 2:
                    self._start_event(st, ev, t)
            if st.stopped_for_good or t < st.braking_until:
                st.a = -st.brake_decel if st.v > 0 else 0.0
                continue
            if ag.scripted:
                st.a = 0.0
                continue
            leader = self._leader_gap(st, by_lane)
            cmd = self._idm(st, self._obstacles(st, t, leader, peds))
            st.cmd_hist.append(cmd)
            lag = round(ag.reaction / self.dt)
            # The driver acts on what they decided ``reaction`` s ago, but nobody waits to
            # brake harder than the delayed command once the gap is under one second
            # (or 2 m): IDM with a pure lag would otherwise crash in stop-and-go queues.
            delayed = st.cmd_hist[-1 - lag] if len(st.cmd_hist) > lag else cmd
            urgent = leader[0] < 2.0 + 1.0 * st.v
            st.a = min(delayed, cmd) if urgent else delayed
            if len(st.cmd_hist) > lag + 2:
                del st.cmd_hist[: len(st.cmd_hist) - lag - 2]
            if self.auto_lane_change:
                self._maybe_change_lane(st, t, by_lane, leader)

    def _start_event(self, st: _State, ev: Event, t: float) -> None:
        if ev.kind == "hard_brake":
            st.brake_decel = ev.value
            st.braking_until = t + (ev.duration if ev.duration > 0 else 1e9)
        elif ev.kind == "stop":
            st.brake_decel = ev.value
            st.stopped_for_good = True
        elif ev.kind == "lane_change":
            if ev.to is None or ev.to not in self.layout.lanes:
                raise ConfigError(f"agent {st.agent.id}: lane_change to unknown lane {ev.to!r}")
            self._change_lane(st, ev.to, t, ev.duration if ev.duration > 0 else 3.5)
        else:
            raise ConfigError(f"agent {st.agent.id}: unknown event kind {ev.kind!r}")

    def _change_lane(self, st: _State, to: str, t: float, T: float) -> None:
        xy, _, _ = self._pose(st, t)
        path = self.layout.lanes[to].path
        s_new, lat = path.project(xy)
        # The rest of the route continues from the new lane, keeping the movement (left,
        # through, right) where the new lane offers it.
        lanes = self.layout.lanes
        old_moves = {lanes[r].movement for r in st.agent.route[st.ri + 1 :]} - {None}
        options = self.layout.routes_from(to)
        pick = next((o for o in options if {lanes[r].movement for r in o} & old_moves),
                    options[0])
        st.prev_lane = st.agent.route[st.ri]
        st.agent = _with_route(st.agent, list(st.agent.route[: st.ri]) + pick)
        st.s = s_new
        st.d0 = lat
        st.lc_t0 = t
        st.lc_T = T
        st.last_lc = t

    def _maybe_change_lane(self, st: _State, t: float, by_lane: dict[str, list[_State]],
                           leader: tuple[float, float]) -> None:
        ag = st.agent
        lane = self.layout.lanes[self._lane(st)]
        changing = st.lc_t0 >= 0 and t - st.lc_t0 < st.lc_T
        if lane.kind != "lane" or t - st.last_lc < 8.0 or changing:
            return
        gap, v_lead = leader
        if not (gap < 35.0 and v_lead < ag.v_des - 3.0 and st.v > 5.0):
            return
        if lane.stop_s is not None and lane.stop_s - st.s < 40:
            return  # no lane changes close to a stop line (turn lanes are chosen earlier)
        for cand in (lane.left, lane.right):
            if cand is None:
                continue
            xy, _, _ = self._pose(st, t)
            path = self.layout.lanes[cand].path
            s_new, _ = path.project(xy)
            ok = True
            for o in by_lane.get(cand, ()):
                ds = o.s - s_new
                need_front = (o.agent.length + ag.length) / 2 + 12.0
                need_back = (o.agent.length + ag.length) / 2 + 8.0 + 1.5 * max(o.v - st.v, 0)
                if -need_back < ds < need_front:
                    ok = False
                    break
            if ok and self.rng.uniform() < 0.02:
                self._change_lane(st, cand, t, float(self.rng.uniform(3.0, 4.5)))
                return

    def _advance(self, active: list[_State], t: float) -> None:
        dt = self.dt
        for st in active:
            v_new = st.v + st.a * dt
            if v_new < 0:  # stop within the step instead of reversing
                ds = st.v**2 / (2 * max(-st.a, 1e-9))
                st.v = 0.0
                st.a = 0.0 if st.agent.kind == "pedestrian" else st.a
            else:
                ds = st.v * dt + 0.5 * st.a * dt * dt
                st.v = v_new
            st.s += ds
            if st.agent.kind == "pedestrian":
                assert st.agent.path is not None
                if st.s > st.agent.path.length:
                    st.done = True
                continue
            lane = self.layout.lanes[self._lane(st)]
            while st.s > lane.path.length:
                if st.ri + 1 >= len(st.agent.route):
                    st.done = True
                    break
                st.s -= lane.path.length
                st.ri += 1
                lane = self.layout.lanes[self._lane(st)]


def _with_route(a: Agent, route: list[str]) -> Agent:
    from dataclasses import replace

    return replace(a, route=route)


def _polyline_crossing(p: FloatArray, q: FloatArray) -> FloatArray | None:
    """First intersection point of polylines ``p`` (N, 2) and ``q`` (M, 2), or None."""
    a, b = p[:-1], p[1:]
    c, d = q[:-1], q[1:]
    r = b - a
    s = d - c
    denom = r[:, None, 0] * s[None, :, 1] - r[:, None, 1] * s[None, :, 0]
    ok = np.abs(denom) > 1e-12
    den = np.where(ok, denom, 1.0)
    ca = c[None, :, :] - a[:, None, :]
    t = (ca[..., 0] * s[None, :, 1] - ca[..., 1] * s[None, :, 0]) / den
    u = (ca[..., 0] * r[:, None, 1] - ca[..., 1] * r[:, None, 0]) / den
    hit = ok & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    if not np.any(hit):
        return None
    i, j = np.argwhere(hit)[0]
    return a[i] + t[i, j] * r[i]
