"""The edge pipeline on simulated frames, with truth-fed detector and keypoints.

The networks are replaced by stand-ins that return the simulator's boxes and keypoints
(with pixel noise), so these tests check everything downstream of them — tracking,
self-calibration, localisation, ground filters, safety and messages — against known
answers. The networks' own accuracy is scored in their benchmarks and the demo.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.templates import VEHICLE_CLASSES
from keypoints.result import Keypoints
from rsu.config import validate_config
from rsu.detections import Detections, box_iou, class_id
from rsu.errors import ConfigError
from rsu.evaluate import Scorer, scene_xy
from rsu.localize import box_ground_points
from rsu.pipeline import EdgePipeline, TrackInfo
from rsu.sources import Frame
from tests.rsu.test_localize import body_boxes

TS0 = 1_797_000_000.0


class TruthDetector:
    """Returns the true boxes of the vehicles in view (set ``truth`` before each frame)."""

    name = "truth"

    def __init__(self) -> None:
        self.truth = None

    def detect(self, image):
        users = [u for u in self.truth.users if u.box is not None]
        if not users:
            return Detections(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int))
        return Detections(np.array([u.box for u in users]), np.full(len(users), 0.9),
                          np.array([class_id(u.cls) for u in users]))


class TruthKeypoints:
    """Returns the true keypoints (visible ones, with Gaussian noise) of the boxed users."""

    def __init__(self, detector: TruthDetector, noise_px: float, seed: int = 0) -> None:
        self.det = detector
        self.noise = noise_px
        self.rng = np.random.default_rng(seed)

    def predict(self, image, boxes):
        users = [u for u in self.det.truth.users if u.box is not None and u.keypoints is not None]
        b = np.asarray(boxes, float).reshape(-1, 4)
        iou = box_iou(b, np.array([u.box for u in users]))
        xy, score, cls = [], [], []
        for row in range(len(b)):
            u = users[int(np.argmax(iou[row]))]
            vis = np.asarray(u.visibility) == 2
            xy.append(np.asarray(u.keypoints) + self.rng.normal(0, self.noise, (12, 2)))
            score.append(np.where(vis, 0.95, 0.05))
            cls.append(VEHICLE_CLASSES.index(u.cls) if u.cls in VEHICLE_CLASSES else 0)
        n = len(b)
        return Keypoints(np.array(xy, np.float32), np.array(score, np.float32),
                         np.array(score) > 0.5, np.array(cls), np.ones(n, np.float32),
                         b.astype(np.float32))


def run_sim(scenario: str, config: dict, seconds: float, step: int, noise_px: float,
            start: float = 15.0):
    from rsu.sim.scenario import load_scenario
    from rsu.sim.simulation import Simulation

    sc = load_scenario(scenario)
    sc = sc.model_copy(update={"duration": start + seconds})
    sim = Simulation(sc, seed=0)
    det = TruthDetector()
    kp = TruthKeypoints(det, noise_px)
    geo = {"lat": sc.camera.lat, "lon": sc.camera.lon, "azimuth_deg": sc.camera.azimuth_deg}
    cfg = validate_config({"zenoh": {"enabled": False}, "geo": geo, **config}, "test")
    pipe = EdgePipeline(cfg, image_size=sim.size, detector=det, keypoints=kp)
    scorer = Scorer(sim.camera, conflicts=list(sim.conflicts))
    results = []
    times = sim.frame_times(seconds, start=start)[::step]
    for k, t in enumerate(times):
        img, truth = sim.render_at(float(t))
        det.truth = truth
        res = pipe.process(Frame(img, TS0 + float(t), k, truth))
        scorer.add(res)
        results.append(res)
    return sim, pipe, scorer, results


def fixed_camera(sim_camera) -> dict:
    pose = sim_camera.pose()
    return {"calibration": {"mode": "fixed", "fixed": {
        "f_px": sim_camera.f, "height_m": pose.height, "tilt_deg": math.degrees(pose.tilt),
        "roll_deg": math.degrees(pose.roll), "cx": sim_camera.cx, "cy": sim_camera.cy}}}


def keypointless_pipeline(cam, detector, tracking: dict) -> EdgePipeline:
    """A 640x480 pipeline on the fixed camera ``cam`` with ``detector``, no keypoint
    network (box fixes only), no Zenoh, and the given ``tracking`` settings."""
    cfg = validate_config({
        **fixed_camera(cam), "zenoh": {"enabled": False}, "keypoints": {"enabled": False},
        "tracking": tracking}, "test")
    return EdgePipeline(cfg, image_size=(640, 480), detector=detector)


@pytest.fixture(scope="module")
def highway_fixed():
    from rsu.sim.scenario import load_scenario

    cam = load_scenario("highway").camera.camera()
    return run_sim("highway", fixed_camera(cam), seconds=6.0, step=3, noise_px=1.0)


def test_localisation_and_speed_with_known_camera(highway_fixed) -> None:
    sim, _pipe, scorer, _results = highway_fixed
    s = scorer.summary(sim.camera)
    assert s["f_error_pct"] == pytest.approx(0.0, abs=1e-9)
    assert s["position_samples"] > 100
    # 1 px keypoint noise at 10-60 m: the template fit is good to a few decimetres.
    assert s["position_rmse_m"] < 0.5, s
    assert s["speed_samples"] > 50
    assert s["speed_mae_kmh"] < 3.0, s


def test_messages_are_contract_shaped(highway_fixed) -> None:
    _, _, _, results = highway_fixed
    last = results[-1].objects
    assert last.calibrated is True and last.calib_version == 1
    moving = [o for o in last.objects if o.speed_mps and o.speed_mps > 5]
    assert moving, "no moving objects reported"
    sim = highway_fixed[0]
    users = results[-1].frame.truth.users
    truth_xy = scene_xy(sim.camera, np.array([u.xy for u in users]))
    for o in moving:
        near = users[int(np.argmin(np.hypot(*(truth_xy - [o.x_m, o.y_m]).T)))]
        # heading as a compass bearing, as the simulator's truth states it
        diff = (o.heading_deg - near.heading_deg + 180.0) % 360.0 - 180.0
        assert abs(diff) < 5.0, (o, near.heading_deg)
        assert o.x_m is not None and o.heading_deg is not None
        assert 0.0 <= o.heading_deg < 360.0
        assert o.length_m and 3.0 < o.length_m < 15.0
        assert o.lat is not None  # the configured pole position gives a geo-reference
    seqs = [r.objects.seq for r in results]
    assert seqs == list(range(len(results)))


@pytest.mark.slow
def test_self_calibration_from_zero_on_simulated_traffic() -> None:
    _sim, pipe, scorer, results = run_sim(
        "highway", {"calibration": {"refine_every_s": 0.5, "observe_every_s": 0.3, "inline": True}},
        seconds=30.0, step=3, noise_px=1.5)
    assert not results[0].objects.calibrated  # nothing known at the start
    pipe.selfcal.drain(60.0)
    cam = pipe.camera.get()[0]
    assert cam is not None, "no camera after 30 s of traffic"
    err = scorer.calibration_errors(cam)
    # The demo goal is 2 % after 60 s; 30 s of one highway gets within 3 %.
    assert abs(err["f_error_pct"]) < 3.0, err
    assert abs(err["height_error_pct"]) < 3.0, err
    assert abs(err["tilt_error_deg"]) < 0.5, err
    pipe.close()


def test_track_thresholds_come_from_config_then_detector() -> None:
    from rsu.pipeline import _track_thresholds

    class Net:
        def __init__(self) -> None:
            self.track_thresholds = {"high_threshold": 0.3, "low_threshold": 0.1,
                                     "new_track_threshold": 0.35, "fuse_score": False}

    class Wrapper:  # like RoiFiltered / MotionGated
        detector = Net()

    cfg = validate_config({"tracking": {"high_threshold": 0.4}}, "test").tracking
    assert _track_thresholds(Wrapper(), cfg) == {
        "high_threshold": 0.4, "low_threshold": 0.1, "new_track_threshold": 0.35,
        "fuse_score": False}
    assert _track_thresholds(object(), validate_config({}, "test").tracking) == {}


class RecordingKeypoints(TruthKeypoints):
    """TruthKeypoints that records the boxes of every call."""

    def __init__(self, detector, noise_px: float) -> None:
        super().__init__(detector, noise_px)
        self.calls: list[np.ndarray] = []

    def predict(self, image, boxes):
        self.calls.append(np.asarray(boxes, float).reshape(-1, 4).copy())
        return super().predict(image, boxes)


class LooseDetector(TruthDetector):
    """True boxes grown by 40 % about their centre (a loose detector)."""

    def detect(self, image):
        d = super().detect(image)
        c = (d.xyxy[:, :2] + d.xyxy[:, 2:]) / 2
        half = (d.xyxy[:, 2:] - d.xyxy[:, :2]) * 0.7
        return Detections(np.column_stack([c - half, c + half]), d.confidence, d.class_id)


def _run_recorded(config: dict, detector: TruthDetector, frames: int = 12):
    from rsu.sim.scenario import load_scenario
    from rsu.sim.simulation import Simulation

    sim = Simulation(load_scenario("highway"), seed=0)
    kp = RecordingKeypoints(detector, 0.5)
    cfg = validate_config({"zenoh": {"enabled": False}, **fixed_camera(sim.camera), **config},
                          "test")
    pipe = EdgePipeline(cfg, image_size=sim.size, detector=detector, keypoints=kp)
    truths, results = [], []
    for k, t in enumerate(sim.frame_times(frames / sim.fps, start=20.0)):
        img, truth = sim.render_at(float(t))
        detector.truth = truth
        truths.append(truth)
        results.append(pipe.process(Frame(img, TS0 + float(t), k, truth)))
    pipe.close()
    return kp.calls, truths, results, pipe


@pytest.mark.parametrize("passes", [1, 2])
def test_keypoint_passes_recrop_on_the_box_the_keypoints_imply(passes) -> None:
    calls, truths, _, _ = _run_recorded(
        {"keypoints": {"refine": "all", "refine_passes": passes}}, LooseDetector())
    assert len(calls) == (1 + passes) * len(truths)  # the detector's crop, then re-crops
    true_boxes = np.array([u.box for u in truths[-1].users
                           if u.box is not None and u.keypoints is not None])
    first, last = calls[-1 - passes], calls[-1]
    # the loose first crop overlaps its vehicle's true box by ~0.5; the re-crops closely
    iou1 = box_iou(first, true_boxes).max(axis=1)
    iou2 = box_iou(last, true_boxes).max(axis=1)
    assert np.median(iou1) < 0.6 and np.median(iou2) > 0.8, (iou1, iou2)
    calls0, truths0, _, _ = _run_recorded({"keypoints": {"refine": "off"}}, LooseDetector())
    assert len(calls0) == len(truths0)
    # the default refines only vehicles due to feed the self-calibration: none with a fixed
    # camera
    calls_d, truths_d, _, _ = _run_recorded({}, LooseDetector())
    assert len(calls_d) == len(truths_d)


def test_keypoint_budget_bounds_each_call_and_serves_every_vehicle() -> None:
    calls, _, results, pipe = _run_recorded(
        {"keypoints": {"max_per_frame": 2, "refine": "off"}}, TruthDetector(), frames=30)
    assert max(len(c) for c in calls) == 2
    last = results[-1]
    side = np.max(last.detections.xyxy[:, 2:] - last.detections.xyxy[:, :2], axis=1)
    eligible = side >= pipe.config.keypoints.min_box_px  # smaller ones never get keypoints
    n = int(np.count_nonzero(eligible))
    assert n > 4  # the budget bites
    # Oldest first: no vehicle in view waits longer than its turn, ceil(n / 2) frames.
    dt = 1.0 / 30.0
    for tid in last.detections.tracker_id[eligible]:
        info = pipe.tracks[int(tid)]
        if last.frame.ts - info.first_t > 10 * dt:
            assert last.frame.ts - info.last_kp_t <= (math.ceil(n / 2) + 0.5) * dt, tid
    # Vehicles between their keypoint frames coast on the filter: still reported on ground.
    localised = [sum(s is not None for s in r.states) / max(len(r.states), 1)
                 for r in results[10:]]
    assert np.mean(localised) > 0.9, localised


class GenericDetector(TruthDetector):
    """True boxes, class-agnostic ("vehicle"), as the CenterNet reports them."""

    def detect(self, image):
        d = super().detect(image)
        veh = np.isin(d.class_id, [class_id(c) for c in VEHICLE_CLASSES])
        cid = np.where(veh, class_id("vehicle"), d.class_id)
        return Detections(d.xyxy, d.confidence, cid)


class UnsureKeypoints(TruthKeypoints):
    """True keypoints with a fixed class score (the network's class confidence)."""

    def __init__(self, detector, class_score: float) -> None:
        super().__init__(detector, 0.5)
        self.class_score = class_score

    def predict(self, image, boxes):
        k = super().predict(image, boxes)
        return Keypoints(k.xy, k.score, k.visible, k.class_id,
                         np.full(len(k), self.class_score, np.float32), k.box)


class CarSayingKeypoints(TruthKeypoints):
    """True keypoints, but a class head that calls every vehicle a car (probability 0.8)."""

    def predict(self, image, boxes):
        k = super().predict(image, boxes)
        return Keypoints(k.xy, k.score, k.visible, np.full(len(k), VEHICLE_CLASSES.index("car")),
                         np.full(len(k), 0.8, np.float32), k.box)


def test_shape_evidence_joins_the_class_votes_but_cannot_outgrow_them() -> None:
    info = TrackInfo(motion=None, first_t=0.0, last_t=0.0)
    for _ in range(10):
        info.vote("car", 0.8)
    assert info.voted_class() == "car"
    # a far bus the class head calls a car: its keypoints fit the bus template, not the car
    bus = TrackInfo(motion=None, first_t=0.0, last_t=0.0, class_votes=dict(info.class_votes),
                    n_votes=info.n_votes)
    for _ in range(2):
        bus.add_fit_check({"car": -6.0, "suv": -6.0, "bus": 0.0, "truck": -3.0})
    assert bus.voted_class() == "bus"
    # many checks each slightly for an SUV count as two: the votes' 0.8 for a car stand
    suv = TrackInfo(motion=None, first_t=0.0, last_t=0.0, class_votes=dict(info.class_votes),
                    n_votes=info.n_votes)
    for _ in range(20):
        suv.add_fit_check({"car": -1.5, "suv": 0.0})
    assert suv.voted_class() == "car"
    # votes split three ways and fits that cannot tell the classes apart: no class yet
    even = TrackInfo(motion=None, first_t=0.0, last_t=0.0,
                     class_votes={"car": 4.0, "suv": 4.0, "van": 2.0}, n_votes=10)
    even.add_fit_check({"car": 0.0, "suv": 0.0, "van": 0.0})
    assert even.voted_class() is None


@pytest.mark.parametrize("from_fit", [True, False])
def test_template_fits_correct_a_class_head_that_calls_everything_a_car(from_fit) -> None:
    """30 s into the simulated intersection, 6 s at 10 fps, fixed true camera, true boxes
    without classes and true keypoints whose class head says "car" (0.8) for every
    vehicle: the fits' shape evidence makes the other classes, vans, pickups, trucks."""
    from rsu.sim.scenario import load_scenario
    from rsu.sim.simulation import Simulation

    sc = load_scenario("intersection")
    sim = Simulation(sc.model_copy(update={"duration": 21.0}), seed=0)
    det = GenericDetector()
    cfg = validate_config({"zenoh": {"enabled": False}, **fixed_camera(sim.camera),
                           "keypoints": {"class_from_fit": from_fit}}, "test")
    pipe = EdgePipeline(cfg, image_size=sim.size, detector=det,
                        keypoints=CarSayingKeypoints(det, 1.0))
    scorer = Scorer(sim.camera)
    for k, t in enumerate(sim.frame_times(6.0, start=15.0)[::3]):
        img, truth = sim.render_at(float(t))
        det.truth = truth
        scorer.add(pipe.process(Frame(img, TS0 + float(t), k, truth)))
    pipe.close()
    acc = scorer.summary(None)["class_accuracy"]
    # without the fits every vehicle is a car (cars and pedestrians are 53 % of the users)
    assert (acc >= 0.70) if from_fit else (0.45 <= acc <= 0.60), acc


def test_a_far_bus_whose_car_fit_is_rejected_still_gets_its_class_checked() -> None:
    """The simulated intersection's bus standing broadside at the far stop line (traffic
    seed 0, 12-16 s, box 270 × 65 px at 51 m), true boxes without classes, true keypoints
    and a class head that says "car": the car template's fit of its keypoints is rejected,
    so its position falls back to the box, and the class checks used to run only on kept
    fits: the bus stayed a car (a 4.9-m car in the safety stage) for the 37 s it stood
    there. Checked on every fit tried, the bus template's fit names it."""
    from rsu.sim.scenario import load_scenario
    from rsu.sim.simulation import Simulation

    sc = load_scenario("intersection")
    sim = Simulation(sc.model_copy(update={"duration": 60.0}), seed=0)
    det = GenericDetector()
    cfg = validate_config({"zenoh": {"enabled": False}, **fixed_camera(sim.camera)}, "test")
    pipe = EdgePipeline(cfg, image_size=sim.size, detector=det,
                        keypoints=CarSayingKeypoints(det, 1.0))
    for k, t in enumerate(sim.frame_times(4.0, start=12.0)[::3]):
        img, truth = sim.render_at(float(t))
        det.truth = truth
        result = pipe.process(Frame(img, TS0 + float(t), k, truth))
    pipe.close()
    users = [u for u in truth.users if u.box is not None]
    buses = [u for u in users if u.cls == "bus"]
    assert len(buses) == 1 and buses[0].box[2] - buses[0].box[0] > 200  # the scene as said
    iou = box_iou(np.asarray(result.detections.xyxy, float), np.array([buses[0].box]))[:, 0]
    row = int(np.argmax(iou))
    assert iou[row] > 0.9
    assert result.classes[row] == "bus"


def test_a_rejected_fit_counts_as_class_evidence_only_where_some_template_fits() -> None:
    """A bus's keypoints (its own fit rejected) give shape evidence for the bus; keypoints
    that no template explains (a motion blob over two queued cars: with the class checks
    on all fits the default motion detector's positions went 2.70 → 2.92 m on the
    simulated intersection, seed 0, a merged blob fitted best as a bus) give none, unless
    the fit of the track's own class was kept."""
    from calibration.camera import Camera
    from calibration.templates import SHAPES
    from rsu.localize import _rot, class_fits

    cam = Camera.from_pose(1000.0, 8.0, math.radians(18), math.radians(1), cx=640, cy=360)
    pipe = EdgePipeline(validate_config({"zenoh": {"enabled": False}, **fixed_camera(cam)},
                                        "test"), image_size=(1280, 720))
    kp = SHAPES["bus"].keypoints()
    rot = _rot(np.array([0.3]))[0]
    origin = np.array([1.0, 40.0]) - rot @ np.array([0.0, (kp[4, 1] + kp[6, 1]) / 2])
    bus = cam.project(np.column_stack([kp[:, :2] @ rot.T + origin, kp[:, 2]]))
    lo, hi = bus.min(axis=0), bus.max(axis=0)
    junk = np.random.default_rng(3).uniform(lo, hi, (12, 2))  # inside the same box
    kp_xy = np.stack([bus, junk, junk])
    boxes = np.tile(np.r_[lo, hi], (3, 1))
    tids = np.array([1, 2, 3])
    for t in tids:
        pipe._track(int(t), 0.0)
    cands = ["car", "suv", "van", "pickup", "bus", "truck"]
    cost, kept = class_fits(cam, kp_xy, np.ones((3, 12)), boxes, cands)
    pipe._record_class_checks(1.0, tids, cands, cost, kept, np.array([False, False, True]))
    pipe.close()
    bus_info, junk_info, kept_info = (pipe.tracks[int(t)] for t in tids)
    assert bus_info.n_fit_checks == 1
    assert max(bus_info.fit_ll, key=bus_info.fit_ll.get) == "bus"
    assert junk_info.n_fit_checks == 0  # no template explains it, its own fit rejected
    assert kept_info.n_fit_checks == 1  # the same keypoints, its own fit kept: as before


def _observations_fed(config: dict, detector, keypoints=None, frames: int = 24) -> int:
    """Observations the pipeline submits to the self-calibrator over ``frames`` frames."""
    from rsu.sim.scenario import load_scenario
    from rsu.sim.simulation import Simulation

    sim = Simulation(load_scenario("highway"), seed=0)
    kp = keypoints or TruthKeypoints(detector, 0.5)
    pipe = EdgePipeline(validate_config({"zenoh": {"enabled": False}, **config}, "test"),
                        image_size=sim.size, detector=detector, keypoints=kp)
    fed = []
    pipe.selfcal.submit = fed.append  # count, without running the solver
    for k, t in enumerate(sim.frame_times(frames / sim.fps, start=20.0)):
        img, truth = sim.render_at(float(t))
        detector.truth = truth
        pipe.process(Frame(img, TS0 + float(t), k, truth))
    pipe.close()
    return len(fed)


def test_a_track_the_calibrator_holds_enough_of_is_neither_fed_nor_re_cropped() -> None:
    """The calibrator keeps ``max_obs_per_track`` observations of a track and refuses the
    rest: a vehicle standing at a light for a minute was re-cropped twice and submitted
    every observation period all the same (most of the calibration's keypoint cost). The
    pipeline asks the calibrator (``wants``), so a vehicle it dropped after a moved
    camera is fed again."""
    from dataclasses import replace

    from rsu.sim.scenario import load_scenario
    from rsu.sim.simulation import Simulation

    sim = Simulation(load_scenario("highway"), seed=0)
    det = TruthDetector()
    pipe = EdgePipeline(validate_config({"zenoh": {"enabled": False},
                                         "calibration": {"observe_every_s": 0.05}}, "test"),
                        image_size=sim.size, detector=det,
                        keypoints=TruthKeypoints(det, 0.5))
    cal = pipe.selfcal.calibrator
    # the calibrator's own spacing (0.25 s) would refuse the test's 20-Hz observations
    cal.config = replace(cal.config, min_track_dt=0.0)
    fed = []

    def submit(obs) -> None:  # take them as the worker does, without running the solver
        fed.append(obs)
        cal.update(obs)

    pipe.selfcal.submit = submit
    cap = cal.config.max_obs_per_track
    full_since: dict[int, float] = {}  # track → frame time it was fed its last observation
    recropped_after_full = 0
    times = sim.frame_times(80 / sim.fps, start=20.0)
    for k, t in enumerate(times[:60]):
        img, truth = sim.render_at(float(t))
        det.truth = truth
        ts = TS0 + float(t)
        pipe.process(Frame(img, ts, k, truth))
        for tid, info in pipe.tracks.items():
            if tid in full_since and info.last_refine_t > full_since[tid]:
                recropped_after_full += 1
            if not cal.wants(tid) and tid not in full_since:
                full_since[tid] = ts
    per_track = Counter(o.track_id for o in fed)
    assert max(per_track.values()) == cap and len(full_since) >= 5  # measured: 9 tracks
    assert recropped_after_full == 0
    # a moved camera makes the calibrator drop its vehicles: those still in view are fed
    # again
    cal._forget(set())
    n_before = len(fed)
    for k, t in enumerate(times[60:], start=60):
        img, truth = sim.render_at(float(t))
        det.truth = truth
        pipe.process(Frame(img, TS0 + float(t), k, truth))
    pipe.close()
    again = {o.track_id for o in fed[n_before:]}
    assert len(again & set(full_since)) >= 3, (again, set(full_since))


def test_only_well_framed_vehicles_of_settled_class_feed_the_self_calibration() -> None:
    assert _observations_fed({}, TruthDetector()) >= 5
    # A loose box's keypoints disagree with it (IoU ~0.5 < 0.7): not fed...
    assert _observations_fed({"keypoints": {"refine": "off"}}, LooseDetector()) == 0
    # ...unless the second pass re-crops them on the box their keypoints imply.
    assert _observations_fed({"keypoints": {"refine": "calibration"}}, LooseDetector()) >= 5
    # A class-agnostic detection is fed only once the keypoint network's class is settled.
    det = GenericDetector()
    assert _observations_fed({}, det, UnsureKeypoints(det, 0.3)) == 0
    det = GenericDetector()
    assert _observations_fed({}, det, UnsureKeypoints(det, 0.9)) >= 5


class JitterDetector:
    """A parked car whose box jitters by up to ``jitter`` px each frame, and a car driving
    steadily across (4 px/frame)."""

    name = "jitter"

    def __init__(self, jitter: float) -> None:
        self.rng = np.random.default_rng(0)
        self.jitter = jitter
        self.k = 0

    def detect(self, image):
        j = self.rng.uniform(-self.jitter, self.jitter, 4)
        parked = np.array([300.0, 200.0, 330.0, 220.0]) + j  # ~70 m away: 0.75 m/px
        x = 100.0 + 4.0 * self.k
        self.k += 1
        driving = np.array([x, 260.0, x + 50.0, 300.0])  # ~37 m away
        return Detections(np.stack([parked, driving]), np.full(2, 0.9),
                          np.full(2, class_id("car")))


class GhostDetector:
    """A car driving across (4 px/frame) and, from the 5th frame on, a weaker second box on
    it shifted by a third of its width (IoU 0.5): a centre-heat-map detector's second peak.
    ``scores``: the car's and the second box's."""

    name = "ghost"

    def __init__(self, scores: tuple[float, float] = (0.9, 0.7)) -> None:
        self.k = 0
        self.scores = list(scores)

    def detect(self, image):
        x = 100.0 + 4.0 * self.k
        self.k += 1
        boxes = [[x, 260.0, x + 60.0, 300.0]]
        if self.k > 5:
            boxes.append([x + 20.0, 258.0, x + 80.0, 298.0])
        return Detections(np.array(boxes), self.scores[:len(boxes)],
                          np.full(len(boxes), class_id("car")))


class BusLeavesDetector:
    """A stopped bus for 10 frames, nothing for 3, then a car standing inside the bus's
    old box (see tests/rsu/track/test_bytetrack.py::_bus_leaves)."""

    def __init__(self) -> None:
        self.k = 0

    def detect(self, image):
        self.k += 1
        if self.k <= 10:
            return Detections(np.array([[100.0, 200.0, 340.0, 260.0]]), [0.9],
                              [class_id("bus")])
        if self.k <= 13:
            return Detections.empty()
        return Detections(np.array([[180.0, 225.0, 300.0, 259.0]]), [0.9], [class_id("car")])


def _boxes_only_run(tracking: dict, detector, frames: int):
    """A boxes-only pipeline (fixed 640×480 camera, no keypoints) with the ``tracking``
    config section, run on ``detector``'s boxes over a black image at 25 fps. Returns the
    objects of each frame, the camera and the (closed) pipeline."""
    from calibration.camera import Camera

    cam = Camera.from_pose(800.0, 8.0, math.radians(8), cx=320, cy=240, image_size=(640, 480))
    pipe = keypointless_pipeline(cam, detector, tracking)
    img = np.zeros((480, 640, 3), np.uint8)
    try:
        objs = [pipe.process(Frame(img, TS0 + k / 25.0, k)).objects.objects
                for k in range(frames)]
    finally:
        pipe.close()
    return objs, cam, pipe


def _track_ids_per_frame(tracking: dict, detector, frames: int) -> list[list[int]]:
    """Object ids per frame of :func:`_boxes_only_run`."""
    return [[int(o.id) for o in row] for row in _boxes_only_run(tracking, detector, frames)[0]]


@pytest.mark.parametrize("ratio", [None, 2.0])
def test_a_lost_bus_track_does_not_take_the_car_behind(ratio) -> None:
    assert validate_config({}, "test").tracking.lost_max_area_ratio == 2.0  # the default
    ids = _track_ids_per_frame({"lost_max_area_ratio": ratio}, BusLeavesDetector(), 20)
    bus, car = ids[9], ids[-1]
    assert len(bus) == 1 and len(car) == 1
    assert (car == bus) == (ratio is None)


class StepDetector:
    """A car standing at one place for 50 frames, then its box 12 px lower (the track now
    holds the car queued in front of it: 6.7 m nearer on the ground)."""

    name = "step"

    def __init__(self) -> None:
        self.k = 0

    def detect(self, image):
        self.k += 1
        y = 200.0 if self.k <= 50 else 212.0
        return Detections(np.array([[300.0, y, 360.0, y + 30.0]]), [0.9], [class_id("car")])



class GapDetector:
    """A car standing at one place, out of sight (no box) for frames 11-30: 0.8 s at the
    test's 25 fps, within the image tracker's own buffer of 30 frames."""

    name = "gap"

    def __init__(self) -> None:
        self.k = 0

    def detect(self, image):
        self.k += 1
        if 10 < self.k <= 30:
            return Detections(np.zeros((0, 4)), [], [])
        return Detections(np.array([[300.0, 200.0, 360.0, 230.0]]), [0.9], [class_id("car")])


@pytest.mark.parametrize(("max_age_s", "n_ids"), [(1.0, 1), (0.5, 2)])
def test_a_lost_track_is_kept_for_max_age_seconds(max_age_s, n_ids) -> None:
    """``tracking.max_age_s`` is the image tracker's buffer, in seconds: a car unseen for
    0.8 s keeps its id with 1 s, and comes back as a new road user with 0.5 s."""
    assert validate_config({}, "test").tracking.max_age_s == 1.0  # the default
    ids = {i for row in _track_ids_per_frame({"max_age_s": max_age_s}, GapDetector(), 45)
           for i in row}
    assert len(ids) == n_ids

@pytest.mark.parametrize("reset_s", [None, 0.5])
def test_a_ground_filter_sure_of_the_wrong_place_starts_again(reset_s) -> None:
    assert validate_config({}, "test").tracking.filter_reset_s == 0.5  # the default
    objs, cam, _ = _boxes_only_run({"filter_reset_s": reset_s}, StepDetector(), 100)
    before, after = objs[49][0], objs[-1][0]  # 2 s after the step
    assert before.id == after.id
    # where the localisation puts the car on the lower box (its offset from the box's
    # bottom-centre ray is the same at both places, to a centimetre)
    ray = box_ground_points(cam, np.array([[300.0, 200.0, 360.0, 230.0],
                                           [300.0, 212.0, 360.0, 242.0]]))
    want = np.array([before.x_m, before.y_m]) + ray[1] - ray[0]
    assert math.hypot(before.x_m - want[0], before.y_m - want[1]) > 5.0
    off = math.hypot(after.x_m - want[0], after.y_m - want[1])
    if reset_s is None:
        assert off > 3.0, off  # the gate lets it creep: 3.8 m off after 2 s
    else:
        assert off < 0.3, off


@pytest.mark.parametrize("report", [False, True])
def test_a_speed_whose_fixes_the_filter_is_gating_is_not_sent(report) -> None:
    """After the box's step (frame 50) the fixes are metres from where the filter, sure
    of a standing car, holds it: it gates them until its restart 0.5 s later. Its speed
    σ stays small meanwhile, so only ``report_disputed_speed: false`` (the default)
    withholds that speed, which the filter cannot vouch for."""
    assert validate_config({}, "test").tracking.report_disputed_speed is False
    objs, _, _ = _boxes_only_run({"report_disputed_speed": report}, StepDetector(), 62)
    sent = [row[0].speed_mps is not None for row in objs]
    assert all(sent[40:50])  # settled, fixes agreeing
    assert all(sent[50:62]) if report else not any(sent[50:62]), sent[50:62]


@pytest.mark.parametrize(("model", "q", "want"), [
    ("ca", None, 1.0), ("ca", 0.3, 0.3), ("cv", None, 2.0), ("imm", None, (0.1, 3.0)),
    ("imm", 2.0, (0.2, 6.0))])
def test_the_ground_filter_takes_its_model_and_noise_from_the_config(model, q, want) -> None:
    _, _, pipe = _boxes_only_run({"ground_model": model, "process_noise": q},
                                 StepDetector(), 1)
    (info,) = pipe.tracks.values()
    assert validate_config({}, "test").tracking.ground_model == "ca"  # the default
    q_used = info.motion.q_models if model == "imm" else info.motion.q
    assert info.motion.model == model and q_used == pytest.approx(want)
    assert info.motion.reset_after_s == 0.5 and info.motion.gate == 3.0
    with pytest.raises(ConfigError, match="process_noise"):
        validate_config({"tracking": {"process_noise": 0}}, "test")


@pytest.mark.parametrize("max_iou", [None, 0.3])
def test_a_second_box_on_a_tracked_car_is_no_second_road_user(max_iou) -> None:
    assert validate_config({}, "test").tracking.new_track_max_iou == 0.3  # the default
    ids = {i for row in _track_ids_per_frame({"new_track_max_iou": max_iou}, GhostDetector(), 40)
           for i in row}
    assert len(ids) == (2 if max_iou is None else 1)


@pytest.mark.parametrize(("outscore", "n_ids"), [(1.2, 2), (None, 1), (1.5, 1)])
def test_a_box_outscoring_the_tracked_one_is_a_second_road_user(outscore, n_ids) -> None:
    """The same overlap (IoU 0.5), the tracked car at 0.65 and the second box at 0.8 (1.23
    times it: a car stopped in front of the tracked one, less hidden than it): tracked
    with the default ``new_track_outscore`` 1.2, not without the exception or at 1.5."""
    assert validate_config({}, "test").tracking.new_track_outscore == 1.2  # the default
    ids = {i for row in _track_ids_per_frame({"new_track_outscore": outscore},
                                             GhostDetector((0.65, 0.8)), 40)
           for i in row}
    assert len(ids) == n_ids


@pytest.mark.parametrize("still_px", [None, 4.0])
def test_a_box_that_stands_still_makes_no_speed(still_px) -> None:
    from calibration.camera import Camera

    cam = Camera.from_pose(800.0, 8.0, math.radians(8), cx=320, cy=240, image_size=(640, 480))
    # 4 px at 70 m span 3 m of road, beyond the default still_max_m: at every range
    pipe = keypointless_pipeline(cam, JitterDetector(1.5), {
        "still_px": still_px, "still_patch": None, "still_max_m": None})
    img = np.zeros((480, 640, 3), np.uint8)
    speeds: dict[int, list[float]] = {}
    for k in range(100):
        res = pipe.process(Frame(img, TS0 + k / 25.0, k))
        if k >= 50:  # the still window (1 s) is full and the filters have settled
            for o in res.objects.objects:
                speeds.setdefault(int(o.id), []).append(o.speed_mps)
    (parked, driving) = sorted(speeds.values(), key=np.mean)
    if still_px is None:
        assert np.mean(parked) > 0.2  # measured 0.43 m/s (1.5 km/h) made up by the jitter
    else:
        assert np.mean(parked) < 0.02
    assert np.mean(driving) > 3.0  # a moving box is never held (measured 4.9 m/s)


class FarApproachDetector(JitterDetector):
    """:class:`JitterDetector`'s parked car (~70 m, 0.77 m of ground a pixel; its box
    jittering by 0.5 px) and a car
    closing on the camera at 3 m/s from 125 m, where a pixel is 2.2 m: its box's foot
    moves 1.4 px a second, inside the standing-still test's 2 px."""

    def __init__(self, camera) -> None:
        super().__init__(0.5)
        self.camera = camera

    def far_box(self, k: int) -> np.ndarray:
        """The closing car's box in frame ``k`` (25 fps)."""
        d = 125.0 - 3.0 * k / 25.0
        u, v = self.camera.project(np.array([[0.0, d, 0.0]]))[0]
        w = 800.0 * 1.8 / d
        return np.array([u - w / 2, v - 0.8 * w, u + w / 2, v])

    def detect(self, image):
        dets = super().detect(image)
        return Detections(np.stack([np.asarray(dets.xyxy, float)[0], self.far_box(self.k - 1)]),
                          np.full(2, 0.9), np.full(2, class_id("car")))


@pytest.mark.parametrize("test", ["box", "picture"])
@pytest.mark.parametrize("still_max_m", [None, 2.0])
def test_a_far_car_closing_slowly_in_the_image_is_not_held_still(still_max_m, test) -> None:
    """Without ``tracking.still_max_m`` the standing-still test holds the far car still:
    its box's foot (the box test), or its picture (the picture test), moves under the
    tolerance in a second. With it the test stands aside where its tolerance spans more
    than 2 m, and the car's speed comes from its fixes, while the parked car 70 m out
    (1.5 m for 2 px, 1.2 m for 1.5 px) is still held."""
    from calibration.camera import Camera

    cam = Camera.from_pose(800.0, 8.0, math.radians(8), cx=320, cy=240, image_size=(640, 480))
    tracking = ({"still_patch": None} if test == "box"
                else {"still_px": None, "still_patch": 1.5, "patch_velocity_max_mps": None})
    det = FarApproachDetector(cam)
    pipe = keypointless_pipeline(cam, det, {**tracking, "still_max_m": still_max_m})
    rng = np.random.default_rng(2)
    road = np.full((480, 640, 3), 90, np.uint8)
    road[195:225, 295:335] = rng.integers(0, 255, (30, 40, 1), np.uint8)  # the parked car
    texture = rng.integers(0, 255, (12, 14, 1), np.uint8)
    speeds: dict[int, list[float]] = {}
    for k in range(100):
        img = road.copy()
        x1, y1 = np.rint(det.far_box(k)[:2]).astype(int)
        img[y1:y1 + 12, x1:x1 + 14] = texture  # the closing car, drawn where its box is
        res = pipe.process(Frame(img, TS0 + k / 25.0, k))
        if k >= 50:
            for o in res.objects.objects:
                if o.speed_mps is not None:
                    speeds.setdefault(int(o.id), []).append(o.speed_mps)
    parked, far = (np.mean(speeds[i]) for i in sorted(speeds))
    assert parked < 0.02  # held either way
    if still_max_m is None:
        assert far < 0.1  # held still while it closes at 3 m/s (measured 0.001 m/s)
    else:
        assert far == pytest.approx(3.0, abs=0.3)  # measured 3.00 m/s


class JumpDetector(JitterDetector):
    """The parked car's box bottom jumps 6 px every other frame (a learned detector's two
    forms of one stopped vehicle's box); the driving car as in :class:`JitterDetector`."""

    def detect(self, image):
        dets = super().detect(image)
        xyxy = np.asarray(dets.xyxy, float).copy()
        xyxy[0] = [300.0, 200.0, 330.0, 220.0 + 6.0 * (self.k % 2)]
        return Detections(xyxy, dets.confidence, dets.class_id)


@pytest.mark.parametrize("still_patch", [None, 1.5])
def test_a_parked_car_whose_box_jumps_stands_still_by_its_pixels(still_patch) -> None:
    from calibration.camera import Camera

    cam = Camera.from_pose(800.0, 8.0, math.radians(8), cx=320, cy=240, image_size=(640, 480))
    pipe = keypointless_pipeline(cam, JumpDetector(0.0), {"still_patch": still_patch})
    rng = np.random.default_rng(1)
    road = np.full((480, 640, 3), 90, np.uint8)
    road[195:230, 295:335] = rng.integers(0, 255, (35, 40, 1), np.uint8)  # the parked car
    texture = rng.integers(0, 255, (40, 50, 1), np.uint8)
    speeds: dict[int, list[float]] = {}
    for k in range(100):
        img = road.copy()
        x = 100 + 4 * k
        if x + 50 <= 640:
            img[260:300, x:x + 50] = texture  # the driving car, drawn where its box is
        res = pipe.process(Frame(img, TS0 + k / 25.0, k))
        if k >= 50:
            for o in res.objects.objects:
                speeds.setdefault(int(o.id), []).append(o.speed_mps)
    parked = min(speeds.values(), key=np.mean)
    if still_patch is None:
        assert np.mean(parked) > 0.2  # the box test fails on the jumps: speed from noise
    else:
        assert np.mean(parked) < 0.02
    assert max(np.mean(v) for v in speeds.values()) > 3.0  # the driving car still drives


class CreepDetector:
    """A textured car creeping sideways at 1 m/s, 24 m out, its picture drawn where a
    point at 0.675 m height (the plane the picture's velocity is read through) projects;
    its box's bottom (the ground fix) jumps 3 px every other frame."""

    name = "creep"

    def __init__(self, cam) -> None:
        self.cam = cam
        self.k = 0
        self.x0 = cam.intersect_plane(np.array([[320.0, 330.0]]), 0.0)[0]
        side = cam.intersect_plane(np.array([[330.0, 330.0]]), 0.0)[0] - self.x0
        self.e = side / np.linalg.norm(side)
        self.texture = cv2.GaussianBlur(
            np.random.default_rng(2).uniform(0, 255, (40, 60)).astype(np.float32), (0, 0), 1.5)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The box (x1, y1, x2, y2) and the picture's centre (u, v) at time ``t``."""
        g = self.x0 + self.e * t
        foot = self.cam.project(g[None])[0]
        centre = self.cam.project((g + np.array([0.0, 0.0, 0.675]))[None])[0]
        box = np.array([centre[0] - 30, foot[1] - 40, centre[0] + 30, foot[1]])
        return box, centre

    def image(self, t: float) -> np.ndarray:
        _, (u, v) = self.at(t)
        m = np.float32([[1, 0, u - 30], [0, 1, v - 20]])
        img = np.full((480, 640), 90, np.float32)
        car = cv2.warpAffine(self.texture, m, (640, 480))
        mask = cv2.warpAffine(np.ones_like(self.texture), m, (640, 480))
        img = img * (1 - mask) + car * mask
        return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)

    def detect(self, image):
        box, _ = self.at(self.k / 25.0)
        box[3] += 3.0 * (self.k % 2)
        self.k += 1
        return Detections(box[None], np.full(1, 0.9), np.full(1, class_id("car")))


