"""Self-calibration from vehicles: observation parsing, synthesis, closed-form placement,
the joint fit, the running calibrator (convergence, versions, outliers, window) and the
acceptance tolerances of issue 2 on a few cameras (the full sweep is marked slow)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.selfcal import SelfCalConfig, SelfCalibrator, VehicleObservation
from calibration.selfcal.joint import FitSettings, WindowData, fit
from calibration.selfcal.model import ground_poses, place_template, procrustes_2d
from calibration.selfcal.synth import (
    SynthConfig,
    generate_scene,
    synth_camera,
    vehicle_to_world,
    visible_faces,
)
from calibration.templates import SHAPES, TEMPLATES

# Acceptance tolerances (issue 2, item 4).
F_TOL = 0.01
H_TOL = 0.01
ANGLE_TOL_DEG = 0.3


def _feed(cal: SelfCalibrator, observations: list[VehicleObservation]) -> None:
    for o in observations:
        cal.update(o)


def _check_accuracy(est, f, h, tilt, roll) -> None:
    assert abs(est.f / f - 1) <= F_TOL, f"f {est.f:.2f} vs {f}"
    assert abs(est.height / h - 1) <= H_TOL, f"height {est.height:.3f} vs {h}"
    assert abs(math.degrees(est.tilt) - tilt) <= ANGLE_TOL_DEG
    assert abs(math.degrees(est.roll) - roll) <= ANGLE_TOL_DEG


# --- observations -----------------------------------------------------------------------------
def test_observation_json_round_trip() -> None:
    kp = np.zeros((12, 3))
    kp[:5] = [[100.0 + i, 200.0 - i, 0.9] for i in range(5)]
    obs = VehicleObservation(1.5, 7, "car", kp)
    back = VehicleObservation.from_json(obs.to_json())
    assert back.track_id == 7 and back.cls == "car" and back.t == 1.5
    np.testing.assert_allclose(back.keypoints, kp)
    assert back.visible.sum() == 5


@pytest.mark.parametrize(
    ("doc", "fragment"),
    [
        ({"t": 0, "track_id": 1, "class": "car"}, "keypoints"),
        ({"t": 0, "track_id": 1.5, "class": "car", "keypoints": [[0, 0, 1]] * 12}, "track_id"),
        ({"t": 0, "track_id": 1, "class": "car", "keypoints": [[0, 0, 1]] * 11}, "(12, 3)"),
        ({"t": 0, "track_id": 1, "class": "car", "keypoints": [[0, 0, 2]] * 12}, "[0, 1]"),
        ({"t": "x", "track_id": 1, "class": "car", "keypoints": [[0, 0, 1]] * 12}, "t:"),
        ([1, 2], "object"),
    ],
)
def test_observation_rejects_bad_input(doc: object, fragment: str) -> None:
    with pytest.raises(CalibrationError, match=None) as exc:
        VehicleObservation.from_json(doc)
    assert fragment in str(exc.value)


# --- synthesis --------------------------------------------------------------------------------
def test_self_occlusion_of_a_vehicle_seen_from_its_left_front() -> None:
    kp = SHAPES["car"].keypoints()
    camera_v = np.array([-20.0, 25.0, 8.0])  # left of the car, ahead of it, above
    vis = visible_faces(kp, camera_v)
    # Left wheels visible, right wheels hidden by the body; both front lights and the left
    # back light visible, the right back light hidden; the roof corners visible from above.
    assert vis.tolist() == [
        True,
        False,
        True,
        False,
        True,
        True,
        True,
        False,
        True,
        True,
        True,
        True,
    ]


def test_noise_free_synthesis_reprojects_exactly_and_respects_the_image() -> None:
    cam = synth_camera(900.0, 8.0, 20.0, 1.0, (1280, 720))
    cfg = SynthConfig(n_vehicles=20, noise_px=0.0, outlier_rate=0.0, size_spread=0.0)
    scene = generate_scene(cam, cfg, seed=3)
    assert len({o.track_id for o in scene.observations}) == 20
    for obs, truth in zip(scene.observations, scene.truths, strict=True):
        vis = obs.visible
        assert vis.sum() >= cfg.min_visible
        np.testing.assert_allclose(obs.uv[vis], cam.project(truth.keypoints_w)[vis], atol=1e-9)
        assert np.all((obs.uv[vis] >= 0) & (obs.uv[vis] < [1280, 720]))
        dist = math.hypot(truth.x, truth.y)
        assert cfg.d_min <= dist <= cfg.d_max


def test_size_spread_scales_the_vehicles() -> None:
    cam = synth_camera(900.0, 8.0, 20.0, 0.0, (1280, 720))
    scene = generate_scene(cam, SynthConfig(n_vehicles=200, size_spread=0.04), seed=1)
    scales = np.array([t.scale[0] for t in scene.truths])
    assert 0.03 < scales.std() < 0.05
    assert abs(scales.mean() - 1) < 0.01


# --- closed-form placement ----------------------------------------------------------------
def test_procrustes_recovers_a_rigid_motion() -> None:
    rng = np.random.default_rng(0)
    model = rng.normal(size=(12, 2))
    yaw, t = 0.7, np.array([3.0, -2.0])
    c, s = math.cos(yaw), math.sin(yaw)
    world = model @ np.array([[c, -s], [s, c]]).T + t
    pose = procrustes_2d(model[None], world[None], np.ones((1, 12)))[0]
    np.testing.assert_allclose(pose, [3.0, -2.0, 0.7], atol=1e-12)


def test_ground_poses_place_noise_free_vehicles_exactly() -> None:
    f, h, tilt, roll = 800.0, 7.0, math.radians(18.0), math.radians(1.0)
    cam = synth_camera(f, h, 18.0, 1.0, (1280, 720))
    tmpl = TEMPLATES["suv"].keypoints
    poses = np.array([[2.0, 20.0, 0.3], [-4.0, 35.0, -2.5], [6.0, 12.0, 1.4]])
    pts = place_template(np.broadcast_to(tmpl, (3, 12, 3)), poses, np.ones(3))
    uv = np.stack([cam.project(p) for p in pts])
    got = ground_poses(
        uv, np.ones((3, 12)), np.broadcast_to(tmpl, (3, 12, 3)), f, h, tilt, roll, 640.0, 360.0
    )
    np.testing.assert_allclose(got, poses, atol=1e-9)


def test_vehicle_to_world_matches_place_template() -> None:
    kp = TEMPLATES["van"].keypoints
    a = vehicle_to_world(kp, 1.0, 2.0, 0.4)
    b = place_template(kp[None], np.array([[1.0, 2.0, 0.4]]), np.ones(1))[0]
    np.testing.assert_allclose(a, b, atol=1e-12)


# --- joint fit ----------------------------------------------------------------------------
def test_joint_fit_recovers_a_noise_free_camera_exactly() -> None:
    f, h, tilt, roll = 1000.0, 9.0, 22.0, -1.5
    cam = synth_camera(f, h, tilt, roll, (1280, 720))
    cfg = SynthConfig(n_vehicles=15, noise_px=0.0, outlier_rate=0.0, size_spread=0.0)
    scene = generate_scene(cam, cfg, seed=5)
    obs = scene.observations
    m = len(obs)
    tid = {t: i for i, t in enumerate(dict.fromkeys(o.track_id for o in obs))}
    data = WindowData(
        uv=np.stack([o.uv for o in obs]),
        weight=np.stack([o.keypoints[:, 2] for o in obs]),
        tmpl=np.stack([TEMPLATES[o.cls].keypoints for o in obs]),
        track=np.array([tid[o.track_id] for o in obs]),
        slot=np.zeros(m, dtype=np.int64),
        n_tracks=len(tid),
        cx=640.0,
        cy=360.0,
        r_ref=734.0,
    )
    start = np.array([f * 1.1, h * 0.9, math.radians(tilt + 2), 0.0])
    true_poses = np.array([[t.x, t.y, t.yaw] for t in scene.truths])
    poses0 = true_poses + np.array([0.5, -0.8, 0.05])
    res = fit(data, start, poses0, np.ones(len(tid)), FitSettings())
    assert res.converged
    np.testing.assert_allclose(res.glob[:2], [f, h], rtol=1e-6)
    np.testing.assert_allclose(np.degrees(res.glob[2:]), [tilt, roll], atol=1e-5)
    np.testing.assert_allclose(res.poses, true_poses, atol=1e-5)
    assert np.nanmax(res.residual_px) < 1e-5


# --- the running calibrator ---------------------------------------------------------------
@pytest.fixture(scope="module")
def hd_scene():
    cam = synth_camera(1100.0, 7.0, 16.0, 1.0, (1280, 720))
    return generate_scene(cam, SynthConfig(n_vehicles=100, frames_per_track=6), seed=11)


@pytest.fixture(scope="module")
def hd_calibrator(hd_scene):
    cal = SelfCalibrator((1280, 720), config=SelfCalConfig(max_obs_per_track=6))
    states = []
    seen: set[int] = set()
    for o in hd_scene.observations:
        if cal.update(o) and o.track_id not in seen:
            seen.add(o.track_id)
            if len(seen) in (5, 10, 20, 40, 70):
                est = cal.refine()
                states.append((len(seen), est, cal.version, cal.published))
    est = cal.refine()
    states.append((len(seen), est, cal.version, cal.published))
    return cal, states


def test_calibrator_meets_acceptance_on_a_720p_camera(hd_calibrator) -> None:
    cal, states = hd_calibrator
    est = states[-1][1]
    assert 97 <= est.n_vehicles <= 100
    _check_accuracy(est, 1100.0, 7.0, 16.0, 1.0)
    assert est.rmse_px < 2.5  # 1.5 px noise per coordinate → ≈ 2.1 px per point
    # Reported uncertainty is consistent with the error (within 3σ).
    assert abs(est.height - 7.0) < 3 * est.std[1]
    assert abs(est.f - 1100.0) < 3 * est.std[0]
    assert len(cal.history) == len(states)
    assert [h["n_vehicles"] for h in cal.history] == [s[0] for s in states]


def test_convergence_flag_turns_on_with_enough_vehicles(hd_calibrator) -> None:
    _, states = hd_calibrator
    first = next(s for s in states if s[1] is not None)
    assert first[1].converged is False  # 5 vehicles: uncertainty far too large
    assert states[-1][1].converged is True
    flags = [s[1].converged for s in states if s[1] is not None]
    assert flags.index(True) > 0


def test_versions_are_published_only_on_better_support(hd_calibrator) -> None:
    cal, states = hd_calibrator
    versions = [s[2] for s in states]
    assert versions == sorted(versions) and versions[-1] >= 2
    supports = {}
    for _, _, ver, pub in states:
        if pub is not None:
            supports[ver] = pub.support
    ordered = [supports[v] for v in sorted(supports)]
    for a, b in itertools.pairwise(ordered):
        assert b <= 0.9 * a
    # Refining again without new vehicles does not publish a new version.
    before = cal.version
    cal.refine()
    assert cal.version == before


def _published_versions(cal: SelfCalibrator, seq: list[tuple]) -> list[int]:
    """Offer the calibrator estimates (vehicles, f px, height m[, observations]) as its
    refinements would; the version after each."""
    from calibration.selfcal.calibrator import SelfCalEstimate

    out = []
    for n, f, h, *obs in seq:
        est = SelfCalEstimate(synth_camera(f, h, 16.0, 1.0, (320, 240)), f, h,
                              math.radians(16.0), math.radians(1.0), 0.0, np.eye(4) * 1e-4,
                              n, obs[0] if obs else 8 * n, 1.5, False, 5.0)
        cal.history.append(est.summary())
        cal._maybe_publish(est)
        out.append(cal.version)
    return out


def test_first_version_waits_for_estimates_that_agree() -> None:
    """The real clip video03: the first solves sat in the wrong branch of the f / tilt
    ambiguity (f 990 px, then 820) before settling near 480 px; published at once, their
    speeds were twice too high. The first version now waits for three consecutive
    estimates within 8 % that rest on a growing number of observations."""
    clip = [(6, 993.0, 8.85), (7, 918.0, 9.07), (10, 817.0, 8.83), (12, 510.0, 8.53),
            (12, 490.0, 8.45), (13, 482.0, 8.46), (16, 475.0, 8.41)]
    versions = _published_versions(SelfCalibrator((320, 240)), clip)
    assert versions == [0, 0, 0, 0, 0, 1, 1]
    strict = SelfCalibrator((320, 240), config=SelfCalConfig(publish_stable_rel=0.05))
    assert _published_versions(strict, clip) == [0, 0, 0, 0, 0, 0, 1]
    # two later runs of the clip, whose heights drift 5-6 % on 13-16 vehicles: at 5 %
    # neither was published by the end of the clip
    for late in ([(13, 444.0, 8.30), (16, 412.0, 8.09, 140), (16, 425.0, 7.87, 150)],
                 [(13, 510.0, 8.81), (15, 498.0, 8.74), (16, 495.0, 8.34, 140)]):
        assert _published_versions(SelfCalibrator((320, 240)), late)[-1] == 1
        assert _published_versions(SelfCalibrator(
            (320, 240), config=SelfCalConfig(publish_stable_rel=0.05)), late)[-1] == 0
    eager = SelfCalibrator((320, 240), config=SelfCalConfig(publish_stable=1))
    assert _published_versions(eager, clip)[0] == 1
    # agreeing estimates on nothing new (a refinement without observations) wait too...
    same = [(8, 500.0, 8.4)] * 4
    assert _published_versions(SelfCalibrator((320, 240)), same) == [0, 0, 0, 0]
    # ...but more observations of the same vehicles count (a run like the clip's)
    more = [(16, 464.0, 8.3, 120), (16, 412.0, 8.1, 126), (16, 421.0, 8.1, 131),
            (16, 425.0, 8.1, 137)]
    assert _published_versions(SelfCalibrator((320, 240)), more) == [0, 0, 0, 1]


def test_unknown_class_raises_and_sparse_observations_are_skipped() -> None:
    cal = SelfCalibrator((640, 480))
    kp = np.zeros((12, 3))
    kp[:, :2] = 100.0
    kp[:, 2] = 1.0
    with pytest.raises(CalibrationError, match="motorcycle"):
        cal.update(VehicleObservation(0.0, 1, "motorcycle", kp))
    kp[3:, 2] = 0.0
    assert cal.update(VehicleObservation(0.0, 1, "car", kp)) is False
    assert cal.estimate() is None  # nothing to calibrate from


def test_wants_says_which_tracks_the_calibrator_still_takes() -> None:
    cal = SelfCalibrator((640, 480), config=SelfCalConfig(max_obs_per_track=3))
    kp = np.zeros((12, 3))
    kp[:, :2] = np.linspace(100, 300, 24).reshape(12, 2)
    kp[:, 2] = 1.0
    kept = []
    for k in range(5):
        assert cal.wants(7) == (k < 3)
        kept.append(cal.update(VehicleObservation(k * 1.0, 7, "car", kp)))
    assert kept == [True, True, True, False, False]
    assert cal.wants(8)  # a vehicle never seen
    cal._forget(set())  # what a moved camera does: the old vehicles are dropped...
    assert cal.wants(7)  # ...and taken again
    assert cal.update(VehicleObservation(6.0, 7, "car", kp))


def test_outliers_are_rejected() -> None:
    f, h, tilt, roll = 900.0, 8.0, 20.0, 2.0
    cam = synth_camera(f, h, tilt, roll, (1280, 720))
    cfg = SynthConfig(n_vehicles=100, frames_per_track=4, outlier_rate=0.10)
    scene = generate_scene(cam, cfg, seed=21)
    cal = SelfCalibrator((1280, 720), config=SelfCalConfig(max_obs_per_track=4))
    for k, o in enumerate(scene.observations):
        cal.update(o)
        if k == 40:
            cal.refine()
    est = cal.refine()
    _check_accuracy(est, f, h, tilt, roll)
    # With 10 % outliers the inlier RMSE stays at the noise level (they were rejected).
    assert est.rmse_px < 2.5


def test_sliding_window_marginalises_old_vehicles() -> None:
    f, h, tilt, roll = 900.0, 8.0, 20.0, 2.0
    cam = synth_camera(f, h, tilt, roll, (1280, 720))
    scene = generate_scene(cam, SynthConfig(n_vehicles=100, frames_per_track=3), seed=4)
    cal = SelfCalibrator((1280, 720), config=SelfCalConfig(max_tracks=30, max_obs_per_track=3))
    seen: set[int] = set()
    for o in scene.observations:
        if cal.update(o) and o.track_id not in seen:
            seen.add(o.track_id)
            if len(seen) % 10 == 0:
                cal.refine()
    est = cal.refine()
    live = sum(1 for tr in cal._tracks.values() if any(ob.active for ob in tr.obs))
    assert live <= 30 + 10  # the window, plus vehicles since the last refinement
    # Marginalised vehicles still count (a vehicle whose keypoints are all rejected does
    # not).
    assert 97 <= est.n_vehicles <= 100
    assert est.n_vehicles > live
    _check_accuracy(est, f, h, tilt, roll)


# --- acceptance: cameras 5-12 m high, 10-30° tilt, 640×480 to 1920×1080 ---------------------
ACCEPTANCE_CAMERAS = [
    # The source report's Table 5-5 camera (image size assumed 640×480).
    pytest.param(371.0, 11.80, 28.2, 1.9, (640, 480), 0, id="seed-table-5-5"),
    pytest.param(1400.0, 5.0, 30.0, -1.0, (1920, 1080), 2, id="5m-30deg-1080p"),
]
SLOW_CAMERAS = [
    pytest.param(520.0, 5.0, 10.0, 0.0, (640, 480), 1, id="5m-10deg-vga"),
    pytest.param(2000.0, 12.0, 10.0, 1.5, (1920, 1080), 3, id="12m-10deg-1080p"),
    pytest.param(900.0, 8.0, 20.0, 2.0, (1280, 720), 4, id="8m-20deg-720p"),
    pytest.param(600.0, 12.0, 30.0, -1.5, (640, 480), 5, id="12m-30deg-vga"),
]


def _acceptance(f, h, tilt, roll, size, seed) -> None:
    cam = synth_camera(f, h, tilt, roll, size)
    scene = generate_scene(cam, SynthConfig(n_vehicles=100, frames_per_track=6), seed=seed)
    cal = SelfCalibrator(size, config=SelfCalConfig(max_obs_per_track=6))
    for k, o in enumerate(scene.observations):
        cal.update(o)
        if k == 60:
            cal.refine()
    est = cal.refine()
    assert est.n_vehicles >= 97
    _check_accuracy(est, f, h, tilt, roll)


@pytest.mark.parametrize(("f", "h", "tilt", "roll", "size", "seed"), ACCEPTANCE_CAMERAS)
def test_acceptance(f, h, tilt, roll, size, seed) -> None:
    _acceptance(f, h, tilt, roll, size, seed)


@pytest.mark.slow
@pytest.mark.parametrize(("f", "h", "tilt", "roll", "size", "seed"), SLOW_CAMERAS)
def test_acceptance_sweep(f, h, tilt, roll, size, seed) -> None:
    _acceptance(f, h, tilt, roll, size, seed)


def test_estimate_k1_keeps_accuracy_on_a_distorted_camera() -> None:
    f, h, tilt, roll, k1 = 900.0, 8.0, 20.0, 1.0, -8e-8
    cam = synth_camera(f, h, tilt, roll, (1280, 720), k1=k1)
    scene = generate_scene(cam, SynthConfig(n_vehicles=100, frames_per_track=4), seed=8)
    cal = SelfCalibrator((1280, 720), config=SelfCalConfig(estimate_k1=True, max_obs_per_track=4))
    _feed(cal, scene.observations)
    est = cal.estimate()
    _check_accuracy(est, f, h, tilt, roll)
    assert abs(est.k1 - k1) < 0.25 * abs(k1)


# --- solver internals ---------------------------------------------------------------------
def _track_window(seed: int = 9, loss_free: bool = True, size_spread: float = 0.04):
    from calibration.selfcal.joint import _Problem

    cam = synth_camera(900.0, 8.0, 20.0, 1.0, (1280, 720))
    cfg = SynthConfig(
        n_vehicles=6,
        frames_per_track=4,
        noise_px=0.0,
        outlier_rate=0.0,
        size_spread=size_spread,
    )
    scene = generate_scene(cam, cfg, seed=seed)
    obs = scene.observations
    tid = {t: i for i, t in enumerate(dict.fromkeys(o.track_id for o in obs))}
    slot = np.zeros(len(obs), dtype=np.int64)
    count: dict[int, int] = {}
    for i, o in enumerate(obs):
        slot[i] = count.get(o.track_id, 0)
        count[o.track_id] = slot[i] + 1
    data = WindowData(
        uv=np.stack([o.uv for o in obs]),
        weight=np.stack([o.keypoints[:, 2] for o in obs]),
        tmpl=np.stack([TEMPLATES[o.cls].keypoints for o in obs]),
        track=np.array([tid[o.track_id] for o in obs]),
        slot=slot,
        n_tracks=len(tid),
        cx=640.0,
        cy=360.0,
        r_ref=734.0,
        t=np.array([o.t for o in obs]),
    )
    settings = FitSettings(loss="linear" if loss_free else "soft_l1")
    return scene, data, settings, _Problem(data, settings, None)


def test_motion_terms_vanish_for_constant_velocity_and_penalise_jumps() -> None:
    scene, _, _, prob = _track_window()
    assert len(prob.acc_idx) > 0 and len(prob.yaw_idx) > 0
    poses = np.array([[t.x, t.y, t.yaw] for t in scene.truths])
    acc, yaw = prob.motion_residuals(poses)
    np.testing.assert_allclose(acc, 0.0, atol=1e-9)
    np.testing.assert_allclose(yaw, 0.0, atol=1e-9)
    bumped = poses.copy()
    bumped[prob.acc_idx[0, 1], 0] += 1.0
    acc, _ = prob.motion_residuals(bumped)
    assert np.abs(acc).max() > 1.0


def test_normal_equations_match_the_numerical_gradient_of_the_cost() -> None:
    scene, data, _, prob = _track_window()
    rng = np.random.default_rng(1)
    glob = np.array([900.0 * 1.02, 8.0 * 0.97, math.radians(21.0), math.radians(0.5)])
    poses = np.array([[t.x, t.y, t.yaw] for t in scene.truths])
    poses = poses + rng.normal(scale=[0.3, 0.3, 0.02], size=poses.shape)
    scales = 1.0 + rng.normal(scale=0.03, size=data.n_tracks)
    _, bg, _, _, bl, _ = prob.normal_blocks(glob, poses, scales)
    for k in range(4):
        h = 1e-6 * max(1.0, abs(glob[k]))
        gp, gm = glob.copy(), glob.copy()
        gp[k] += h
        gm[k] -= h
        num = (prob.cost(gp, poses, scales) - prob.cost(gm, poses, scales)) / (2 * h)
        assert num == pytest.approx(bg[k], rel=1e-5, abs=1e-6)
    locals_ = prob.to_block(poses, scales)
    for t in range(data.n_tracks):
        for c in (0, 2, prob.D - 1):  # an x, a yaw and the scale entry
            if c != prob.D - 1 and not np.any((data.track == t) & (data.slot == c // 3)):
                continue
            bp, bm = locals_.copy(), locals_.copy()
            bp[t, c] += 1e-6
            bm[t, c] -= 1e-6
            pp, sp = prob.from_block(bp)
            pm, sm = prob.from_block(bm)
            num = (prob.cost(glob, pp, sp) - prob.cost(glob, pm, sm)) / 2e-6
            assert num == pytest.approx(bl[t, c], rel=1e-5, abs=1e-5)


def test_joint_fit_on_noise_free_tracks_is_exact() -> None:
    scene, data, settings, _ = _track_window(loss_free=False, size_spread=0.0)
    true_poses = np.array([[t.x, t.y, t.yaw] for t in scene.truths])
    start = np.array([950.0, 7.5, math.radians(22.0), 0.0])
    res = fit(data, start, true_poses + 0.3, np.ones(data.n_tracks), settings)
    assert res.converged
    np.testing.assert_allclose(res.glob[:2], [900.0, 8.0], rtol=1e-6)
    np.testing.assert_allclose(np.degrees(res.glob[2:]), [20.0, 1.0], atol=1e-5)
    np.testing.assert_allclose(res.poses, true_poses, atol=1e-5)
    np.testing.assert_allclose(res.scales, 1.0, atol=1e-6)
    assert np.nanmax(res.residual_px) < 1e-4


def test_identity_switches_do_not_bend_the_camera_through_the_motion_terms() -> None:
    """Half of the tracks swap identities half-way (a tracker in a queue): with quadratic
    motion terms the impossible jumps pull the height 3.5 % off; robust ones hold it."""
    import dataclasses

    cam = synth_camera(1100.0, 7.0, 16.0, 1.0, (1280, 720))
    obs = generate_scene(cam, SynthConfig(n_vehicles=60, frames_per_track=6), seed=5).observations
    ids = sorted({o.track_id for o in obs})
    mid = {tid: np.median([o.t for o in obs if o.track_id == tid]) for tid in ids}
    swap = {a: b for a, b in zip(ids[0::2], ids[1::2], strict=False)}
    swap.update({b: a for a, b in list(swap.items())})
    switched = [dataclasses.replace(o, track_id=swap.get(o.track_id, o.track_id))
                if o.t > mid[o.track_id] else o for o in obs]
    err = {}
    for loss in ("cauchy", "linear"):
        cal = SelfCalibrator((1280, 720),
                             config=SelfCalConfig(max_obs_per_track=6, motion_loss=loss))
        _feed(cal, switched)
        est = cal.refine()
        err[loss] = abs(est.height / 7.0 - 1)
    assert err["cauchy"] < 0.015 and err["linear"] > 2 * err["cauchy"], err


def test_size_proportional_keypoint_noise_weights_near_vehicles_down() -> None:
    cam = synth_camera(1100.0, 7.0, 16.0, 1.0, (1280, 720))
    obs = generate_scene(cam, SynthConfig(n_vehicles=3, frames_per_track=1), seed=2).observations
    plain = SelfCalibrator((1280, 720))
    scaled = SelfCalibrator((1280, 720), config=SelfCalConfig(sigma_fraction=0.05))
    sigmas = []
    for o in obs:
        assert plain.update(o) and scaled.update(o)
        a, b = plain._tracks[o.track_id].obs[-1], scaled._tracks[o.track_id].obs[-1]
        uv = o.uv[o.visible]
        sigma = max(1.5, 0.05 * float(np.hypot(*(uv.max(axis=0) - uv.min(axis=0)))))
        assert b.sigma == pytest.approx(sigma) and a.sigma == pytest.approx(1.5)
        np.testing.assert_allclose(b.weight, a.weight * (1.5 / sigma) ** 2)
        sigmas.append(sigma)
    assert max(sigmas) > 2.0  # a vehicle big enough for the fraction to matter
