"""Layouts: lane geometry, connectors with bounded curvature, signals."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.errors import ConfigError
from rsu.sim.layouts import Path, build_layout, intersection_layout, straight_layout


def test_path_sample_matches_vector_methods():
    p = Path(np.column_stack([np.linspace(0, 50, 101), 0.01 * np.linspace(0, 50, 101) ** 2]))
    for s in (0.0, 3.3, 27.1, p.length - 0.1):
        x, y, h, k = p.sample(s)
        np.testing.assert_allclose([x, y], p.point(s)[0], atol=1e-9)
        assert h == pytest.approx(float(p.heading(s)[0]))
        assert k == pytest.approx(float(p.curvature(s)[0]))
    s, lat = p.project(np.array([10.0, 3.0]))
    assert 0 < s < p.length and lat > 0


def test_straight_lanes_drive_on_the_right():
    lay = straight_layout(lanes_per_direction=2)
    n1, s1 = lay.lanes["N1"].path, lay.lanes["S1"].path
    assert n1.point(10)[0][0] > 0 and np.cos(n1.heading(10)[0] - np.pi / 2) > 0.99
    assert s1.point(10)[0][0] < 0 and np.cos(s1.heading(10)[0] + np.pi / 2) > 0.99
    assert lay.lanes["N1"].right == "N2" and lay.lanes["N2"].left == "N1"


def test_intersection_turn_radii_are_realistic():
    lay = intersection_layout()
    turns = [ln for ln in lay.lanes.values() if ln.movement in ("left", "right")]
    assert len(turns) == 8
    for lane in turns:
        k = np.abs(lane.path.curvature(np.linspace(0, lane.path.length, 50)))
        assert 1 / k.max() > 5.0  # no kink tighter than 5 m radius
        assert 1 / k.max() < 40.0
        total = abs(lane.path.heading(lane.path.length)[0] - lane.path.heading(0.0)[0])
        assert total == pytest.approx(np.pi / 2, abs=0.05)
    routes = lay.routes_from("Nin1")
    assert {lay.lanes[r[1]].movement for r in routes} == {"left", "through"}


def test_signal_plan_never_gives_conflicting_greens():
    plan = intersection_layout().signals
    assert plan is not None
    for t in np.arange(0, 2 * plan.cycle, 0.25):
        greens = {g for g in ("NS", "EW", "NSL", "EWL") if plan.state(g, t) != "red"}
        assert len(greens) <= 1


def test_unknown_layout_lists_valid_kinds():
    with pytest.raises(ConfigError, match="straight, curve, intersection"):
        build_layout("roundabout")


@pytest.mark.parametrize("turn", ["right", "left"])
def test_curve_turns_the_stated_way_with_the_stated_radius(turn):
    from rsu.sim.layouts import curve_layout

    lay = curve_layout(radius=100.0, angle_deg=60.0, turn=turn)
    p = lay.lanes["N1"].path
    dh = p.heading(p.length)[0] - p.heading(0.0)[0]
    assert dh == pytest.approx(np.radians(60) * (-1 if turn == "right" else 1), abs=0.02)
    k = p.curvature(np.linspace(0, p.length, 400))
    bend = np.abs(k) > 1e-3
    # N1 is 1.75 m from the centre line, on the inside of a right bend.
    r_lane = 100.0 - 1.75 if turn == "right" else 100.0 + 1.75
    assert np.median(1 / np.abs(k[bend])) == pytest.approx(r_lane, rel=0.03)