@pytest.mark.parametrize("max_mps", [None, 6.0])
def test_a_creeping_car_gets_the_speed_its_picture_shows(max_mps) -> None:
    from calibration.camera import Camera

    cam = Camera.from_pose(800.0, 8.0, math.radians(12), cx=320, cy=240, image_size=(640, 480))
    det = CreepDetector(cam)
    pipe = keypointless_pipeline(cam, det, {"patch_velocity_max_mps": max_mps})
    speeds = []
    for k in range(100):
        res = pipe.process(Frame(det.image(k / 25.0), TS0 + k / 25.0, k))
        if k >= 50 and res.objects.objects:
            speeds.append(res.objects.objects[0].speed_mps)
    err = np.abs(np.array(speeds) - 1.0)  # true speed 1 m/s
    if max_mps is None:
        assert err.mean() > 0.04  # the box's jumps in the speed: measured 0.07 m/s
    else:
        assert err.mean() < 0.03  # measured 0.012 m/s


class WideCreepDetector(CreepDetector):
    """:class:`CreepDetector` with its box widened to 200 px (a near vehicle's size)."""

    def detect(self, image):
        dets = super().detect(image)
        xyxy = np.asarray(dets.xyxy, float).copy()
        cx = (xyxy[0, 0] + xyxy[0, 2]) / 2
        xyxy[0, 0], xyxy[0, 2] = cx - 100, cx + 100
        return Detections(xyxy, dets.confidence, dets.class_id)


