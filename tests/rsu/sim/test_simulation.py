"""Simulation: designed conflicts hit their targets, truth recomputed from the exported
frames agrees, determinism by seed, frames and truth are consistent."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.sim.scenario import load_scenario
from rsu.sim.simulation import Simulation


@pytest.fixture(scope="module")
def sims():
    return {n: Simulation(load_scenario(n), seed=0)
            for n in ("red_light", "wrong_way", "pedestrian_turn", "hard_brake")}


def _corners(xy, h, length, width):
    u = np.array([np.cos(h), np.sin(h)])
    n = np.array([-u[1], u[0]])
    return np.array([xy + u * length / 2 + n * width / 2, xy + u * length / 2 - n * width / 2,
                     xy - u * length / 2 - n * width / 2, xy - u * length / 2 + n * width / 2])


def _overlap(a, b):
    for poly in (a, b):
        for k in range(4):
            e = poly[(k + 1) % 4] - poly[k]
            nrm = np.array([-e[1], e[0]])
            pa, pb = a @ nrm, b @ nrm
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _brute_min_ttc(sim, ida, idb, around):
    """Min TTC from the per-frame truth (30 Hz, frames within 1 s of ``around``) by stepping
    the constant-velocity future every 5 ms: independent of the analytic interval method."""
    best = np.inf
    for t in sim.frame_times():
        if abs(t - around) > 1.0:
            continue
        ins = {inst.uid: (tr, k) for inst, tr, k in sim.instances_at(float(t))}
        if ida not in ins or idb not in ins:
            continue
        (ta, ka), (tb, kb) = ins[ida], ins[idb]
        va, vb = ta.velocity[ka], tb.velocity[kb]
        for tau in np.arange(0, min(best, 10.0), 0.005):
            a = _corners(ta.xy[ka] + va * tau, ta.heading[ka], ta.agent.length, ta.agent.width)
            b = _corners(tb.xy[kb] + vb * tau, tb.heading[kb], tb.agent.length, tb.agent.width)
            if _overlap(a, b):
                best = min(best, tau)
                break
    return best


@pytest.mark.parametrize("name", ["red_light", "wrong_way", "pedestrian_turn"])
def test_designed_conflicts_hit_their_target(sims, name):
    sim = sims[name]
    assert sim.designed
    for d in sim.designed:
        assert d["value_s"] is not None
        assert abs(d["value_s"] - d["target_s"]) < 0.05, d
        limit = 3.0 if d["kind"] == "ttc" else 1.5
        assert d["value_s"] < limit
        listed = [c for c in sim.conflicts if c.kind == d["kind"]
                  and set(c.ids) == set(d["ids"])]
        assert listed and abs(listed[0].value_s - d["value_s"]) < 1e-9


def test_hard_brake_meets_its_expectation(sims):
    sim = sims["hard_brake"]
    for e in sim.scenario.expect:
        v = sim.conflict_value(e.kind, *e.ids)
        assert v is not None and v < e.below


@pytest.mark.parametrize("name", ["wrong_way", "hard_brake"])
def test_ttc_recomputed_from_frames_agrees(sims, name):
    sim = sims[name]
    ida, idb = (1, 2)
    stated = sim.conflict_value("ttc", ida, idb)
    when = next(c.t for c in sim.conflicts if c.kind == "ttc" and set(c.ids) == {ida, idb})
    brute = _brute_min_ttc(sim, ida, idb, when)
    assert stated is not None
    # Frames are every 1/30 s (the scenario value uses 1/60 s steps): within 0.05 s.
    assert abs(brute - stated) < 0.05


def test_pet_recomputed_from_frames_agrees(sims):
    sim = sims["red_light"]
    a, b = sim.tracks[1], sim.tracks[2]
    stated = sim.conflict_value("pet", 1, 2)
    # Crossing point of the two straight paths and each footprint's occupancy of it,
    # from 30 Hz frame samples by brute force.
    x = np.array([b.xy[0, 0], a.xy[-1, 1]])  # N-S path's x, E-W exit lane's y

    def occupied(tr):
        out = []
        for t in sim.frame_times():
            k = tr.index_at(float(t), sim.dt)
            if k is None:
                continue
            rel = x - tr.xy[k]
            u = np.array([np.cos(tr.heading[k]), np.sin(tr.heading[k])])
            if abs(rel @ u) <= tr.agent.length / 2 and abs(rel[0] * -u[1] + rel[1] * u[0]) \
                    <= tr.agent.width / 2:
                out.append(float(t))
        return out

    oa, ob = occupied(a), occupied(b)
    assert oa and ob
    brute = ob[0] - oa[-1]  # frame-quantised: within one frame of the exact value
    assert abs(brute - stated) < 1 / sim.fps + 1e-6


def test_deterministic_by_seed():
    sc = load_scenario("wrong_way").model_copy(update={"duration": 6.0})
    a, b, c = Simulation(sc, 4), Simulation(sc, 4), Simulation(sc, 5)
    ia, ta = a.render_at(3.0)
    ib, tb = b.render_at(3.0)
    ic, _ = c.render_at(3.0)
    np.testing.assert_array_equal(ia, ib)
    assert ta.to_dict() == tb.to_dict()
    assert not np.array_equal(ia, ic)


def test_without_conflicts_only_the_conflict_search_is_skipped():
    sc = load_scenario("hard_brake").model_copy(update={"duration": 12.0})
    full, bare = Simulation(sc, 2), Simulation(sc, 2, with_conflicts=False)
    assert full.conflicts and bare.conflicts == []
    assert full.tracks.keys() == bare.tracks.keys()
    for k in full.tracks:
        np.testing.assert_array_equal(full.tracks[k].xy, bare.tracks[k].xy)
    np.testing.assert_array_equal(full.render_at(6.0)[0], bare.render_at(6.0)[0])


def test_frames_and_truth_are_consistent():
    sc = load_scenario("highway").model_copy(update={"duration": 4.0})
    sim = Simulation(sc, 1)
    n = 0
    for t, img, truth in sim.frames(duration=1.0, start=2.0):
        assert img.shape == (720, 1280, 3) and img.dtype == np.uint8
        assert truth.t == pytest.approx(t)
        for u in truth.users:
            if u.box is None:
                continue
            x1, y1, x2, y2 = u.box
            assert 0 <= x1 < x2 <= 1280 and 0 <= y1 < y2 <= 720
            assert np.isfinite(u.latlon).all()
            if u.keypoints is not None:
                vis = u.visibility > 0
                kp = u.keypoints[vis]
                assert np.all((kp[:, 0] >= x1 - 1) & (kp[:, 0] <= x2 + 1))
                assert np.all((kp[:, 1] >= y1 - 1) & (kp[:, 1] <= y2 + 1))
        n += 1
    assert n == 30


def test_write_video_and_truth(tmp_path):
    import json

    import cv2

    sc = load_scenario("curve").model_copy(update={"duration": 1.0})
    info = Simulation(sc, 0).write(tmp_path, duration=0.5)
    assert info["frames"] == 15
    cap = cv2.VideoCapture(str(tmp_path / "video.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 15
    lines = (tmp_path / "truth.jsonl").read_text().splitlines()
    assert len(lines) == 15 and "objects" in json.loads(lines[0])
    meta = json.loads((tmp_path / "scenario.json").read_text())
    assert meta["camera"]["f"] == 950.0 and "conflicts" in meta


def test_truth_keypoints_land_on_features_with_sway_and_distortion():
    """With camera sway and k1 on, visible wheel/light keypoints from the truth sample
    wheel/light pixels of their own vehicle in the depth buffer (vehicles at least 40 px
    tall: below that a hub or a light is a pixel or two and rasterisation decides)."""
    from rsu.sim.meshes import Material

    sc = load_scenario("highway")
    sc = sc.model_copy(update={
        "duration": 26.0,
        "camera": sc.camera.model_copy(update={"k1": -4e-8}),
        "render": sc.render.model_copy(update={"sway_deg": 0.2}),
    })
    sim = Simulation(sc, 0)
    assert sim.scenario.render.sway_deg > 0 and sim.camera.k1 != 0
    want = {0: (Material.TYRE, Material.RIM), 4: (Material.HEADLIGHT,),
            6: (Material.TAILLIGHT,)}
    n = bad = 0
    for t in (5.0, 10.0, 15.0, 20.0, 25.0):
        _, truth, depth = sim.render_layers(t)
        assert truth.camera.R.tolist() != sim.camera.R.tolist()  # swayed
        mat, own = depth.material_map(), depth.owner_map()
        for u in truth.users:
            if u.visibility is None or u.box is None or u.box[3] - u.box[1] < 40:
                continue
            for j in np.nonzero(u.visibility == 2)[0]:
                codes = want[0 if j < 4 else 4 if j < 6 else 6] if j < 8 else None
                if codes is None:
                    continue
                x, y = np.floor(u.keypoints[j] + 0.5).astype(int)
                win_m = mat[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2]
                win_o = own[max(0, y - 1) : y + 2, max(0, x - 1) : x + 2]
                n += 1
                bad += not np.any(np.isin(win_m, codes) & (win_o == u.id))
    assert n >= 20
    assert bad <= 0.03 * n


def test_truth_without_keypoints_is_the_same_frame_and_truth_less_the_keypoints():
    sc = load_scenario("intersection").model_copy(update={"duration": 12.0})
    sim = Simulation(sc, 0)
    img, full = sim.render_at(10.0)
    img2, bare = sim.render_at(10.0, keypoints=False)
    np.testing.assert_array_equal(img, img2)
    vehicles = [u for u in full.users if u.cls != "pedestrian"]
    assert vehicles and all(u.keypoints is not None for u in vehicles)
    assert all(u.keypoints is None and u.visibility is None for u in bare.users)
    want = full.to_dict()
    got = bare.to_dict()
    for rec in want["objects"]:
        rec.pop("keypoints", None)
        rec.pop("visibility", None)
    for rec in got["objects"]:
        rec.pop("keypoints", None)
        rec.pop("visibility", None)
    assert got == want


def test_sim_source_frames_carry_truth_keypoints_only_when_asked():
    from rsu.sim_source import SimSource

    for asked in (False, True):
        src = SimSource("intersection", duration_s=0.1, start_s=10.0, truth_keypoints=asked)
        frame = next(iter(src))
        vehicles = [u for u in frame.truth.users if u.cls != "pedestrian"]
        assert vehicles
        assert all((u.keypoints is not None) == asked for u in vehicles)
