"""Fault: the camera is moved mid-stream (a bumped pole: tilt; a re-zoom: focal length), as
in the seed's field week. The self-calibrator must notice (the placement residuals and
size factors of new vehicles jump), drop the old camera's evidence, re-converge on the new
camera and publish it as a new version. The figure is how many vehicles that takes."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from calibration.selfcal import SelfCalibrator
from calibration.selfcal.synth import SynthConfig, generate_scene, synth_camera

SIZE = (1280, 720)


def run(f2: float, tilt2: float, seed: int, n_before: int = 60, n_after: int = 60) -> dict:
    cam_a = synth_camera(1100.0, 7.0, 16.0, 1.0, SIZE)
    cam_b = synth_camera(f2, 7.0, tilt2, 1.0, SIZE)
    cfg_a = SynthConfig(n_vehicles=n_before, frames_per_track=4)
    cfg_b = SynthConfig(n_vehicles=n_after, frames_per_track=4)
    obs_a = generate_scene(cam_a, cfg_a, seed=seed).observations
    t_off = max(o.t for o in obs_a) + 1.0
    obs_b = [
        replace(o, t=o.t + t_off, track_id=o.track_id + 10_000)
        for o in generate_scene(cam_b, cfg_b, seed=seed + 100).observations
    ]
    cal = SelfCalibrator(SIZE)
    last = None
    new_vehicles: set[int] = set()
    detected_after: int | None = None
    version_before = 0
    for o in obs_a + obs_b:
        if o.track_id >= 10_000:
            if not new_vehicles:
                version_before = cal.version
            new_vehicles.add(o.track_id)
        moved = cal.camera_moved
        cal.update(o)
        if cal.camera_moved > moved and detected_after is None:
            detected_after = len(new_vehicles)
        if o.track_id != last and cal.pending >= 20:  # refine as the service's worker does
            cal.refine()
        last = o.track_id
    est = cal.refine()
    assert est is not None
    return {
        "detected_after_vehicles": detected_after,
        "events": cal.moved_events,
        "version_before": version_before,
        "version": cal.version,
        "published": cal.published,
        "estimate": est,
    }


@pytest.mark.parametrize(
    ("f2", "tilt2", "label"),
    [(1100.0, 19.0, "tilt +3 deg"), (1265.0, 16.0, "f +15 %")],
)
def test_a_moved_camera_is_detected_and_reconverges(f2, tilt2, label) -> None:
    r = run(f2, tilt2, seed=1)
    # noticed within the first 15 vehicles after the move, and never before it
    assert r["detected_after_vehicles"] is not None, f"{label}: not detected"
    assert 1 <= r["detected_after_vehicles"] <= 15
    assert len(r["events"]) == 1
    # a new version for the new camera, close to the truth after 60 vehicles
    pub = r["published"]
    assert r["version"] > r["version_before"]
    assert pub.f == pytest.approx(f2, rel=0.02)
    assert math.degrees(pub.tilt) == pytest.approx(tilt2, abs=0.3)
    assert pub.height == pytest.approx(7.0, rel=0.02)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [2, 3, 4])
def test_no_false_alarm_on_a_steady_camera(seed) -> None:
    cam = synth_camera(800.0, 10.0, 25.0, -1.0, SIZE)
    scene = generate_scene(cam, SynthConfig(n_vehicles=150, frames_per_track=3), seed=seed)
    cal = SelfCalibrator(SIZE)
    last = None
    for o in scene.observations:
        cal.update(o)
        if o.track_id != last and cal.pending >= 20:
            cal.refine()
        last = o.track_id
    est = cal.refine()
    assert cal.camera_moved == 0
    assert est.f == pytest.approx(800.0, rel=0.02)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [5, 6])
def test_a_small_bump_is_detected_too(seed) -> None:
    r = run(1100.0, 17.0, seed=seed)  # tilt +1 deg
    assert r["detected_after_vehicles"] is not None and r["detected_after_vehicles"] <= 20
    assert math.degrees(r["published"].tilt) == pytest.approx(17.0, abs=0.3)