@pytest.mark.parametrize("wide", [False, True])
def test_the_picture_velocity_waits_for_a_second_of_track_and_skips_big_boxes(wide) -> None:
    from calibration.camera import Camera

    cam = Camera.from_pose(800.0, 8.0, math.radians(12), cx=320, cy=240, image_size=(640, 480))
    speeds = {}
    for max_mps in (None, 6.0):
        det = (WideCreepDetector if wide else CreepDetector)(cam)
        pipe = keypointless_pipeline(cam, det, {"patch_velocity_max_mps": max_mps})
        out = []
        for k in range(50):
            res = pipe.process(Frame(det.image(k / 25.0), TS0 + k / 25.0, k))
            out.append(res.objects.objects[0].speed_mps if res.objects.objects else None)
        speeds[max_mps] = out
    young = slice(0, 25)  # the track's first second
    assert speeds[6.0][young] == speeds[None][young]
    if wide:
        assert speeds[6.0] == speeds[None]  # a 200-px box never gets it
    else:
        assert speeds[6.0][25:] != speeds[None][25:]


def test_standing_still_needs_a_full_window_without_gaps() -> None:
    from rsu.pipeline import TrackInfo

    info = TrackInfo(motion=None, first_t=0.0, last_t=0.0)
    got = [info.standing_still(k / 25, 100.0 + 0.5 * (k % 2), 200.0, 1.0, 2.0)
           for k in range(30)]
    assert got[:25] == [False] * 25 and all(got[25:])  # still once seen for 1 s
    assert not info.standing_still(1.6, 100.0, 200.0, 1.0, 2.0)  # after a 0.4-s gap: anew
    for k in range(1, 26):
        moving = info.standing_still(1.6 + k / 25, 100.0 + 0.2 * k, 200.0, 1.0, 2.0)
    assert not moving  # 5 px in the last second


