"""Scorer.conflict_scores on hand-built frames: which conflicts count, how warnings map."""

from __future__ import annotations

import csv
from types import SimpleNamespace

import numpy as np
import pytest

from rsu.evaluate import Scorer
from rsu.sim.truth import Conflict


def box(k: int) -> list[float]:
    """A 50 px box of its own for each truth id (no two overlap)."""
    return [100.0 * k, 0.0, 100.0 * k + 50.0, 50.0]


#: Ground truth of the road users: car 1 drives east at 10 m/s towards car 2 standing 20 m
#: ahead (true TTC (20 − 4.5) / 10 = 1.55 s in every frame); everyone else stands apart.
MOVING = {1: {"xy": (0.0, 0.0), "speed": 10.0}, 2: {"xy": (20.0, 0.0)}}


def truth_user(k: int, cls: str = "car") -> SimpleNamespace:
    kin = MOVING.get(k, {"xy": (100.0 * k, 50.0)})
    vis = None if cls == "pedestrian" else np.full(12, 2, np.int8)  # all keypoints in sight
    return SimpleNamespace(id=k, cls=cls, box=box(k), xy=np.array(kin["xy"]), heading=0.0,
                           speed=kin.get("speed", 0.0), length=4.5, width=1.8,
                           visibility=vis)


def frame(t: float, truth_ids: list[int], tracks: dict[int, int | None],
          warnings: list[tuple[str, tuple[int, int]]] = (),
          pedestrians: tuple[int, ...] = ()) -> SimpleNamespace:
    """One FrameResult-like record.

    Args:
        t: scenario time, s; truth_ids: road users in view (box(k) each, kinematics from
            ``MOVING``), ``pedestrians`` among them.
        tracks: track id → the truth id whose box it has (None: a box on nothing).
        warnings: (kind, (track, track)) raised in this frame.
    """
    users = [truth_user(k, "pedestrian" if k in pedestrians else "car") for k in truth_ids]
    objs = [SimpleNamespace(id=tid, x_m=None, y_m=None, speed_mps=None) for tid in tracks]
    xyxy = np.array([box(k) if k is not None else [5000.0, 0, 5050.0, 50.0]
                     for k in tracks.values()]).reshape(-1, 4)
    w = SimpleNamespace(warnings=[SimpleNamespace(kind=k, objects=list(p)) for k, p in warnings])
    return SimpleNamespace(
        frame=SimpleNamespace(truth=SimpleNamespace(t=t, users=users), ts=1000.0 + t),
        objects=SimpleNamespace(objects=objs),
        detections=SimpleNamespace(xyxy=xyxy),
        warnings=w if warnings else None,
    )


def conflict(a: int, b: int, value: float, t: float, kind: str = "ttc") -> Conflict:
    return Conflict(kind, (a, b), value, t, np.zeros(2))


def test_targets_are_the_observable_conflicts() -> None:
    conflicts = [
        conflict(1, 2, 2.0, 5.0),  # both in view, true TTC 1.55 s in the frames: a target
        conflict(1, 9, 1.0, 5.0),  # user 9 never in view: cannot be warned about
        conflict(1, 3, 2.5, 50.0),  # long after the last frame (10 s)
        conflict(3, 4, 2.5, 5.0),  # in view, but standing apart (TTC ∞) in every frame
        conflict(2, 3, 4.5, 8.0),  # not a conflict (≥ 3 s) and not near one (≥ 3 + 1 s)
        conflict(1, 3, 1.0, 9.0, kind="pet"),  # a PET target: both in view near 9 s
        conflict(5, 6, 0.5, 5.0),  # two pedestrians: not the safety stage's business
    ]
    s = Scorer(None, conflicts=conflicts)  # type: ignore[arg-type]
    tracks = {11: 1, 12: 2, 13: 3}
    for t in range(11):
        w = []
        if t == 4:
            w = [("ttc", (11, 12))]  # 1 s before the (1, 2) conflict: found
        if t == 9:
            w = [("ttc", (12, 13))]  # a false warning
        s.add(frame(float(t), [1, 2, 3, 4, 5, 6], tracks, w, pedestrians=(5, 6)))  # type: ignore[arg-type]
    c = s.conflict_scores()
    assert (c["true_conflicts"], c["unobservable_conflicts"], c["found"]) == (2, 4, 1)
    assert c["recall"] == pytest.approx(0.5)  # the PET target was not warned about
    assert (c["warned_pairs"], c["unmatched_warned_pairs"]) == (2, 0)
    assert c["precision"] == pytest.approx(0.5)
    assert (c["found_before_min"], c["median_lead_s"]) == (1, pytest.approx(1.0))


