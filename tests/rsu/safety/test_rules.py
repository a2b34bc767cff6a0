"""Zone rules: speeding, wrong way, stopped in a live lane (with dwell and hysteresis)."""

from __future__ import annotations

import numpy as np

from rsu.safety.rules import RuleParams, ZoneRules
from rsu.safety.state import RoadUsers
from rsu.safety.zones import Zone, ZoneMap

# eastbound lane, 50 km/h, live; and a shoulder beside it (not live, no limit)
LANE = Zone.rectangle("east", (0.0, 0.0), 200.0, 3.5, 0.0, speed_limit_mps=50 / 3.6, live_lane=True)
SHOULDER = Zone("shoulder", [[-100, 1.75], [100, 1.75], [100, 4.0], [-100, 4.0]])
RULES = RuleParams(speeding_tolerance_mps=5 / 3.6, speeding_critical_ratio=1.3, stopped_after_s=5.0)


def users(xy, v, cls=None) -> RoadUsers:
    n = len(xy)
    return RoadUsers(
        id=np.arange(10, 10 + n),
        cls=cls or ["car"] * n,
        xy=xy,
        v=v,
        a=np.zeros((n, 2)),
        heading=np.zeros(n),
        length=np.full(n, 4.5),
        width=np.full(n, 1.8),
    )


def test_speeding_grades_and_tolerance() -> None:
    r = ZoneRules(ZoneMap([LANE, SHOULDER]), RULES)
    # 54 km/h within the 5 km/h tolerance; 60 km/h warning; 70 km/h ≥ 1.3 × 50 critical;
    # 80 km/h on the shoulder (no limit) nothing; a pedestrian is never checked
    speeds = np.array([54.0, 60.0, 70.0, 80.0, 60.0]) / 3.6
    u = users(
        [[0, 0], [10, 0], [20, 0], [0, 3], [30, 0]],
        np.c_[speeds, np.zeros(5)],
        cls=["car", "car", "truck", "car", "pedestrian"],
    )
    hits = r.step(u, 0.0)
    assert [(h.kind, h.severity, h.index, h.zone) for h in hits] == [
        ("speeding", "warning", 1, "east"),
        ("speeding", "critical", 2, "east"),
    ]


def test_wrong_way() -> None:
    r = ZoneRules(ZoneMap([LANE]), RULES)
    # westbound at 10 m/s in the eastbound lane: wrong way; 100° off at 10 m/s: below the
    # 120° threshold; westbound at 1 m/s: too slow to call
    v = np.array(
        [[-10.0, 0.0], [10 * np.cos(np.radians(100)), 10 * np.sin(np.radians(100))], [-1.0, 0]]
    )
    hits = r.step(users([[0, 0], [10, 0], [20, 0]], v), 0.0)
    assert [(h.kind, h.severity, h.index) for h in hits] == [("wrong_way", "critical", 0)]


def test_speeding_and_wrong_way_need_a_speed_the_filter_knows() -> None:
    # a filter just restarted on a jumped fix: 70 km/h eastbound or 36 km/h westbound,
    # both with σ 3 m/s, are not judged; the same with σ 0.3 m/s are
    r = ZoneRules(ZoneMap([LANE]), RuleParams(**{**RULES.__dict__, "max_speed_std_mps": 1.5}))
    base = users([[0, 0], [20, 0]], [[70 / 3.6, 0.0], [-10.0, 0.0]])

    def with_sigma(sd: float) -> RoadUsers:
        return RoadUsers(id=base.id, cls=base.cls, xy=base.xy, v=base.v, a=base.a,
                         heading=base.heading, length=base.length, width=base.width,
                         speed_std=np.full(2, sd))

    assert r.step(with_sigma(3.0), 0.0) == []
    hits = r.step(with_sigma(0.3), 0.1)
    assert [(h.kind, h.index) for h in hits] == [("speeding", 0), ("wrong_way", 1)]


def test_stopped_in_live_lane_needs_dwell_and_has_hysteresis() -> None:
    r = ZoneRules(ZoneMap([LANE, SHOULDER]), RULES)
    xy = [[0.0, 0.0], [0.0, 3.0]]  # one in the lane, one on the shoulder

    def at(t: float, speed_lane: float) -> list[tuple[str, int]]:
        u = users(xy, [[speed_lane, 0.0], [0.0, 0.0]])
        return [(h.kind, h.index) for h in r.step(u, t)]

    assert at(0.0, 0.0) == []  # just stopped
    assert at(4.9, 0.3) == []  # not yet 5 s
    assert at(5.0, 0.8) == [("stopped", 0)]  # 0.8 m/s: still below the 1.0 resume speed
    assert at(6.0, 1.5) == []  # moving again: clock reset
    assert at(7.0, 0.0) == []  # stopped anew at 7 s
    assert at(12.5, 0.0) == [("stopped", 0)]
    # a track that disappears is forgotten
    r.step(users([[50.0, 0.0]], [[10.0, 0.0]]), 13.0)
    assert at(14.0, 0.0) == []