@pytest.mark.parametrize("fraction", [1.0, 0.8])
def test_a_box_that_jumps_for_two_frames_stands_still_by_its_inliers(fraction) -> None:
    """A parked car's box bottom-centre jitters by ±0.4 px at 25 fps; in one second of it
    the detector shifts the box by 12 px for two frames. All points within 2 px: not
    still until the jump has left the window; 80 % of them within 1 px of the median:
    still throughout. A box creeping 5 px a second is still by neither test."""
    from rsu.pipeline import TrackInfo

    info = TrackInfo(motion=None, first_t=0.0, last_t=0.0)
    got = []
    for k in range(75):
        jump = 12.0 if k in (40, 41) else 0.0
        got.append(info.standing_still(k / 25, 100.0 + 0.4 * (-1) ** k + jump, 200.0, 1.0,
                                       2.0, fraction))
    window = got[40:67]  # the frames whose 1-s window holds the jump
    assert (all(window) if fraction < 1.0 else not any(window)), window
    assert all(got[25:40]) and all(got[67:])
    creep = TrackInfo(motion=None, first_t=0.0, last_t=0.0)
    moving = [creep.standing_still(k / 25, 100.0 + 0.2 * k, 200.0, 1.0, 2.0, fraction)
              for k in range(50)]
    assert not any(moving)