def test_a_conflict_with_a_hidden_vehicle_is_not_a_target() -> None:
    """Car 2 stands wholly behind a bus (every keypoint occluded, visibility 1) until t = 6;
    the (1, 2) conflict at 2 s has passed its window (3 s) by then: unobservable, counted as
    hidden. Seen from t = 6 on, a second conflict of the pair at 8 s is a target."""
    for late in (False, True):
        conflicts = [conflict(1, 2, 2.0, 2.0)] + ([conflict(1, 2, 2.0, 8.0)] if late else [])
        s = Scorer(None, conflicts=conflicts, window_s=3.0)  # type: ignore[arg-type]
        for t in range(11):
            f = frame(float(t), [1, 2], {11: 1, 12: 2})
            for u in f.frame.truth.users:
                u.visibility = np.full(12, 1 if (u.id == 2 and t < 6) else 2, np.int8)
            s.add(f)  # type: ignore[arg-type]
        c = s.conflict_scores()
        got = (c["true_conflicts"], c["unobservable_conflicts"], c["hidden_conflicts"])
        # the pair's two conflicts are one key: observable by the later one
        assert got == ((1, 0, 0) if late else (0, 1, 1))


def test_a_vehicle_truth_without_visibility_is_refused_not_taken_as_in_sight() -> None:
    """Truth rendered without keypoints cannot say whether a vehicle was hidden: the
    scorer names the road user instead of counting it in sight (the demo once did, so
    no conflict of its ever counted as hidden). A pedestrian needs no visibility."""
    s = Scorer(None, conflicts=[conflict(1, 2, 2.0, 2.0)], window_s=3.0)  # type: ignore[arg-type]
    f = frame(1.0, [1, 2], {11: 1, 12: 2})
    f.frame.truth.users[1].visibility = None
    with pytest.raises(ValueError, match=r"road user 2 \(car\)"):
        s.add(f)  # type: ignore[arg-type]
    s = Scorer(None, conflicts=[conflict(1, 2, 2.0, 2.0)], window_s=3.0)  # type: ignore[arg-type]
    s.add(frame(1.0, [1, 2], {11: 1, 12: 2}, pedestrians=(2,)))  # type: ignore[arg-type]
    assert s.conflict_scores()["true_conflicts"] == 1


def test_found_only_within_window() -> None:
    s = Scorer(None, conflicts=[conflict(1, 2, 2.0, 5.0)], window_s=3.0)  # type: ignore[arg-type]
    for t in range(11):
        s.add(frame(float(t), [1, 2], {11: 1, 12: 2},  # type: ignore[arg-type]
                    [("pet", (11, 12))] if t == 9 else []))
    c = s.conflict_scores()
    # warned 4 s after: not found, but the pair is a true conflict, so precision is 1
    assert (c["found"], c["recall"], c["precision"]) == (0, 0.0, 1.0)


def test_a_warning_after_the_closest_moment_is_found_late() -> None:
    """Warned 2 s after the smallest TTC (5 s) and again at 7.5 s: found (within the 3-s
    window), its lead the first warning's, −2 s; not warned by the closest moment."""
    s = Scorer(None, conflicts=[conflict(1, 2, 2.0, 5.0)], window_s=3.0)  # type: ignore[arg-type]
    for t in (0.0, 2.0, 4.0, 7.0, 7.5, 9.0):
        s.add(frame(t, [1, 2], {11: 1, 12: 2},  # type: ignore[arg-type]
                    [("ttc", (11, 12))] if t >= 7.0 and t < 9.0 else []))
    c = s.conflict_scores()
    assert (c["found"], c["found_before_min"]) == (1, 0)
    assert c["median_lead_s"] == pytest.approx(-2.0)
    row = s._conflict_table()["targets"][0]
    assert row["lead_s"] == pytest.approx(-2.0)


