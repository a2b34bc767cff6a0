"""TTC and PET against closed-form answers."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.sim.traffic import Agent, Track
from rsu.sim.truth import min_ttc, pet, ttc_series


def _track(aid, t, xy, heading, speed, length=4.0, width=2.0, kind="vehicle"):
    n = len(t)
    return Track(Agent(aid, kind, "car", length, width, 1.5), t, xy,
                 np.full(n, heading), np.full(n, speed), np.zeros(n), ["x"] * n)


def test_head_on_ttc_is_gap_over_closing_speed():
    # Fronts 30 m apart, closing at 10 + 15 m/s: TTC = 30 / 25 = 1.2 s.
    pa, pb = np.array([[0.0, 0.0]]), np.array([[34.0, 0.0]])
    ttc = ttc_series(pa, np.array([0.0]), np.array([[10.0, 0]]), 4.0, 2.0,
                     pb, np.array([np.pi]), np.array([[-15.0, 0]]), 4.0, 2.0)
    assert ttc[0] == pytest.approx(1.2, abs=1e-9)


def test_rear_end_and_miss():
    pa, pb = np.array([[0.0, 0.0]]), np.array([[20.0, 0.0]])
    ttc = ttc_series(pa, np.zeros(1), np.array([[20.0, 0]]), 4.0, 2.0,
                     pb, np.zeros(1), np.array([[12.0, 0]]), 4.0, 2.0)
    assert ttc[0] == pytest.approx(16.0 / 8.0)
    # Same speeds in adjacent lanes never meet; already overlapping is 0.
    side = ttc_series(pa, np.zeros(1), np.array([[20.0, 0]]), 4.0, 2.0,
                      np.array([[5.0, 3.5]]), np.zeros(1), np.array([[12.0, 0]]), 4.0, 2.0)
    assert np.isinf(side[0])
    over = ttc_series(pa, np.zeros(1), np.zeros((1, 2)), 4.0, 2.0, np.array([[3.0, 0.5]]),
                      np.zeros(1), np.zeros((1, 2)), 4.0, 2.0)
    assert over[0] == 0.0


def test_crossing_ttc_uses_extents():
    # A goes +x, B goes +y towards the same point; B's front touches A's side when
    # B's front (y + 2) reaches A's near side (y = -1): for A at x in [-2, 2] at that time.
    t = 0.0
    pa = np.array([[-10.0, 0.0]])
    pb = np.array([[0.0, -13.0]])
    ttc = ttc_series(pa, np.zeros(1), np.array([[10.0, 0]]), 4.0, 2.0,
                     pb, np.array([np.pi / 2]), np.array([[0, 10.0]]), 4.0, 2.0)
    # Overlap in x needs |x_a| <= 3 (half lengths/widths 2 + 1): t in [0.7, 1.3];
    # in y needs |y_b| <= 3: t in [1.0, 1.6]. First common instant: 1.0 s.
    assert ttc[0] == pytest.approx(1.0 + t)


def test_pet_of_crossing_paths_known_answer():
    dt = 0.01
    t = np.arange(0, 6, dt)
    # A along +x at 10 m/s passes x=0 at t=2: covers (0,0) while |x| <= 2 -> [1.8, 2.2].
    a = _track(1, t, np.column_stack([10 * (t - 2), np.zeros_like(t)]), 0.0, 10.0)
    # B along +y at 5 m/s, centre at (0,0) at t=3.5: covers it for [3.1, 3.9].
    b = _track(2, t, np.column_stack([np.zeros_like(t), 5 * (t - 3.5)]), np.pi / 2, 5.0)
    val, t2, x, order = pet(a, b)
    assert val == pytest.approx(3.1 - 2.2, abs=1e-3)
    assert order == (1, 2)
    assert t2 == pytest.approx(3.1, abs=1e-3)
    np.testing.assert_allclose(x, [0, 0], atol=1e-6)
    r = min_ttc(a, b, dt)
    assert r is None or r[0] > 0  # they never touch


def test_parallel_paths_have_no_pet():
    t = np.arange(0, 3, 0.02)
    a = _track(1, t, np.column_stack([10 * t, np.zeros_like(t)]), 0.0, 10.0)
    b = _track(2, t, np.column_stack([10 * t - 20, np.zeros_like(t)]), 0.0, 10.0)
    assert pet(a, b) is None
