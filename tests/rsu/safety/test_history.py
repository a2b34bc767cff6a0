"""TrackMemory and Persistence on hand-worked frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rsu.errors import InputError
from rsu.safety.history import Persistence, TrackMemory
from rsu.safety.state import RoadUsers


def users(rows: list[dict]) -> RoadUsers:
    get = lambda k, d: np.array([r.get(k, d) for r in rows], dtype=float)  # noqa: E731
    return RoadUsers(
        id=np.array([r["id"] for r in rows]),
        cls=[r.get("cls", "car") for r in rows],
        xy=get("xy", (0.0, 0.0)),
        v=get("v", (0.0, 0.0)),
        a=get("a", (0.0, 0.0)),
        heading=get("h", 0.0),
        length=get("L", 4.5),
        width=get("W", 1.8),
    )


def test_ages_count_from_first_sight_and_ids_are_forgotten() -> None:
    m = TrackMemory(hold_speed_mps=2.0, rest_speed_mps=0.5, forget_after_s=5.0)
    _, age = m.update(users([{"id": 1}]), 10.0)
    assert age.tolist() == [0.0]
    _, age = m.update(users([{"id": 1}, {"id": 2}]), 10.4)
    assert age == pytest.approx([0.4, 0.0])
    # id 1 unseen from 10.4 to 16.0 (> 5 s): forgotten, so it starts again at 0
    _, age = m.update(users([{"id": 2}]), 15.0)
    assert age == pytest.approx([4.6])
    _, age = m.update(users([{"id": 1}, {"id": 2}]), 16.0)
    assert age == pytest.approx([0.0, 5.6])
    m.reset()
    assert len(m) == 0


def test_slow_vehicle_keeps_heading_and_moves_along_it() -> None:
    m = TrackMemory(hold_speed_mps=2.0, rest_speed_mps=0.5)
    # moving east at 5 m/s: heading 0 remembered, nothing changed
    out, _ = m.update(users([{"id": 1, "v": (5.0, 0.0), "a": (-1.0, 0.0)}]), 0.0)
    assert out.heading.tolist() == [0.0] and out.v.tolist() == [[5.0, 0.0]]
    # 1 s later crawling at 1.0 m/s towards 60°, the filter's heading follows the noise;
    # the box keeps 0 rad and the velocity is its projection on the body axis: cos 60° = 0.5
    h = math.radians(60.0)
    slow = users([{"id": 1, "v": (math.cos(h), math.sin(h)), "a": (0.2, 0.4), "h": h}])
    out, _ = m.update(slow, 1.0)
    assert out.heading[0] == pytest.approx(0.0)
    np.testing.assert_allclose(out.v, [[0.5, 0.0]], atol=1e-12)
    np.testing.assert_allclose(out.a, [[0.2, 0.0]], atol=1e-12)
    # the input is untouched (stages never mutate their inputs)
    assert slow.heading[0] == pytest.approx(h) and slow.v[0, 1] == pytest.approx(math.sin(h))
    # fast again at 90°: the new heading is taken as given
    out, _ = m.update(users([{"id": 1, "v": (0.0, 3.0), "h": math.pi / 2}]), 2.0)
    assert out.heading[0] == pytest.approx(math.pi / 2) and out.v[0] == pytest.approx([0, 3])


def test_never_fast_keeps_given_heading_and_pedestrians_are_not_projected() -> None:
    m = TrackMemory(hold_speed_mps=2.0, rest_speed_mps=0.5)
    out, _ = m.update(users([{"id": 1, "v": (0.0, 1.0), "h": 1.0}]), 0.0)
    assert out.heading[0] == 1.0 and out.v[0].tolist() == [0.0, 1.0]  # nothing held yet
    m.update(users([{"id": 2, "cls": "pedestrian", "v": (2.5, 0.0), "L": 0.5, "W": 0.5}]), 0.0)
    ped = users([{"id": 2, "cls": "pedestrian", "v": (0.0, 1.2), "h": 1.5, "L": 0.5, "W": 0.5}])
    out, _ = m.update(ped, 1.0)
    # a pedestrian's heading is held (box orientation) but it does step sideways
    assert out.heading[0] == pytest.approx(0.0) and out.v[0].tolist() == [0.0, 1.2]


def test_rest_zeroes_velocity_and_acceleration() -> None:
    m = TrackMemory(hold_speed_mps=0.0, rest_speed_mps=0.5)
    out, _ = m.update(users([{"id": 1, "v": (0.3, 0.2), "a": (1.5, 0.0)},
                             {"id": 2, "v": (0.6, 0.0), "a": (1.5, 0.0)}]), 0.0)
    # |v| = 0.36 < 0.5: at rest; 0.6 m/s: moving, untouched
    assert out.v.tolist() == [[0.0, 0.0], [0.6, 0.0]]
    assert out.a.tolist() == [[0.0, 0.0], [1.5, 0.0]]
    off = TrackMemory(hold_speed_mps=0.0, rest_speed_mps=0.0)
    out, _ = off.update(users([{"id": 1, "v": (0.3, 0.2), "a": (1.5, 0.0)}]), 0.0)
    assert out.v.tolist() == [[0.3, 0.2]]


def test_memory_bad_input() -> None:
    with pytest.raises(InputError, match="rest_speed_mps"):
        TrackMemory(hold_speed_mps=1.0, rest_speed_mps=-1.0)
    with pytest.raises(InputError, match="finite"):
        TrackMemory(2.0, 0.5).update(users([{"id": 1}]), float("inf"))


def test_persistence_counts_consecutive_frames() -> None:
    p = Persistence()
    assert p.update(["a", "b"]) == [1, 1]
    assert p.update(["a"]) == [2]
    assert p.update(["a", "b"]) == [3, 1]  # b missed a frame: starts again
    assert p.confirmed(["a", "b"], 3).tolist() == [True, False]  # a: 4, b: 2
    assert p.confirmed([], 3).tolist() == []
    assert p.update(["a"]) == [1]  # the empty frame broke a's run
    assert p.update(["a", "a"]) == [2, 2]  # a key named twice in a frame counts once
    with pytest.raises(InputError, match="frames"):
        p.confirmed(["a"], 0)
    p.reset()
    assert len(p) == 0


def test_a_heading_is_remembered_only_from_a_known_speed() -> None:
    """A stopped bus (heading 180°, remembered) whose filter restarts at 3.6 ± 6.7 m/s
    towards 75° keeps 180° when it is slow again: the noise is not remembered."""
    m = TrackMemory(hold_speed_mps=2.0, rest_speed_mps=0.5, max_speed_std_mps=1.5)

    def bus(speed: float, h_deg: float, std: float) -> RoadUsers:
        h = math.radians(h_deg)
        return RoadUsers(np.array([1]), ["bus"], np.zeros((1, 2)),
                         [[speed * math.cos(h), speed * math.sin(h)]], np.zeros((1, 2)),
                         [h], [12.0], [2.5], [std])

    m.update(bus(5.0, 180.0, 0.2), 0.0)
    out, _ = m.update(bus(3.6, 75.0, 6.7), 0.1)
    assert out.heading[0] == pytest.approx(math.radians(75.0))  # fast: as given
    out, _ = m.update(bus(1.0, 80.0, 1.0), 0.2)
    assert out.heading[0] == pytest.approx(math.pi)  # slow: the known heading, not 75°
    with pytest.raises(InputError, match="max_speed_std_mps"):
        TrackMemory(2.0, 0.5, max_speed_std_mps=0.0)