def test_warnings_map_with_the_frame_matches() -> None:
    # track 21 follows user 1 for 7 frames, then (an identity switch) user 3; user 2 is
    # track 22 from t = 1 (track 25 at t = 0, which then drifts onto nothing); track 99
    # never matches anyone
    # a PET conflict of users 2 and 3 (observable: both in view from t = 7)
    s = Scorer(None, conflicts=[conflict(2, 3, 1.0, 8.0, kind="pet")])  # type: ignore[arg-type]
    for t in range(10):
        if t == 0:
            tracks: dict[int, int | None] = {21: 1, 25: 2, 99: None}
        elif t < 7:
            tracks = {21: 1, 22: 2, 25: None, 99: None}
        else:
            tracks = {21: 3, 22: 2, 99: None}
        w = []
        if t == 5:
            # a ghost track and two tracks of the same user (25 mapped by its vote to 2)
            w = [("ttc", (21, 99)), ("ttc", (22, 25))]
        if t == 8:
            w = [("pet", (21, 22))]  # track 21 is user 3 now: the (2, 3) conflict
        truth = [1, 2] if t < 7 else [2, 3]
        s.add(frame(float(t), truth, tracks, w))  # type: ignore[arg-type]
    assert s._truth_id(21) == 1  # by majority vote track 21 is user 1 ...
    c = s.conflict_scores()
    # ... but the frame of the warning says 3: the conflict is found
    assert (c["true_conflicts"], c["found"]) == (1, 1)
    # the ghost pair and the same-user pair count as false warned pairs
    assert (c["warned_pairs"], c["unmatched_warned_pairs"]) == (3, 2)
    assert c["precision"] == pytest.approx(1 / 3)


def test_identity_switches_and_ranged_speed_are_counted() -> None:
    """Hand-made frames: one user matched to track 1, then to track 2 (one switch), then 2
    again (no switch); speed errors 1 m/s near and 3 m/s beyond the range."""
    from types import SimpleNamespace as NS

    import numpy as np

    from calibration.camera import Camera
    from rsu.evaluate import Scorer

    cam = Camera.from_pose(f=1000, height=10, tilt=0.3, cx=640, cy=360)
    sc = Scorer(cam, settle_s=0.0, max_range_m=60.0)

    def frame(t, track, y, speed):
        user = NS(id=7, box=np.array([100, 100, 200, 200.0]), xy=np.array([0.0, y]), speed=10.0,
                  cls="car", kind="vehicle")
        obj = NS(id=track, x_m=0.0, y_m=y, speed_mps=speed)
        return NS(frame=NS(truth=NS(t=t, users=[user]), ts=1000.0 + t),
                  objects=NS(objects=[obj]), detections=NS(xyxy=np.array([[100, 100, 200, 200]])),
                  warnings=None)

    for t, track, y, v in ((0.0, 1, 30.0, 11.0), (0.1, 2, 30.0, 11.0), (0.2, 2, 90.0, 13.0)):
        sc.add(frame(t, track, y, v))
    s = sc.summary(None)
    assert s["id_switches"] == 1 and s["truth_users_tracked"] == 1
    assert abs(s["speed_mae_kmh_within_range"] - 3.6) < 1e-9
    assert abs(s["speed_mae_kmh"] - 3.6 * 5 / 3) < 1e-9


def test_frames_before_score_from_are_left_out() -> None:
    # the same frames as test_found_only_within_window's find: a conflict at t = 5 s warned
    # about at 4 s. Scored from 4.5 s on the warning is not seen; the conflict, observable
    # at 5 s, is a target all the same: recall 0
    warned = [frame(4.0, [1, 2], {11: 1, 12: 2}, [("ttc", (11, 12))]),
              frame(5.0, [1, 2], {11: 1, 12: 2})]
    for start, found in ((0.0, 1), (4.5, 0)):
        s = Scorer(None, conflicts=[conflict(1, 2, 1.55, 5.0)],  # type: ignore[arg-type]
                   score_from_s=start)
        for f in warned:
            s.add(f)
        r = s.conflict_scores()
        assert (r["true_conflicts"], r["found"]) == (1, found)
        assert s.matches == (4 if start == 0.0 else 2)


def test_class_accuracy_is_the_share_of_matches_with_the_users_class() -> None:
    from types import SimpleNamespace as NS

    import numpy as np

    from calibration.camera import Camera
    from rsu.evaluate import Scorer

    cam = Camera.from_pose(f=1000, height=10, tilt=0.3, cx=640, cy=360)
    sc = Scorer(cam)
    assert sc.summary(None)["class_accuracy"] is None
    for t, cls in ((0.0, "car"), (0.1, "suv"), (0.2, "car"), (0.3, None)):
        user = NS(id=7, box=np.array([100, 100, 200, 200.0]), xy=np.array([0.0, 30.0]),
                  speed=10.0, cls="car", kind="vehicle")
        obj = NS(id=1, x_m=None, y_m=None, speed_mps=None, cls=cls)
        sc.add(NS(frame=NS(truth=NS(t=t, users=[user]), ts=1000.0 + t),
                  objects=NS(objects=[obj]), detections=NS(xyxy=np.array([[100, 100, 200, 200]])),
                  warnings=None))
    # three matches carry a class, two of them the user's; the unclassed one is not counted
    assert sc.summary(None)["class_accuracy"] == pytest.approx(2 / 3)


