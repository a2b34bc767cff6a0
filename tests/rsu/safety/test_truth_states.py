"""The safety engine on the simulator's true road-user states: the ceiling of the
conflict figures (issue 5's recall ≥ 0.9 and precision ≥ 0.9), free of perception error.

Every road user whose footprint centre is in the camera's view is handed over with its
true position, velocity, acceleration, heading and extent, at the camera's 25 fps, for
30 s of the built-in intersection; the conflicts are scored by :mod:`rsu.evaluate`
against the simulator's true TTC/PET conflicts. What the demo loses beyond this is
perception (boxes, keypoints, localisation), not the engine.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from rsu.evaluate import Scorer
from rsu.safety.config import SafetyConfig
from rsu.safety.engine import SafetyEngine
from rsu.safety.state import RoadUsers
from rsu.sim.scenario import load_scenario
from rsu.sim.simulation import Simulation

TS0 = 1.8e9


def test_engine_finds_the_true_conflicts_from_true_states() -> None:
    sc = load_scenario("intersection")
    sim = Simulation(sc.model_copy(update={"duration": 40.0}), seed=0)
    cam = sim.camera
    w, h = sim.size
    engine = SafetyEngine(SafetyConfig())
    scorer = Scorer(cam, conflicts=list(sim.conflicts))
    warned_pairs = 0
    for t in sim.frame_times(30.0, start=10.0):
        users = []
        for tr in sim.tracks.values():
            k = tr.index_at(float(t), sim.dt)
            if k is None:
                continue
            uv = cam.project(np.array([[*tr.xy[k], 0.0]]))[0]
            if not (np.all(np.isfinite(uv)) and 0 <= uv[0] < w and 0 <= uv[1] < h):
                continue
            a = tr.agent
            ped = a.cls == "pedestrian"
            users.append(SimpleNamespace(
                id=a.id, cls=a.cls, xy=tr.xy[k], heading=float(tr.heading[k]),
                speed=float(tr.speed[k]), accel=float(tr.accel[k]),
                length=0.5 if ped else a.length, width=0.5 if ped else a.width,
                # the engine is handed every user, hidden or not: all count as in sight
                visibility=None if ped else np.full(12, 2, np.int8)))
        scorer.observe(float(t), users)
        if not users:
            continue
        hd = np.array([u.heading for u in users])
        fwd = np.column_stack([np.cos(hd), np.sin(hd)])
        state = RoadUsers(
            np.array([u.id for u in users]), np.array([u.cls for u in users]),
            np.array([u.xy for u in users]), fwd * np.array([u.speed for u in users])[:, None],
            fwd * np.array([u.accel for u in users])[:, None], hd,
            np.array([u.length for u in users]), np.array([u.width for u in users]))
        for wng in engine.step(state, TS0 + float(t)):
            if len(wng.objects) == 2 and wng.kind in ("ttc", "pedestrian", "pet"):
                a, b = sorted(int(i) for i in wng.objects)
                kind = "pet" if wng.kind == "pet" else "ttc"
                scorer.record_warning(kind, (a, b), (a, b), float(t))
                warned_pairs += 1
    r = scorer.conflict_scores()
    # measured: 11 of 12 observable conflicts found (0.92), 14 pairs warned, all true
    assert r["true_conflicts"] >= 10, r
    assert r["recall"] >= 0.9, r
    assert r["precision"] >= 0.9, r
    assert r["unmatched_warned_pairs"] == 0 and warned_pairs > 0