class QueueScene:
    """Two parked cars in one lane, the far one 3 m behind the near one (the camera looks
    along the lane): boxes and keypoints projected from the car template, the far car's
    eight keypoints the near one hides put on the near car's, score 0.9 (what the network
    does with such a crop)."""

    name = "queue"

    def __init__(self, camera) -> None:
        from rsu.localize import in_front_of
        from tests.rsu.test_localize import synth

        self.poses = [(0.0, 50.0, 0.0), (0.0, 47.0, 0.0)]
        kp, self.boxes = synth(camera, self.poses, ["car", "car"], np.random.default_rng(2),
                               noise_px=0.3)
        behind = in_front_of(kp, self.boxes)
        assert behind[0, :8].all()
        kp[0, behind[0]] = kp[1, behind[0]]
        self.kp = kp

    def detect(self, image):
        return Detections(self.boxes.copy(), np.full(2, 0.9), np.full(2, class_id("car")))

    def predict(self, image, boxes):
        b = np.asarray(boxes, float).reshape(-1, 4)
        rows = [int(np.argmax(box_iou(r[None], self.boxes)[0])) for r in b]
        n = len(b)
        return Keypoints(self.kp[rows].astype(np.float32), np.full((n, 12), 0.9, np.float32),
                         np.ones((n, 12), bool), np.zeros(n, np.int64), np.ones(n, np.float32),
                         b.astype(np.float32))


