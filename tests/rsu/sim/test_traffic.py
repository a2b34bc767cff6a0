"""Traffic: truth speeds are trajectory derivatives; no collisions; signals obeyed."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.sim.scenario import load_scenario
from rsu.sim.simulation import Simulation


@pytest.fixture(scope="module")
def inter():
    return Simulation(load_scenario("intersection").model_copy(update={"duration": 40.0}), 0)


def test_speed_and_heading_match_trajectory_derivatives(inter):
    checked = 0
    for tr in inter.tracks.values():
        if len(tr.t) < 5 or tr.agent.kind != "vehicle":
            continue
        dt = inter.dt
        vel = (tr.xy[2:] - tr.xy[:-2]) / (2 * dt)
        speed = np.linalg.norm(vel, axis=1)
        np.testing.assert_allclose(tr.speed[1:-1], speed, atol=0.05 + 0.01 * speed.max())
        moving = speed > 1.0
        dh = np.angle(np.exp(1j * (np.arctan2(vel[:, 1], vel[:, 0]) - tr.heading[1:-1])))
        assert np.all(np.abs(dh[moving]) < 0.03)
        acc = np.gradient(tr.speed, dt)
        inner = slice(3, -3)
        assert np.median(np.abs(acc[inner] - tr.accel[inner])) < 0.2
        checked += 1
    assert checked > 10


def test_no_two_road_users_ever_overlap(inter):
    """With full footprints: no pair has TTC 0 (overlapping now) at any step — queues,
    lane changes around a stopped car, turns and pedestrians included."""
    stopped = Simulation(load_scenario("stopped_vehicle"), 0)
    for sim in (inter, stopped):
        hits = [c for c in sim.conflicts if c.kind == "ttc" and c.value_s == 0.0]
        assert not hits, [c.to_dict() for c in hits]
    changed = sum(len(set(t.lane)) > 1 for t in stopped.tracks.values())
    assert changed >= 3  # traffic changed lanes around the stopped car
    assert stopped.tracks[1].speed[-1] == 0.0


def test_vehicles_stop_on_red(inter):
    lay = inter.layout
    plan = lay.signals
    for tr in inter.tracks.values():
        a = tr.agent
        if a.kind != "vehicle" or a.ignore_signals:
            continue
        for k in range(1, len(tr.t)):
            lane = lay.lanes[tr.lane[k - 1]]
            nxt = tr.lane[k]
            # Entering a connector from a stop line only while that movement is not red.
            if lane.stop_s is not None and lay.lanes[nxt].kind == "connector" and nxt != lane.id:
                from rsu.sim.layouts import movement_signal

                state = plan.state(movement_signal(lane, lay.lanes[nxt]), tr.t[k])
                assert state != "red" or plan.state(
                    movement_signal(lane, lay.lanes[nxt]), tr.t[k] - 2.0) != "red"
