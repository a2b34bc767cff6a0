"""RoadUsers: validation with expected-vs-actual messages, masks, derived quantities."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.errors import InputError
from rsu.safety.state import RoadUsers


def make(n: int = 3, **over: object) -> RoadUsers:
    fields: dict[str, object] = {
        "id": np.arange(n),
        "cls": ["car"] * n,
        "xy": np.arange(2 * n, dtype=float).reshape(n, 2),
        "v": np.ones((n, 2)),
        "a": np.zeros((n, 2)),
        "heading": np.zeros(n),
        "length": np.full(n, 4.0),
        "width": np.full(n, 2.0),
    }
    fields.update(over)
    return RoadUsers(**fields)  # type: ignore[arg-type]


def test_shape_error_names_field_and_shapes() -> None:
    with pytest.raises(InputError, match=r"RoadUsers.xy: expected shape \(3, 2\), got \(3, 3\)"):
        make(xy=np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"RoadUsers.heading: expected shape \(3,\), got \(2,\)"):
        make(heading=np.zeros(2))
    with pytest.raises(InputError, match=r"RoadUsers.cls: expected shape \(3,\)"):
        make(cls=["car"])


def test_bad_values_rejected() -> None:
    with pytest.raises(InputError, match="unknown class"):
        make(cls=["car", "spaceship", "car"])
    with pytest.raises(InputError, match="NaN"):
        make(v=np.array([[np.nan, 0.0], [0, 0], [0, 0]]))
    with pytest.raises(InputError, match="> 0"):
        make(length=np.array([4.0, 0.0, 4.0]))
    with pytest.raises(InputError, match="unique"):
        make(id=np.array([1, 1, 2]))
    with pytest.raises(InputError, match="integers"):
        make(id=np.array([1.0, 2.0, 3.0]))


def test_mask_and_index_return_subsets() -> None:
    u = make(4, cls=["car", "pedestrian", "bus", "pedestrian"])
    peds = u[u.is_pedestrian]
    assert isinstance(peds, RoadUsers)
    assert peds.id.tolist() == [1, 3]
    np.testing.assert_array_equal(peds.xy, u.xy[[1, 3]])
    assert len(u[np.array([2])]) == 1 and u[2].cls.tolist() == ["bus"]
    assert len(u[1:3]) == 2
    with pytest.raises(InputError, match=r"mask: expected shape \(4,\)"):
        u[np.array([True, False])]


def test_inputs_are_copied_not_shared() -> None:
    xy = np.zeros((3, 2))
    u = make(xy=xy)
    xy[0, 0] = 99.0
    assert u.xy[0, 0] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        u.xy[0, 0] = 1.0


def test_empty() -> None:
    e = RoadUsers.empty()
    assert len(e) == 0 and e.xy.shape == (0, 2) and e.corners().shape == (0, 4, 2)


def test_corners_speed_and_travel_direction() -> None:
    # a 4 m × 2 m box at (10, 5) facing +y: corners at x = 10 ± 1, y = 5 ± 2
    u = make(1, xy=[[10.0, 5.0]], heading=[np.pi / 2], v=[[0.0, 3.0]])
    c = u.corners()[0]
    np.testing.assert_allclose(c, [[11, 7], [9, 7], [9, 3], [11, 3]], atol=1e-12)
    np.testing.assert_allclose(u.speed, [3.0])
    # a user below the moving speed takes its body heading as direction of travel
    still = make(1, v=[[0.1, 0.0]], heading=[1.0])
    assert still.travel_direction(min_speed=0.5)[0] == pytest.approx(1.0)
    assert u.travel_direction()[0] == pytest.approx(np.pi / 2)