@pytest.mark.parametrize("occluded", ["keep", "drop_visible"])
def test_keypoints_a_nearer_car_took_do_not_place_the_car_behind_it(occluded) -> None:
    from calibration.camera import Camera

    cam = Camera.from_pose(1000.0, 8.0, math.radians(18), math.radians(1), cx=640, cy=360,
                           image_size=(1280, 720))
    scene = QueueScene(cam)
    cfg = validate_config({**fixed_camera(cam), "zenoh": {"enabled": False},
                           "keypoints": {"occluded": occluded}}, "test")
    assert validate_config({}, "test").keypoints.occluded == "drop_visible"  # the default
    pipe = EdgePipeline(cfg, image_size=(1280, 720), detector=scene, keypoints=scene)
    img = np.zeros((720, 1280, 3), np.uint8)
    for k in range(10):
        res = pipe.process(Frame(img, TS0 + k / 25.0, k))
    pipe.close()
    far = int(np.argmin(res.detections.xyxy[:, 3]))
    err = np.hypot(*(res.ground_xy[far] - scene.poses[0][:2]))
    near_err = np.hypot(*(res.ground_xy[1 - far] - scene.poses[1][:2]))
    assert near_err < 0.3, near_err
    if occluded == "keep":
        assert err > 1.5, err  # measured 2.35 m: the near car's wheels pull it in
    else:
        assert err < 0.3, err  # measured 0.03 m


def test_a_box_short_of_the_border_by_a_few_percent_is_cut_and_its_edge_keypoints_dropped(
) -> None:
    from rsu.pipeline import _at_cut_edge, _cut_sides, _touches_border

    size = (1280, 720)
    boxes = np.array([
        [800.0, 420.0, 1100.0, 712.0],  # a near truck, 8 px short of the bottom: cut
        [800.0, 300.0, 830.0, 714.0 - 400],  # a small far car: inside
        [1.5, 100.0, 40.0, 130.0],  # 1.5 px from the left edge: cut (2 px at least)
    ])
    np.testing.assert_array_equal(
        _cut_sides(boxes, size),
        [[False, False, False, True], [False, False, False, False], [True, False, False, False]])
    np.testing.assert_array_equal(_touches_border(boxes, size), [True, False, True])
    kp = np.full((3, 12, 2), np.nan)
    kp[0, :3] = [[900, 710], [900, 704], [900, 690]]  # margin 18 px, keypoint zone 18 px
    kp[1, :2] = [[810, 305], [815, 310]]
    kp[2, :2] = [[3.0, 110.0], [20.0, 110.0]]  # zone 4 px
    edge = _at_cut_edge(kp, boxes, size)
    assert edge[0, :3].tolist() == [True, True, False] and not edge[0, 3:].any()
    assert not edge[1].any()
    assert edge[2, :2].tolist() == [True, False]


def test_a_small_box_stopping_a_heat_map_cell_or_two_short_of_the_border_is_cut() -> None:
    """A car driving in from below the camera: its 100 × 80 px box stops 8-19 px short of
    the border, beyond 6 % of its longer side (6 px), and its box fix put it 2-5 m too far;
    within 2.5 % of the image's height (18 px at 720, 6 px at 240) a box is cut whatever
    its size. 24 px short it is whole; in a 320 × 240 picture 12 px short is whole too."""
    from rsu.pipeline import _cut_sides, _touches_border

    boxes = np.array([[600.0, 622.0, 700.0, 702.0],   # 18 px short: cut
                      [600.0, 616.0, 700.0, 696.0],   # 24 px short: whole
                      [1170.0, 300.0, 1264.0, 340.0]])  # 16 px from the right edge: cut
    np.testing.assert_array_equal(_touches_border(boxes, (1280, 720)), [True, False, True])
    np.testing.assert_array_equal(_cut_sides(boxes[:1], (1280, 720))[0],
                                  [False, False, False, True])
    small = np.array([[100.0, 200.0, 130.0, 228.0],   # 12 px short of 240: whole
                      [100.0, 205.0, 130.0, 235.0]])  # 5 px short: cut
    np.testing.assert_array_equal(_touches_border(small, (320, 240)), [False, True])


def test_an_suv_box_stopping_8_px_short_of_the_bottom_is_cut() -> None:
    """CenterNet's box of an SUV leaving below the picture (164 px long) stops 8 px short
    of the border: cut (a margin of 6 % of the box, 9.8 px; 3 % gave 4.9 px and a box
    fix metres too far), while its keypoints' edge zone stays 9.8 px wide."""
    from rsu.pipeline import _at_cut_edge, _touches_border

    size = (1280, 720)
    boxes = np.array([[865.0, 613.0, 1029.0, 712.0],   # 8 px short: cut
                      [865.0, 597.0, 1029.0, 696.0]])  # 24 px short: whole
    np.testing.assert_array_equal(_touches_border(boxes, size), [True, False])
    kp = np.full((2, 12, 2), np.nan)
    kp[0, :2] = [[900, 711], [900, 709]]  # 9 and 11 px from the bottom edge
    edge = _at_cut_edge(kp, boxes, size)
    assert edge[0, :2].tolist() == [True, False] and not edge[1].any()


class EdgeScene:
    """One truck running out of the bottom of the frame, its box 8 px short of the border;
    keypoint 0 on the frame's edge called visible (score 0.9), keypoint 1 there called
    hidden (0.1), the rest inside the frame."""

    name = "edge"
    box = np.array([[800.0, 420.0, 1100.0, 712.0]])

    def detect(self, image):
        return Detections(self.box.copy(), np.full(1, 0.9), np.full(1, class_id("truck")))

    def predict(self, image, boxes):
        n = len(np.asarray(boxes).reshape(-1, 4))
        xy = np.column_stack([np.linspace(820, 1080, 12), np.linspace(440, 640, 12)])
        xy[0], xy[1] = [900, 716], [950, 717]
        score = np.full((n, 12), 0.9, np.float32)
        score[:, 1] = 0.1
        return Keypoints(np.repeat(xy[None], n, 0).astype(np.float32), score, score > 0.5,
                         np.full(n, VEHICLE_CLASSES.index("truck")), np.ones(n, np.float32),
                         np.asarray(boxes, np.float32).reshape(-1, 4))