def test_each_missed_conflict_gets_its_cause_and_the_report_lists_them(tmp_path) -> None:
    """Four PET targets at t = 5 (each pair in view and in sight throughout):
    (1, 2) warned on its tracks: found; (3, 4): no track ever held user 3 — untracked;
    (5, 6): both tracked, never warned — not warned; (7, 8): their tracks 17 and 18 were
    warned about at t = 5, but in that frame track 17 held user 9 (a switch): the warning
    went to the pair (8, 9) — other identities; (20, 21): track 30 held one, then the
    other, frame by frame (a box on both) — one track."""
    pairs = ((1, 2), (3, 4), (5, 6), (7, 8), (20, 21))
    conflicts = [conflict(a, b, 1.0, 5.0, kind="pet") for a, b in pairs]
    s = Scorer(None, conflicts=conflicts, keep_rows=True)  # type: ignore[arg-type]
    users = [1, 2, 3, 4, 5, 6, 7, 8, 9, 20, 21]
    for t in range(11):
        tracks: dict[int, int | None] = {11: 1, 12: 2, 14: 4, 15: 5, 16: 6, 18: 8,
                                         30: 20 if t % 2 else 21}
        tracks.update({17: 9, 19: 7} if t == 5 else {17: 7, 19: 9})
        w = [("pet", (11, 12)), ("pet", (17, 18))] if t == 5 else []
        s.add(frame(float(t), users, tracks, w))  # type: ignore[arg-type]
    c = s.conflict_scores()
    assert (c["true_conflicts"], c["found"]) == (5, 1)
    assert c["missed_by_cause"] == {"untracked": 1, "one_track": 1, "not_warned": 1,
                                    "other_identities": 1}
    # the (8, 9) pair is no conflict: precision 1 of 2
    assert (c["warned_pairs"], c["precision"]) == (2, 0.5)

    paths = {p.name: p for p in s.write_report(tmp_path)}
    assert set(paths) == {"conflicts.csv", "warnings.csv", "objects.csv"}
    with paths["conflicts.csv"].open() as fh:
        rows = {(r["user_a"], r["user_b"]): r for r in csv.DictReader(fh)}
    assert {k: (r["found"], r["cause"]) for k, r in rows.items()} == {
        ("1", "2"): ("True", ""), ("3", "4"): ("False", "untracked"),
        ("5", "6"): ("False", "not_warned"), ("7", "8"): ("False", "other_identities"),
        ("20", "21"): ("False", "one_track")}
    assert (rows[("7", "8")]["tracks_a"], rows[("3", "4")]["tracks_a"]) == ("17 19", "")
    with paths["warnings.csv"].open() as fh:
        got = [(r["track_a"], r["track_b"], r["user_a"], r["user_b"], r["range_m"], r["verdict"])
               for r in csv.DictReader(fh)]
    # (these objects carry no positions, so no range)
    assert got == [("11", "12", "1", "2", "", "conflict"), ("17", "18", "9", "8", "", "false")]
    with paths["objects.csv"].open() as fh:
        assert len(list(csv.DictReader(fh))) == s.matches == 11 * 9
    # without kept rows there is no objects.csv
    s.keep_rows = False
    assert {p.name for p in s.write_report(tmp_path / "b")} == {"conflicts.csv", "warnings.csv"}


def test_a_user_tracked_only_before_and_after_its_conflict_is_untracked() -> None:
    """Car 1 closes on car 2 (true TTC 1.55 s) only from t = 4 to 6; before and after it
    stands (TTC ∞). Its track holds it then but loses it from 4 to 6: tracked within the
    conflict's 3-s window, yet not while the conflict was there to see — untracked. With
    the track through 4-6 the miss is the safety stage's: not warned."""
    for lost in (True, False):
        s = Scorer(None, conflicts=[conflict(1, 2, 1.55, 5.0)], window_s=3.0)  # type: ignore[arg-type]
        for t in range(11):
            closing = 4 <= t <= 6
            tracks: dict[int, int | None] = {12: 2} if (lost and closing) else {11: 1, 12: 2}
            f = frame(float(t), [1, 2], tracks)
            f.frame.truth.users[0].speed = 10.0 if closing else 0.0
            s.add(f)  # type: ignore[arg-type]
        c = s.conflict_scores()
        assert c["true_conflicts"] == 1 and s.observable_span[("ttc", (1, 2))] == [4.0, 6.0]
        assert c["missed_by_cause"] == {"untracked": int(lost), "one_track": 0,
                                        "not_warned": int(not lost), "other_identities": 0}
