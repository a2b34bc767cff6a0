"""SafetyEngine end to end on small hand-built scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rsu.errors import InputError
from rsu.safety.config import SafetyConfig, ZoneConfig
from rsu.safety.engine import SafetyEngine, candidate_pairs
from rsu.safety.pet import predicted_pet
from rsu.safety.state import RoadUsers
from rsu.safety.ttc import ttc_boxes

#: Single-frame semantics for hand-built scenes: no track-age gate, no confirmation.
INSTANT = {"confirm_frames": 1, "min_track_age_s": 0.0}


def engine(**changes: object) -> SafetyEngine:
    """An engine that warns on the first frame it sees (``INSTANT`` plus ``changes``)."""
    return SafetyEngine(SafetyConfig(**{**INSTANT, **changes}))


def scene(rows: list[dict]) -> RoadUsers:
    get = lambda k, d: np.array([r.get(k, d) for r in rows], dtype=float)  # noqa: E731
    cls = [r.get("cls", "car") for r in rows]
    ped = np.array([c == "pedestrian" for c in cls])
    return RoadUsers(
        id=np.array([r.get("id", 100 + k) for k, r in enumerate(rows)]),
        cls=cls,
        xy=get("xy", (0.0, 0.0)),
        v=get("v", (0.0, 0.0)),
        a=get("a", (0.0, 0.0)),
        heading=get("h", 0.0),
        length=np.where(ped, 0.5, get("L", 4.5)),
        width=np.where(ped, 0.5, get("W", 1.8)),
    )


def rear_end(gap_centres: float) -> RoadUsers:
    # follower at 20 m/s, leader ahead at 12 m/s, both 4.5 m long: TTC = (gap − 4.5) / 8
    return scene([{"id": 1, "v": (20.0, 0)}, {"id": 2, "xy": (gap_centres, 0), "v": (12.0, 0)}])


@pytest.mark.parametrize(("gap", "severity"), [(30.0, None), (20.0, "warning"), (14.0, "critical")])
def test_rear_end_ttc_grades_and_advisory(gap: float, severity: str | None) -> None:
    # gap 30: TTC 3.19 s (none); 20: 1.94 s (warning); 14: 1.19 s (critical)
    out = engine().step(rear_end(gap), 100.0)
    if severity is None:
        assert out == []
        return
    (w,) = out
    assert (w.kind, w.severity, w.objects, w.conflict) == ("ttc", severity, (1, 2), "rear_end")
    assert w.ttc_s == pytest.approx((gap - 4.5) / 8.0)
    assert w.advisory_speed_mps == pytest.approx(12.0)  # match the leader (seed 002)
    assert w.valid_until == pytest.approx(101.0) and w.t == 100.0
    assert w.lat is None and w.lon is None
    # located midway between the two at contact: follower front meets leader rear
    assert w.x_m == pytest.approx(20.0 * w.ttc_s + 4.5 / 2, abs=1e-6) and w.y_m == 0.0


def test_pedestrian_envelope_3s() -> None:
    # car at 10 m/s towards a pedestrian standing in the lane; gap = d − 2.25 − 0.25
    def run(d: float) -> list:
        u = scene([{"id": 1, "v": (10.0, 0)}, {"id": 9, "cls": "pedestrian", "xy": (d, 0)}])
        return engine().step(u, 0.0)

    (w,) = run(31.5)  # TTC 2.9 s
    assert (w.kind, w.severity, w.objects) == ("pedestrian", "warning", (1, 9))
    assert w.ttc_s == pytest.approx(2.9)
    assert run(33.5) == []  # TTC 3.1 s
    assert run(14.5)[0].severity == "critical"  # TTC 1.2 s


def test_crossing_pet_warning() -> None:
    # the hand-worked PET case (test_pet): A east, B north, PET 0.4 s, no contact
    u = scene(
        [
            {"id": 1, "xy": (-20, 0), "v": (10.0, 0), "L": 4, "W": 2},
            {"id": 2, "xy": (0, -30), "v": (0, 10.0), "h": np.pi / 2, "L": 4, "W": 2},
        ]
    )
    (w,) = engine(motion_model="cv").step(u, 0.0)
    assert (w.kind, w.severity, w.conflict) == ("pet", "warning", "crossing")
    assert w.pet_s == pytest.approx(0.4) and w.ttc_s is None
    assert (w.x_m, w.y_m) == pytest.approx((0.0, 0.0))


def test_queue_with_touching_boxes_is_quiet() -> None:
    # stopped queue whose noisy boxes overlap: no relative motion, no warning
    u = scene(
        [
            {"xy": (0, 0)},
            {"xy": (4.3, 0.1)},
            {"xy": (8.7, 0)},
            {"cls": "pedestrian", "xy": (2, 1.2)},
        ]
    )
    assert engine().step(u, 0.0) == []


def test_geo_converter_fills_lat_lon() -> None:
    def geo(xy: np.ndarray) -> np.ndarray:
        return np.c_[48.0 + xy[:, 1] * 1e-5, 11.0 + xy[:, 0] * 1e-5]

    (w,) = SafetyEngine(SafetyConfig(**INSTANT), geo=geo).step(rear_end(20.0), 0.0)
    assert w.lat == pytest.approx(48.0) and w.lon == pytest.approx(11.0 + w.x_m * 1e-5)
    with pytest.raises(InputError, match="geo-converter"):
        SafetyEngine(SafetyConfig(**INSTANT), geo=lambda xy: xy[:, :1]).step(rear_end(20.0), 0.0)


def test_dedup_across_frames() -> None:
    e = engine()
    assert len(e.step(rear_end(20.0), 0.0)) == 1
    assert e.step(rear_end(19.2), 0.1) == []  # same warning, still valid
    assert e.step(rear_end(14.0), 0.2)[0].severity == "critical"  # escalated
    assert len(e.step(rear_end(14.0), 1.2)) == 1  # renewed after expiry
    e.reset()
    assert len(e.step(rear_end(14.0), 1.3)) == 1


def test_zone_rules_from_config() -> None:
    cfg = SafetyConfig(
        zones=[
            ZoneConfig(
                name="east",
                polygon=[(-100, -1.75), (100, -1.75), (100, 1.75), (-100, 1.75)],
                speed_limit_kmh=50,
                direction_deg=0,
                live_lane=True,
            )
        ],
        stopped_after_s=2.0,
    )
    e = SafetyEngine(cfg)
    u = scene(
        [
            # all moving apart, so no pair warnings
            {"id": 1, "xy": (20, 0), "v": (20.0, 0)},  # 72 km/h: speeding, critical (≥ 65)
            {"id": 2, "xy": (-60, 0), "v": (-8.0, 0), "h": np.pi},  # wrong way
            {"id": 3, "xy": (0, 0)},  # stopped
        ]
    )
    first = {(w.kind, w.objects) for w in e.step(u, 0.0)}
    assert first == {("speeding", (1,)), ("wrong_way", (2,))}
    later = e.step(u, 2.5)
    assert {(w.kind, w.objects, w.zone) for w in later} >= {("stopped", (3,), "east")}
    sp = next(w for w in e.step(u, 10.0) if w.kind == "speeding")
    assert sp.severity == "critical" and sp.speed_mps == pytest.approx(20.0)
    assert (sp.x_m, sp.y_m) == (20.0, 0.0)


def test_motion_models() -> None:
    # braking leader (test_ttc): CV sees nothing, CA (stop at rest) 2.6 s, both → 2.6 s;
    # leader 20 m ahead at 10 m/s braking 5 m/s², follower steady 10 m/s, 4 m boxes
    u = scene(
        [
            {"id": 1, "v": (10.0, 0), "L": 4, "W": 2},
            {"id": 2, "xy": (20.0, 0), "v": (10.0, 0), "a": (-5.0, 0), "L": 4, "W": 2},
        ]
    )
    for model, expected in (("cv", np.inf), ("ca", 2.6), ("both", 2.6)):
        a = SafetyEngine(SafetyConfig(motion_model=model)).assess(u)
        assert a.ttc_s[0] == pytest.approx(expected)
    # at contact the follower closes at 10 m/s on the stopped leader
    assert engine(motion_model="ca").assess(u).rel_speed_mps[0] == pytest.approx(10.0)


def test_prefilter_loses_nothing() -> None:
    rng = np.random.default_rng(11)
    for _ in range(5):
        n = 30
        u = RoadUsers(
            id=np.arange(n),
            cls=rng.choice(["car", "truck", "pedestrian"], n),
            xy=rng.uniform(-40, 40, (n, 2)),
            v=rng.uniform(-12, 12, (n, 2)),
            a=rng.uniform(-3, 3, (n, 2)),
            heading=rng.uniform(-np.pi, np.pi, n),
            length=rng.uniform(0.5, 10, n),
            width=rng.uniform(0.5, 2.5, n),
        )
        i, j = np.triu_indices(n, 1)
        full = ttc_boxes(u, i, j, model="ca", horizon_s=5.0)
        full_pet = predicted_pet(u, i, j, model="ca").pet_s
        arrive = predicted_pet(u, i, j, model="ca").t_arrive_s
        ci, cj, ttc_ok = candidate_pairs(u, 5.0)
        kept = set(zip(ci.tolist(), cj.tolist(), strict=True))
        kept_ttc = set(zip(ci[ttc_ok].tolist(), cj[ttc_ok].tolist(), strict=True))
        ped = u.is_pedestrian
        for k in range(i.size):
            key = (int(i[k]), int(j[k]))
            if ped[i[k]] and ped[j[k]]:
                assert key not in kept
                continue
            if np.isfinite(full[k]):
                assert key in kept_ttc
            if np.isfinite(full_pet[k]) and arrive[k] <= 5.0:
                assert key in kept
        assert len(kept) < i.size  # the bound drops something on a 80 m scene
        # and the engine reports the same TTCs as the exhaustive computation
        a = engine(motion_model="ca").assess(u)
        lookup = dict(zip(zip(i.tolist(), j.tolist(), strict=True), full.tolist(), strict=True))
        np.testing.assert_allclose(a.ttc_s, [lookup[(p, q)] for p, q in zip(a.i, a.j, strict=True)])


def test_bad_input() -> None:
    e = SafetyEngine()
    assert e.step(RoadUsers.empty(), 0.0) == []
    with pytest.raises(InputError, match="expected RoadUsers"):
        e.step({"xy": []}, 0.0)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="finite"):
        e.step(rear_end(20.0), float("nan"))


def test_default_motion_model_is_cv() -> None:
    # the TTC (and the simulator's truth) is constant-velocity: a braking leader
    # (test_motion_models) gives no CV contact, CA stays available by configuration
    u = scene(
        [
            {"id": 1, "v": (10.0, 0), "L": 4, "W": 2},
            {"id": 2, "xy": (20.0, 0), "v": (10.0, 0), "a": (-5.0, 0), "L": 4, "W": 2},
        ]
    )
    assert SafetyConfig().motion_model == "cv"
    assert engine().assess(u).ttc_s[0] == np.inf
    assert engine(motion_model="ca").assess(u).ttc_s[0] == pytest.approx(2.6)


def test_warning_needs_confirm_frames_consecutive_frames() -> None:
    e = engine(confirm_frames=3)
    dt = 1.0 / 30.0
    # TTC 1.94 s on frames 0 and 1, then a frame with no conflict (gap 30 m: TTC 3.19 s)
    assert e.step(rear_end(20.0), 0.0) == []
    assert e.step(rear_end(20.0), dt) == []
    assert e.step(rear_end(30.0), 2 * dt) == []
    # the run starts again: warned on the third consecutive frame, not before
    assert e.step(rear_end(20.0), 3 * dt) == []
    assert e.step(rear_end(20.0), 4 * dt) == []
    (w,) = e.step(rear_end(20.0), 5 * dt)
    assert (w.kind, w.severity, w.t) == ("ttc", "warning", pytest.approx(5 * dt))


def test_new_tracks_raise_no_pair_warning() -> None:
    e = engine(min_track_age_s=0.5)
    assert e.step(rear_end(20.0), 10.0) == []  # both first seen now
    assert e.step(rear_end(20.0), 10.4) == []  # 0.4 s old
    (w,) = e.step(rear_end(20.0), 10.5)  # 0.5 s: settled
    assert w.objects == (1, 2)
    # a newcomer (id 3) behind the follower: its pair waits for its own age
    u = scene(
        [
            {"id": 1, "v": (20.0, 0)},
            {"id": 2, "xy": (20.0, 0), "v": (12.0, 0)},
            {"id": 3, "xy": (-20.0, 0), "v": (28.0, 0)},  # TTC (20 − 4.5) / 8 = 1.94 s
        ]
    )
    out = e.step(u, 10.6)
    assert all(3 not in w.objects for w in out)
    assert any(w.objects == (1, 3) for w in e.step(u, 11.1))


def side_by_side(h_a: float, h_b: float, v_a: tuple, v_b: tuple, x: float) -> RoadUsers:
    # two cars in adjacent lanes 3.4 m apart (centre to centre), 4.5 m × 1.8 m
    return scene(
        [
            {"id": 1, "xy": (x, 0.0), "v": v_a, "h": h_a},
            {"id": 2, "xy": (x, 3.4), "v": v_b, "h": h_b},
        ]
    )


def test_stopped_neighbours_with_spinning_heading_are_quiet() -> None:
    # both drove east at 5 m/s, then stop side by side; the filter's heading of a car at
    # 0.59 m/s is noise (70° and −110°). Boxes turned by 70° reach 0.5 (4.5 sin 70° +
    # 1.8 cos 70°) = 2.42 m across the lane, so they overlap (TTC 0) and the velocity noise
    # (relative 1.17 m/s) passes the relative-speed gate.
    h = math.radians(70.0)
    va = (0.2, 0.55)
    vb = (-0.2, -0.55)
    for hold, warned in ((0.0, True), (2.0, False)):
        e = engine(heading_hold_speed_mps=hold, warn_on_overlap=True)
        assert e.step(side_by_side(0.0, 0.0, (5.0, 0.0), (5.0, 0.0), 0.0), 0.0) == []
        out = e.step(side_by_side(h, h - math.pi, va, vb, 5.0), 1.0)
        if warned:
            (w,) = out
            assert (w.kind, w.ttc_s) == ("ttc", 0.0)
        else:
            # boxes back at 0 rad (1.6 m apart) and moving along their axes: ±0.2 m/s
            assert out == []
            assert e.last is not None and e.last.ttc_s.tolist() == [np.inf]


def test_creeping_at_rest_is_not_extrapolated() -> None:
    # a queued car 8 m behind a stopped one, with filter noise 0.3 m/s and 1.5 m/s²: CA
    # closes the 3.5 m gap in 0.3 t + 0.75 t² = 3.5 → t = 1.97 s; at rest: no contact
    u = scene([{"id": 1, "v": (0.3, 0.0), "a": (1.5, 0.0)}, {"id": 2, "xy": (8.0, 0.0)}])
    t = (-0.3 + math.sqrt(0.09 + 4 * 0.75 * 3.5)) / 1.5
    (w,) = engine(motion_model="ca", rest_speed_mps=0.0).step(u, 0.0)
    assert w.ttc_s == pytest.approx(t, abs=1e-6)
    assert engine(motion_model="ca").step(u, 0.0) == []


def test_pet_horizon() -> None:
    # test_crossing_pet_warning moved back 10 m each: B's front reaches the area after
    # (40 − 1 − 2) / 10 = 3.7 s, beyond the default pet_horizon_s of 3 s
    u = scene(
        [
            {"id": 1, "xy": (-30, 0), "v": (10.0, 0), "L": 4, "W": 2},
            {"id": 2, "xy": (0, -40), "v": (0, 10.0), "h": np.pi / 2, "L": 4, "W": 2},
        ]
    )
    assert engine().step(u, 0.0) == []
    (w,) = engine(pet_horizon_s=4.0).step(u, 0.0)
    assert (w.kind, w.pet_s) == ("pet", pytest.approx(0.4))


def test_sideways_noise_is_no_contact() -> None:
    # neighbours in adjacent lanes 3.4 m apart, B drifting over at 0.6 m/s (filter noise):
    # plain TTC 1.6 / 0.6 = 2.67 s (4.5 × 1.8 boxes). Certain for any relative-velocity
    # error up to 0.3 m/s only when 3.4 − 0.6t ≤ 1.8 − 0.3t, at 5.3 s: beyond the 5 s
    # horizon, so no warning
    u = scene([{"id": 1, "v": (10.0, 0)}, {"id": 2, "xy": (0.0, 3.4), "v": (10.0, -0.6)}])
    (w,) = engine(ttc_velocity_margin_mps=0.0).step(u, 0.0)
    assert w.ttc_s == pytest.approx(1.6 / 0.6)
    e = engine(ttc_velocity_margin_mps=0.3)
    assert e.step(u, 0.0) == []
    assert e.last is not None and e.last.ttc_s[0] == pytest.approx(1.6 / 0.6)
    assert e.last.ttc_certain_s[0] == np.inf
    # a rear-end approach keeps its warning, and reports the plain TTC
    (w,) = engine(ttc_velocity_margin_mps=0.3).step(rear_end(20.0), 0.0)
    assert w.ttc_s == pytest.approx((20.0 - 4.5) / 8.0)


def test_boxes_overlapping_now_raise_no_ttc_warning_by_default() -> None:
    # two cars closing at 2 m/s whose boxes already overlap (centres 4 m apart, 4.5 m long):
    # TTC 0. Not a contact ahead that a warning could prevent: quiet by default
    u = scene([{"id": 1, "v": (2.0, 0)}, {"id": 2, "xy": (4.0, 0.2)}])
    e = engine()
    assert e.step(u, 0.0) == []
    assert e.last is not None and e.last.ttc_s.tolist() == [0.0]
    (w,) = engine(warn_on_overlap=True, min_apart_frames=0).step(u, 0.0)
    assert (w.kind, w.severity, w.ttc_s) == ("ttc", "critical", 0.0)
    # 1 m further apart the contact is 0.25 s ahead: warned
    (w,) = engine().step(scene([{"id": 1, "v": (2.0, 0)}, {"id": 2, "xy": (5.0, 0.2)}]), 0.0)
    assert w.ttc_s == pytest.approx(0.25)


def split_truck(dx: float) -> RoadUsers:
    # two tracks on the halves of one 9 m truck driving east at 8 m/s; the front half's
    # filter lags by 1 m/s, so on its own the pair looks like a rear-end closing at 1 m/s
    return scene([{"id": 1, "v": (8.0, 0), "L": 4.5, "W": 2.5},
                  {"id": 2, "xy": (dx, 0.0), "v": (7.0, 0), "L": 4.5, "W": 2.5}])


def test_a_pair_never_seen_apart_is_one_road_user_detected_twice() -> None:
    dt = 1 / 30
    # overlapping ever since both appeared: no warning, even where overlaps are warned
    e = engine(warn_on_overlap=True)
    for k in range(5):
        assert e.step(split_truck(4.0), k * dt) == []
    # without the rule the same frames warn at once (TTC 0)
    (w,) = engine(warn_on_overlap=True, min_apart_frames=0).step(split_truck(4.0), 0.0)
    assert w.objects == (1, 2) and w.ttc_s == 0.0
    # a pair first seen apart (TTC (5 − 4.5) / 1 = 0.5 s) and then overlapping stays a pair
    e = engine(warn_on_overlap=True)
    (w,) = e.step(split_truck(5.0), 0.0)
    assert w.ttc_s == pytest.approx(0.5)
    (w,) = e.step(split_truck(4.0), 1.1)  # the first warning has expired
    assert w.ttc_s == 0.0
    # min_apart_frames=3: seen apart on two frames is not enough
    e = engine(warn_on_overlap=True, min_apart_frames=3, ttc_critical_s=0.1,
               ttc_warning_s=0.1)
    assert e.step(split_truck(5.0), 0.0) == [] and e.step(split_truck(5.0), dt) == []
    assert e.step(split_truck(4.0), 2 * dt) == []
    # a pair that leaves the candidates (a user gone) is forgotten: it has to be seen
    # apart again
    e = engine(warn_on_overlap=True)
    assert len(e.step(split_truck(5.0), 0.0)) == 1
    e.step(split_truck(5.0)[[0]], 0.5)
    assert e.step(split_truck(4.0), 2.0) == []


def test_confirmation_follows_the_pair_not_the_row_order() -> None:
    # the tracker lists its tracks in a different order from frame to frame: the pair's
    # confirmation run must not start again when the rows swap
    dt = 1.0 / 30.0
    e = engine(confirm_frames=3)
    fwd = rear_end(20.0)  # rows: follower 1, leader 2
    rev = fwd[np.array([1, 0])]  # rows: leader 2, follower 1
    assert e.step(fwd, 0.0) == []
    assert e.step(rev, dt) == []
    (w,) = e.step(fwd, 2 * dt)
    assert (w.kind, sorted(w.objects)) == ("ttc", [1, 2])


def test_a_user_whose_speed_the_filter_does_not_know_raises_no_pair_warning() -> None:
    """The rear-end pair at a 1.94-s TTC warns while both speeds are known to 0.2 m/s;
    with the follower's speed σ 6.7 m/s (a filter just restarted on a jumped fix, as a
    bus pulling away from a stop line had) the pair raises nothing, and again once its
    σ is back within max_speed_std_mps."""
    e = engine()
    u = rear_end(20.0)

    def with_std(std: float) -> RoadUsers:
        return RoadUsers(u.id, u.cls, u.xy, u.v, u.a, u.heading, u.length, u.width,
                         np.array([std, 0.2]))

    assert [w.objects for w in e.step(with_std(0.2), 10.0)] == [(1, 2)]
    e.reset()
    assert e.step(with_std(6.7), 10.0) == []
    assert e.step(with_std(1.5), 10.1) != []  # at the limit: known
    with pytest.raises(InputError, match="speed_std"):
        RoadUsers(u.id, u.cls, u.xy, u.v, u.a, u.heading, u.length, u.width,
                  np.array([np.nan, 0.2]))


def test_the_zone_rules_take_the_engines_speed_sigma_bound() -> None:
    """safety.max_speed_std_mps reaches the zone rules: a car at 72 km/h in a 50 km/h zone
    whose filter gives its speed σ 6.7 m/s raises no speeding warning; at σ 0.2 it does.
    (The rules' own test hands the bound in directly.)"""
    zone = ZoneConfig(name="east", polygon=[(-100, -1.75), (100, -1.75), (100, 1.75),
                                            (-100, 1.75)], speed_limit_kmh=50)
    u = scene([{"id": 1, "xy": (20, 0), "v": (20.0, 0)}])

    def with_std(std: float) -> RoadUsers:
        return RoadUsers(u.id, u.cls, u.xy, u.v, u.a, u.heading, u.length, u.width,
                         np.array([std]))

    assert SafetyEngine(SafetyConfig(zones=[zone])).step(with_std(6.7), 0.0) == []
    (w,) = SafetyEngine(SafetyConfig(zones=[zone])).step(with_std(0.2), 0.0)
    assert w.kind == "speeding"