@pytest.mark.parametrize(("occluded", "dropped"),
                         [("keep", []), ("drop_visible", [0]), ("drop", [0, 1])])
def test_keypoints_on_the_border_a_box_is_cut_by_are_dropped(occluded, dropped,
                                                             monkeypatch) -> None:
    import rsu.pipeline as pipeline_module
    from calibration.camera import Camera

    cam = Camera.from_pose(1000.0, 8.0, math.radians(18), cx=640, cy=360,
                           image_size=(1280, 720))
    seen = []
    real = pipeline_module.localize_with_class_fits

    def spy(camera, kp, scores, *args, **kwargs):
        seen.append(np.array(kp, copy=True))
        return real(camera, kp, scores, *args, **kwargs)

    monkeypatch.setattr(pipeline_module, "localize_with_class_fits", spy)
    cfg = validate_config({**fixed_camera(cam), "zenoh": {"enabled": False},
                           "keypoints": {"occluded": occluded}}, "test")
    scene = EdgeScene()
    pipe = EdgePipeline(cfg, image_size=(1280, 720), detector=scene, keypoints=scene)
    img = np.zeros((720, 1280, 3), np.uint8)
    for k in range(3):
        pipe.process(Frame(img, TS0 + k / 25.0, k))
    pipe.close()
    assert seen
    gone = np.flatnonzero(np.isnan(seen[-1][0, :, 0])).tolist()
    assert gone == dropped


class CountingCalibrator:
    """Stands in for the SelfCalibrator: counts updates, and each refinement of new ones
    publishes a new version."""

    def __init__(self) -> None:
        self.updates = 0
        self.version = 0
        self.published = None
        self.refined_at: list[int] = []

    @property
    def pending(self) -> bool:
        return self.updates > (self.refined_at[-1] if self.refined_at else 0)

    def update(self, obs) -> None:
        self.updates += 1

    def refine(self) -> None:
        self.version += 1
        self.published = self.version
        self.refined_at.append(self.updates)


def test_inline_self_calibration_refines_on_frame_time() -> None:
    from rsu.pipeline import SelfCalWorker

    cal = CountingCalibrator()
    published = []
    worker = SelfCalWorker(cal, published.append, refine_every_s=2.0, inline=True)
    # 10 s of frames at 10 fps, one observation each: taken at once, and a refinement
    # every 2 s of frame time (at 2, 4, 6, 8 s after the first frame), however fast the
    # frames are processed
    for k in range(101):
        worker.submit(None)  # the calibrator stand-in takes anything
        worker.tick(TS0 + 0.1 * k)
    assert cal.updates == 101 and worker.dropped == 0
    assert cal.refined_at == [21, 41, 61, 81, 101]
    assert published == [1, 2, 3, 4, 5]
    worker.drain()  # nothing new since the last refinement: no extra one
    assert cal.version == 5
    worker.close()


def test_a_file_replay_self_calibrates_inline_unless_configured() -> None:
    cfg = validate_config({"zenoh": {"enabled": False}}, "test")
    det = TruthDetector()
    for replay, conf, want in [(True, None, True), (False, None, False),
                               (True, False, False), (False, True, True)]:
        c = cfg if conf is None else validate_config(
            {"zenoh": {"enabled": False}, "calibration": {"inline": conf}}, "test")
        pipe = EdgePipeline(c, image_size=(640, 360), detector=det,
                            keypoints=TruthKeypoints(det, 0.0), replay=replay)
        try:
            assert pipe.selfcal.inline is want, (replay, conf)
        finally:
            pipe.close()


def test_a_stopped_bus_keeps_its_template_heading_in_the_safety_stage() -> None:
    """A bus standing at a stop line (along x, its fit's heading 0) whose filter velocity
    is noise pointing across the road, and a car passing it at 11 m/s in the next lane
    (3.6 m between centres, 1.4 m between the sides): with the fit's heading the bus's
    12 m lie along its lane and no TTC warning is raised; turned by the noise (the old
    rule) they reach across the car's lane and one is."""
    from calibration.camera import Camera
    from rsu.track.kalman import GroundState

    def state(t: float, x: float, y: float, vx: float, vy: float) -> GroundState:
        sp = math.hypot(vx, vy)
        return GroundState(t, x, y, vx, vy, 0.0, 0.0, 0.2, sp, 0.1, math.atan2(vy, vx),
                           0.1 if sp > 1 else math.pi, 0.0, 0.1)

    cam = Camera.from_pose(1000.0, 8.0, math.radians(18), math.radians(1), cx=640, cy=360)
    kinds = {}
    for body in (0.0, math.nan):
        pipe = EdgePipeline(validate_config({"zenoh": {"enabled": False},
                                             **fixed_camera(cam)}, "test"),
                            image_size=(1280, 720))
        bus, car = pipe._track(1, 0.0), pipe._track(2, 0.0)
        bus.dims, bus.body_heading = (12.0, 2.5, 3.2), body
        car.dims = (4.5, 1.8, 1.5)
        raised = set()
        for k in range(40):
            t = 1000.0 + 0.1 * k
            states = [state(t, 20.0, 46.8, 0.002, 0.03), state(t, 2.0 + 1.1 * k, 43.2, 11.0, 0.0)]
            users = pipe._road_users(np.array([1, 2]), ["bus", "car"], states)
            raised |= {w.kind for w in pipe.safety.step(users, t)}
        pipe.close()
        kinds[math.isfinite(body)] = raised
    assert "ttc" not in kinds[True], kinds
    assert "ttc" in kinds[False], kinds  # the filter's noise heading: a false warning


def test_the_filters_speed_sigma_reaches_the_safety_stage() -> None:
    """The safety stage's gate on unknown speeds (safety.max_speed_std_mps) reads each
    road user's speed σ from its ground filter; a motion model that gives none (NaN, the
    seed-003 baseline) hands over 0, velocities taken as exact as before."""
    from calibration.camera import Camera
    from rsu.track.kalman import GroundState

    cam = Camera.from_pose(1000.0, 8.0, math.radians(18), math.radians(1), cx=640, cy=360)
    pipe = EdgePipeline(validate_config({"zenoh": {"enabled": False}, **fixed_camera(cam)},
                                        "test"), image_size=(1280, 720))
    for tid in (1, 2):
        pipe._track(tid, 0.0)
    states = [GroundState(1.0, 0.0, 30.0, 3.6, 0.0, 0.0, 0.0, 0.2, 3.6, std, 0.0, 0.1,
                          0.0, 0.1) for std in (6.7, math.nan)]
    users = pipe._road_users(np.array([1, 2]), ["car", "car"], states)
    pipe.close()
    assert users.speed_std.tolist() == [6.7, 0.0]


@pytest.mark.parametrize(("bound", "sent"), [(1.5, [True, False, True]),
                                             (None, [True, True, True])])
def test_a_speed_the_filter_does_not_know_is_sent_as_null(bound, sent) -> None:
    """tracking.report_speed_max_std_mps: an object whose filter gives its speed a σ above
    the bound goes out with its position but no speed, heading or acceleration (a track
    just taken up, a filter just restarted on a jumped fix: metres a second off); a NaN σ
    (the seed-003 baseline) sends it as before."""
    from calibration.camera import Camera
    from rsu.track.kalman import GroundState

    cam = Camera.from_pose(1000.0, 8.0, math.radians(18), math.radians(1), cx=640, cy=360)
    pipe = EdgePipeline(validate_config({"zenoh": {"enabled": False},
                                         "tracking": {"report_speed_max_std_mps": bound},
                                         **fixed_camera(cam)}, "test"), image_size=(1280, 720))
    tids = np.array([1, 2, 3])
    for tid in tids:
        pipe._track(int(tid), 0.0)
    states = [GroundState(1.0, 0.0, 30.0, 3.6, 0.0, 0.5, 0.0, 0.2, 3.6, std, 0.0, 0.1,
                          0.5, 0.1) for std in (0.3, 6.7, math.nan)]
    boxes = np.array([[100.0, 100.0, 150.0, 140.0]] * 3)
    tracked = Detections(boxes, np.full(3, 0.9), np.zeros(3, int), tracker_id=tids)
    frame = Frame(np.zeros((720, 1280, 3), np.uint8), 1.8e9, 0)
    msg = pipe._objects_message(frame, tids, ["car"] * 3, tracked, boxes, states,
                                np.full(3, 0.3), True, 1)
    pipe.close()
    for o, has in zip(msg.objects, sent, strict=True):
        assert (o.x_m, o.y_m) == (0.0, 30.0)  # the position always goes out
        assert (o.speed_mps is not None, o.heading_deg is not None,
                o.accel_mps2 is not None) == (has, has, has)
        if has:
            assert o.speed_mps == pytest.approx(3.6) and o.accel_mps2 == pytest.approx(0.5)


@pytest.mark.parametrize(("spec", "model", "expected"), [
    ("centernet", None, "keypoints_sim.onnx"),  # the simulator's detector: its companion
    ("centernet:/some/real_camera_centernet.onnx", None, "keypoints.onnx"),
    ("motion", None, "keypoints.onnx"),
    ("fastestdet", None, "keypoints.onnx"),
    ("centernet", "/models/mine.onnx", "mine.onnx"),  # an explicit model always wins
])
def test_the_keypoint_model_follows_the_detector(spec, model, expected) -> None:
    from keypoints.infer import DEFAULT_MODEL, SIM_MODEL
    from rsu.pipeline import keypoint_model

    cfg = validate_config({"detector": {"spec": spec}, "keypoints": {"model": model}}, "test")
    chosen = keypoint_model(cfg)
    assert Path(chosen or DEFAULT_MODEL).name == expected
    assert SIM_MODEL.is_file() and DEFAULT_MODEL.is_file()  # both ship with the code


def test_the_pipeline_loads_the_keypoint_model_the_detector_asks_for() -> None:
    cfg = validate_config({"zenoh": {"enabled": False}, "detector": {"spec": "centernet"}},
                          "test")
    pipe = EdgePipeline(cfg, image_size=(640, 360))
    try:
        assert pipe.keypoints is not None
        assert Path(pipe.keypoints.path).name == "keypoints_sim.onnx"
    finally:
        pipe.close()


class BelowCameraDetector:
    """A car standing just below the camera of :func:`_boxes_only_run`, its box (the
    projected body, 18.5 m out, driving away) cut by the bottom border."""

    name = "below"

    def __init__(self, box: np.ndarray) -> None:
        self.box = box

    def detect(self, image):
        return Detections(self.box[None].copy(), [0.9], [class_id("car")])


@pytest.mark.parametrize(("body", "agree_m"), [("car", None), ("bus", None), ("car", 0.5)])
def test_a_car_cut_by_the_bottom_border_is_placed_by_its_top_edge(body, agree_m,
                                                                  monkeypatch) -> None:
    """Without keypoints its box says nothing about where it touches the ground; the top
    edge does (it used to get no position at all). A bus's box called "car" is left
    unlocalised: a car's height would put it 14 m too far, where no car is as wide as the
    box. The car is placed because every class template that fits its box puts it within
    2.5 m of the car's fix (the van's 2.3 m nearer): asked for 0.5 m, it is not."""
    from calibration.camera import Camera
    from calibration.templates import TEMPLATES

    cam = Camera.from_pose(800.0, 8.0, math.radians(8), cx=320, cy=240, image_size=(640, 480))
    shape = TEMPLATES[body]
    x, y = 0.5, 18.5 if body == "car" else 22.0
    whole = body_boxes(cam, shape, [(x, y, math.pi / 2)], bottom=np.inf)[0]
    assert whole[3] > 490  # the near bumper is below the picture
    box = np.r_[whole[:3], 479.0]
    if agree_m is not None:
        monkeypatch.setattr("rsu.pipeline._TOP_FIX_AGREE_M", agree_m)
    objs, _, _ = _boxes_only_run({}, BelowCameraDetector(box), 20)
    last = objs[-1]
    assert len(last) == 1 and last[0].cls == "car"
    if body == "bus" or agree_m is not None:
        assert last[0].x_m is None
        return
    assert last[0].x_m is not None
    # no heading (it never moved): the depth is a quarter of length + width, 0.76 m short
    # of the far edge's L/2 for a car seen along its axis
    assert math.hypot(last[0].x_m - x, last[0].y_m - y) < 1.0


class BehindTruckDetector:
    """A truck stopped 60 m out in the camera's lane, and a car driving up behind it at
    8 m/s from 110 m: from about 85 m on the truck hides the car's wheels, and the car's
    box is the part of it above the truck's roof, whose bottom edge — the roof line —
    does not move (CenterNet's boxes of seed 1's SUV behind a truck, 130-145 m out)."""

    name = "behind-truck"

    def __init__(self, camera, fps: float) -> None:
        from calibration.templates import TEMPLATES

        self.camera, self.fps, self.k = camera, fps, 0
        self.car = TEMPLATES["car"]
        self.truck = body_boxes(camera, TEMPLATES["truck"], [(0.0, 60.0, -math.pi / 2)],
                                bottom=479.0)[0]

    def car_y(self, k: int) -> float:
        return 110.0 - 8.0 * k / self.fps

    def car_box(self, k: int) -> np.ndarray:
        return body_boxes(self.camera, self.car, [(0.0, self.car_y(k), -math.pi / 2)],
                          bottom=float(self.truck[1]))[0]

    def detect(self, image):
        car = self.car_box(self.k)
        self.k += 1
        return Detections(np.stack([car, self.truck]), np.full(2, 0.9),
                          np.array([class_id("car"), class_id("truck")]))


@pytest.mark.parametrize("mode", ["box", "drop"])
def test_a_car_whose_wheels_a_truck_hides_is_not_stopped_by_the_trucks_roof(mode) -> None:
    """By its box's bottom edge the hidden car stops dead where the truck's roof line meets
    the road, and goes out with a confident wrong speed and position. With
    ``tracking.hidden_foot`` "drop" such a box gives no fix: the car coasts on its filter
    for half a second (its position sent, its speed not), then goes out without a
    position rather than with a wrong one."""
    from calibration.camera import Camera

    cam = Camera.from_pose(800.0, 12.0, math.radians(8), cx=320, cy=240, image_size=(640, 480))
    fps = 25.0
    det = BehindTruckDetector(cam, fps)
    pipe = keypointless_pipeline(cam, det, {"hidden_foot": mode, "still_patch": None,
                                            "patch_velocity_max_mps": None})
    image = np.full((480, 640, 3), 90, np.uint8)
    speeds, errors = [], []
    for k in range(75):  # 3 s: 110 → 86 m
        res = pipe.process(Frame(image, TS0 + k / fps, k))
        car = [o for o in res.objects.objects if o.cls == "car"]
        assert len(car) == 1
        if det.car_box(k)[3] == det.truck[1]:  # the wheels behind the truck
            speeds.append(car[0].speed_mps)
            if car[0].x_m is not None:
                errors.append(math.hypot(car[0].x_m, car[0].y_m - det.car_y(k)))
    # the geometry: from 2 s on the car's wheels are behind the truck, its roof above it
    assert len(speeds) == 26 and det.car_box(74)[1] < det.truck[1] - 3
    known = np.array([v for v in speeds if v is not None])
    if mode == "box":
        # measured: all 26 known, falling from 7.9 to 2.9 m/s, then held still (0.00-0.04
        # m/s: the box test sees the roof line stand); the last 8.5 m behind the car
        assert len(known) == 26 and known[-9:].max() < 0.1, known
        assert len(errors) == 26 and errors[-1] > 5.0, errors
    else:
        # measured: coasting from 0.4 s before the box's bottom reaches the roof line
        # (within 0.7 % of the picture's height above it, 3.4 px), so 2 of these frames
        # with a position (0.37 m off), none with a speed (a coasting hidden track's
        # speed is not sent); then neither
        assert len(known) == 0, known
        assert 1 <= len(errors) <= 13 and max(errors) < 1.0, errors


class TruckLeavesDetector(BehindTruckDetector):
    """:class:`BehindTruckDetector`'s car and truck, but the truck is gone from frame 75 on
    (3 s): the car, still driving at 8 m/s, is in full view again."""

    def detect(self, image):
        if self.k < 75:
            return super().detect(image)
        whole = body_boxes(self.camera, self.car, [(0.0, self.car_y(self.k), -math.pi / 2)],
                           bottom=479.0)[0]
        self.k += 1
        return Detections(whole[None], np.full(1, 0.9), np.array([class_id("car")]))


def test_a_car_seen_again_past_a_truck_is_not_held_still_by_the_roof_line() -> None:
    """While the truck hid its wheels, the car's box bottom stood on the roof line; had
    the standing-still test been fed those feet, the car seen again would be held still
    at zero speed by a window of them. It is not fed them (``tracking.hidden_foot``)."""
    from calibration.camera import Camera

    cam = Camera.from_pose(800.0, 12.0, math.radians(8), cx=320, cy=240, image_size=(640, 480))
    det = TruckLeavesDetector(cam, 25.0)
    pipe = keypointless_pipeline(cam, det, {"still_patch": None, "patch_velocity_max_mps": None})
    image = np.full((480, 640, 3), 90, np.uint8)
    after = []
    for k in range(100):
        res = pipe.process(Frame(image, TS0 + k / 25.0, k))
        if k >= 75:
            after += [o.speed_mps for o in res.objects.objects if o.speed_mps is not None]
    # measured: 25 speeds sent in the last second, 8.06-8.17 m/s; with the roof-line feet
    # in the test's window, one: 0.02 m/s
    assert after and min(after) > 6.0, after
