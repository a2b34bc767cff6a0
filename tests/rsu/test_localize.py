"""Template-fit localisation against synthetic vehicles with known poses."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.camera import Camera
from calibration.templates import SHAPES
from rsu.errors import InputError
from rsu.localize import _rot, class_fits, localize, localize_with_class_fits


@pytest.fixture
def camera() -> Camera:
    return Camera.from_pose(1000.0, 8.0, np.radians(18), np.radians(1), cx=640, cy=360)


def synth(camera, poses, classes, rng, noise_px=1.0, scale=None):
    """Project the classes' shapes at poses (x, y, ψ) of the footprint centre."""
    kps, boxes = [], []
    for i, ((x, y, psi), cls) in enumerate(zip(poses, classes, strict=True)):
        shape = SHAPES[cls] if scale is None else SHAPES[cls].scaled(scale[i])
        kp = shape.keypoints()
        mid = (kp[4, 1] + kp[6, 1]) / 2
        rot = _rot(np.array([psi]))[0]
        origin = np.array([x, y]) - rot @ np.array([0.0, mid])
        world = np.column_stack([kp[:, :2] @ rot.T + origin, kp[:, 2]])
        uv = camera.project(world) + rng.normal(0, noise_px, (12, 2))
        kps.append(uv)
        boxes.append([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    return np.array(kps), np.array(boxes)


def test_recovers_position_and_heading(camera) -> None:
    rng = np.random.default_rng(0)
    poses = [(-3.5, 20.0, np.pi / 2), (3.5, 35.0, -np.pi / 2), (0.0, 50.0, 0.3), (6.0, 28.0, 2.0)]
    classes = ["car", "suv", "bus", "pickup"]
    kp, boxes = synth(camera, poses, classes, rng)
    scores = np.ones((4, 12))
    scores[:, [1, 3, 5]] = 0.0  # far-side keypoints hidden
    loc = localize(camera, kp, scores, classes, boxes)
    truth = np.array(poses)
    err = np.linalg.norm(loc.xy - truth[:, :2], axis=1)
    assert np.all(err < 0.3), err
    dpsi = np.angle(np.exp(1j * (loc.heading - truth[:, 2])))
    assert np.all(np.abs(np.degrees(dpsi)) < 3.0), np.degrees(dpsi)
    assert np.all(loc.from_keypoints)
    assert np.all(loc.rmse_px < 3.0)
    assert np.all((loc.pos_std > 0) & (loc.pos_std < 1.0))


def test_heading_prior_and_scale_prior(camera) -> None:
    rng = np.random.default_rng(1)
    poses = [(2.0, 30.0, 1.4)]
    kp, boxes = synth(camera, poses, ["car"], rng, noise_px=0.5, scale=[1.05])
    loc = localize(camera, kp, np.ones((1, 12)), ["car"], boxes, heading_prior=np.array([1.3]))
    assert np.linalg.norm(loc.xy[0] - [2.0, 30.0]) < 0.4
    assert loc.heading[0] == pytest.approx(1.4, abs=0.03)
    assert loc.scale[0] == pytest.approx(1.05, abs=0.04)


def test_box_fallback_when_keypoints_missing(camera) -> None:
    rng = np.random.default_rng(2)
    kp, boxes = synth(camera, [(0.0, 25.0, np.pi / 2)], ["car"], rng)
    scores = np.zeros((1, 12))
    scores[0, :2] = 1.0
    loc = localize(camera, kp, scores, ["car"], boxes)
    assert not loc.from_keypoints[0]
    assert np.linalg.norm(loc.xy[0] - [0.0, 25.0]) < 2.5  # the fallback is coarse
    assert loc.pos_std[0] >= 1.0 and np.isnan(loc.rmse_px[0])


@pytest.mark.parametrize("psi", [0.0, np.pi / 2])
def test_a_box_fallback_of_known_heading_places_a_long_vehicle_by_its_extent(
        camera, psi) -> None:
    """A bus at 50 m without usable keypoints, broadside (ψ = 0: along x, across the view)
    or end-on (ψ = π/2). Its centre lies a half-width or a half-length behind the box's
    bottom. The heading-free quarter of length + width put the broadside one 1.8 m too
    far and the end-on one 2.6 m too near (the simulated intersection's box fixes of buses
    lay 1.7 m too far at the median); with the track's heading 0.9 and 1.5 m."""
    from calibration.templates import TEMPLATES

    t = TEMPLATES["bus"]
    rng = np.random.default_rng(5)
    kp, _ = synth(camera, [(0.0, 50.0, psi)], ["bus"], rng, noise_px=0.0)
    # the detector's box: the hull of the bus's cuboid (the keypoints' hull stops at the
    # wheel hubs)
    c = np.array([(b * t.width_m / 2, a * t.length_m / 2, z)  # vehicle frame: y forward
                  for a in (-1, 1) for b in (-1, 1) for z in (0.0, t.height_m)])
    rot = _rot(np.array([psi]))[0]
    uv = camera.project(np.column_stack([c[:, :2] @ rot.T + [0.0, 50.0], c[:, 2]]))
    boxes = np.array([[uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()]])
    none = np.zeros((1, 12))  # no keypoint usable: the box alone
    blind = localize(camera, kp, none, ["bus"], boxes)
    told = localize(camera, kp, none, ["bus"], boxes, heading_prior=np.array([psi]))
    assert not blind.from_keypoints[0] and not told.from_keypoints[0]
    err_blind = np.linalg.norm(blind.xy[0] - [0.0, 50.0])
    err_told = np.linalg.norm(told.xy[0] - [0.0, 50.0])
    assert err_blind > 1.5, err_blind
    assert err_told < 1.5 and err_told < err_blind - 0.8, (err_told, err_blind)


def test_the_heading_aware_box_fallback_keeps_the_mean_over_headings() -> None:
    """Averaged over headings the fallback's depth is the heading-free (L + W) / 4."""
    from rsu.localize import BOX_DEPTH_FACTOR

    phi = np.linspace(0, 2 * np.pi, 3601)[:-1]
    length, width = 12.7, 2.55
    mean = np.mean(BOX_DEPTH_FACTOR * (length * np.abs(np.cos(phi)) + width * np.abs(np.sin(phi))))
    assert mean == pytest.approx((length + width) / 4, rel=1e-4)


def test_shapes_checked(camera) -> None:
    with pytest.raises(InputError, match="scores"):
        localize(camera, np.zeros((2, 12, 2)), np.zeros((2, 11)), ["car", "car"], np.zeros((2, 4)))
    empty = localize(camera, np.zeros((0, 12, 2)), np.zeros((0, 12)), [], np.zeros((0, 4)))
    assert len(empty) == 0



def test_outlier_keypoints_do_not_move_the_fit(camera) -> None:
    """Two of ten visible keypoints 25 px off (a confused network): the Cauchy-weighted
    fit stays within the clean tolerances; keypoints far outside their box are ignored."""
    rng = np.random.default_rng(4)
    poses = [(-3.5, 25.0, np.pi / 2), (4.0, 40.0, 0.4)]
    kp, boxes = synth(camera, poses, ["car", "suv"], rng)
    scores = np.ones((2, 12))
    scores[:, [1, 3]] = 0.0
    kp[0, [4, 8]] += [25.0, 18.0]
    kp[1, 6] += [400.0, 0.0]  # well outside the box
    loc = localize(camera, kp, scores, ["car", "suv"], boxes)
    err = np.linalg.norm(loc.xy - np.array(poses)[:, :2], axis=1)
    assert np.all(loc.from_keypoints)
    assert np.all(err < 0.3), err
    dpsi = np.angle(np.exp(1j * (loc.heading - np.array(poses)[:, 2])))
    assert np.all(np.abs(np.degrees(dpsi)) < 3.0), np.degrees(dpsi)


def test_inconsistent_keypoints_fall_back_to_the_box(camera) -> None:
    """Keypoints scattered at random over the box agree with no pose: the fit is rejected
    and the box fix (coarse, σ 1.5 m) is used instead of a confident wrong position."""
    rng = np.random.default_rng(5)
    kp, boxes = synth(camera, [(1.0, 30.0, 1.0)], ["car"], rng)
    b = boxes[0]
    kp[0] = np.column_stack([rng.uniform(b[0], b[2], 12), rng.uniform(b[1], b[3], 12)])
    loc = localize(camera, kp, np.ones((1, 12)), ["car"], boxes)
    assert not loc.from_keypoints[0]
    assert loc.pos_std[0] >= 1.0 and np.isnan(loc.rmse_px[0])
    assert np.linalg.norm(loc.xy[0] - [1.0, 30.0]) < 2.5


def test_class_fits_prefer_the_shape_the_keypoints_come_from(camera) -> None:
    """Keypoints of a car, a van, a bus and a truck (1 px noise, far side hidden): each
    class template is fitted to each vehicle; the true class fits best, and a bus fitted
    with a car's template costs far more than with its own (the roof high above
    long-spaced wheels no car at a plausible scale has)."""
    rng = np.random.default_rng(3)
    poses = [(-3.5, 25.0, np.pi / 2), (3.5, 40.0, -np.pi / 2), (0.0, 55.0, 0.2),
             (-5.0, 35.0, 2.5)]
    truth = ["car", "van", "bus", "truck"]
    kp, boxes = synth(camera, poses, truth, rng)
    scores = np.ones((4, 12))
    scores[:, [1, 3, 5]] = 0.0
    cands = ["car", "suv", "van", "pickup", "bus", "truck"]
    cost, kept = class_fits(camera, kp, scores, boxes, cands)
    assert cost.shape == (4, 6) and np.all(np.isfinite(cost))
    assert [cands[k] for k in np.argmin(cost, axis=1)] == truth
    assert cost[2, 0] - cost[2, 4] > 20.0, cost[2]
    # the plain fit reports the same cost for its own class
    loc = localize(camera, kp, scores, truth, boxes)
    assert np.allclose(loc.cost, cost[np.arange(4), [cands.index(c) for c in truth]])
    # no keypoints: no fit, no cost
    none, _ = class_fits(camera, np.full((1, 12, 2), np.nan), np.zeros((1, 12)), boxes[:1],
                         cands)
    assert np.all(np.isnan(none))
    with pytest.raises(InputError, match="no candidate"):
        class_fits(camera, kp, scores, boxes, [])
    # each vehicle's own template's fit is kept
    assert kept.shape == cost.shape
    assert np.all(kept[np.arange(4), [cands.index(c) for c in truth]])


def test_fits_and_class_checks_in_one_batch_match_them_apart(camera) -> None:
    """The pipeline's single batch (every vehicle's own fit plus the class checks of some)
    gives what the two separate calls give, to the fits' convergence tolerance (the
    batched Gauss-Newton stops when its slowest row has converged, so a row may take a
    step more or less); check rows outside the vehicles are refused."""
    rng = np.random.default_rng(4)
    poses = [(-3.5, 25.0, np.pi / 2), (3.5, 40.0, -np.pi / 2), (0.0, 55.0, 0.2)]
    truth = ["car", "van", "bus"]
    kp, boxes = synth(camera, poses, truth, rng)
    scores = np.ones((3, 12))
    scores[:, [1, 3, 5]] = 0.0
    cands = ["car", "suv", "van", "pickup", "bus", "truck"]
    own, cost, kept = localize_with_class_fits(camera, kp, scores, ["car"] * 3, boxes,
                                               [2, 0], cands)
    alone = localize(camera, kp, scores, ["car"] * 3, boxes)
    assert np.allclose(own.xy, alone.xy, atol=1e-3) and np.allclose(own.cost, alone.cost,
                                                                    rtol=1e-4)
    assert np.array_equal(own.from_keypoints, alone.from_keypoints)
    ref_cost, ref_kept = class_fits(camera, kp[[2, 0]], scores[[2, 0]], boxes[[2, 0]], cands)
    assert np.allclose(cost, ref_cost, rtol=1e-4) and np.array_equal(kept, ref_kept)
    assert cands[int(np.argmin(cost[0]))] == "bus" and cands[int(np.argmin(cost[1]))] == "car"
    none_own, c0, _ = localize_with_class_fits(camera, kp, scores, ["car"] * 3, boxes, [],
                                               cands)
    assert c0.shape == (0, 6) and len(none_own) == 3
    with pytest.raises(InputError, match="check rows"):
        localize_with_class_fits(camera, kp, scores, ["car"] * 3, boxes, [3], cands)
    with pytest.raises(InputError, match="2 classes for 3 vehicles"):
        localize_with_class_fits(camera, kp, scores, ["car"] * 2, boxes, [0], cands)


def test_position_prior(camera) -> None:
    """A tight position prior at the truth holds a noisy fit to it; a loose one leaves the
    fit to the keypoints. Shapes and σ are checked."""
    rng = np.random.default_rng(6)
    truth = np.array([[2.0, 35.0]])
    kp, boxes = synth(camera, [(2.0, 35.0, 1.2)], ["car"], rng, noise_px=2.0)
    free = localize(camera, kp, np.ones((1, 12)), ["car"], boxes)
    held = localize(camera, kp, np.ones((1, 12)), ["car"], boxes,
                    position_prior=truth, position_prior_std=np.array([0.005]))
    assert np.linalg.norm(held.xy[0] - truth[0]) < 0.01
    loose = localize(camera, kp, np.ones((1, 12)), ["car"], boxes,
                     position_prior=truth + 50.0, position_prior_std=np.array([100.0]))
    assert np.linalg.norm(loose.xy[0] - free.xy[0]) < 0.05
    with pytest.raises(InputError, match="position_prior_std"):
        localize(camera, kp, np.ones((1, 12)), ["car"], boxes, position_prior=truth)
    with pytest.raises(InputError, match="position_prior expected"):
        localize(camera, kp, np.ones((1, 12)), ["car"], boxes, position_prior=np.zeros(2),
                 position_prior_std=np.ones(1))
    with pytest.raises(InputError, match="heading_prior"):
        localize(camera, kp, np.ones((1, 12)), ["car"], boxes, heading_prior=np.zeros(2))


def _hull_keypoints(x1, y1, x2, y2):
    """12 keypoints spanning exactly the rectangle (x1, y1)-(x2, y2)."""
    kp = np.column_stack([np.linspace(x1, x2, 12), np.linspace(y1, y2, 12)])
    kp[0], kp[1] = (x1, y2), (x2, y1)
    return kp


def test_implied_box_widens_the_keypoint_hull_by_the_stated_fractions() -> None:
    from rsu.localize import HULL_TO_BOX, implied_box

    kp = _hull_keypoints(100.0, 200.0, 300.0, 300.0)[None]
    el, et, er, eb = HULL_TO_BOX
    np.testing.assert_allclose(implied_box(kp)[0],
                               [100 - 200 * el, 200 - 100 * et, 300 + 200 * er, 300 + 100 * eb])
    few = kp.copy()
    few[0, 3:] = np.nan  # 3 finite keypoints: no box
    assert np.all(np.isnan(implied_box(few)[0]))
    with pytest.raises(InputError, match="implied_box"):
        implied_box(np.zeros((2, 11, 2)))


def test_box_agreement_is_the_iou_with_the_implied_box() -> None:
    from rsu.localize import box_agreement, implied_box

    kp = _hull_keypoints(0.0, 0.0, 100.0, 50.0)[None].repeat(3, axis=0)
    own = implied_box(kp[:1])[0]
    w = own[2] - own[0]
    shifted = own + np.array([w / 2, 0, w / 2, 0])  # half a box to the right: IoU 1/3
    boxes = np.array([own, shifted, [500, 500, 600, 600]])
    np.testing.assert_allclose(box_agreement(kp, boxes), [1.0, 1 / 3, 0.0], atol=1e-9)
    kp[2] = np.nan
    assert box_agreement(kp, boxes)[2] == 0.0


def test_true_keypoints_imply_the_true_box_in_the_simulator() -> None:
    """HULL_TO_BOX was measured on the simulator: its fully visible vehicles' true
    keypoints must give back their true boxes (median IoU ≥ 0.85)."""
    from rsu.localize import box_agreement
    from rsu.sim.scenario import load_scenario
    from rsu.sim.simulation import Simulation

    sim = Simulation(load_scenario("intersection"), seed=3)
    kps, boxes = [], []
    for t in (12.0, 18.0, 24.0, 30.0):
        _, truth = sim.render_at(t)
        for u in truth.users:
            if u.keypoints is not None and u.box is not None and np.all(
                    np.asarray(u.visibility) > 0):
                kps.append(u.keypoints)
                boxes.append(u.box)
    assert len(kps) >= 10
    iou = box_agreement(np.array(kps), np.array(boxes))
    assert np.median(iou) >= 0.85, np.percentile(iou, [10, 50, 90])


def test_hidden_keypoints_placed_by_the_network_sharpen_the_fit(camera) -> None:
    # 40 cars 50-90 m away seen on their near side only (5 keypoints visible); the graph
    # network's hidden keypoints (score 0.05) as precise as the visible ones (1.5 px)
    rng = np.random.default_rng(3)
    poses = [(x, 50.0 + k, 0.0) for k, x in enumerate(np.linspace(-6, 6, 40))]
    classes = ["car"] * len(poses)
    kp, boxes = synth(camera, poses, classes, rng, noise_px=1.5)
    scores = np.full((len(poses), 12), 0.05)
    scores[:, [0, 2, 4, 6, 8]] = 1.0

    def rmse(loc) -> float:
        return float(np.sqrt(np.mean(np.sum((loc.xy - np.array(poses)[:, :2]) ** 2, 1))))

    ignored = localize(camera, kp, scores, classes, boxes, hidden_weight=0.0)
    used = localize(camera, kp, scores, classes, boxes)  # HIDDEN_WEIGHT 0.3
    # measured: 0.567 m ignoring them, 0.446 m at weight 0.3
    assert rmse(used) < 0.85 * rmse(ignored)
    # weight 0 is the same fit as leaving the hidden keypoints out
    gone = kp.copy()
    gone[scores < 0.3] = np.nan
    np.testing.assert_allclose(
        localize(camera, gone, scores, classes, boxes).xy, ignored.xy, atol=1e-9)
    # a fit still needs MIN_KEYPOINTS visible ones: three visible → box fallback
    few = scores.copy()
    few[:, [6, 8]] = 0.05
    assert not np.any(localize(camera, kp, few, classes, boxes).from_keypoints)
    with pytest.raises(InputError, match="hidden_weight"):
        localize(camera, kp, scores, classes, boxes, hidden_weight=1.5)


def test_in_front_of_flags_keypoints_inside_a_nearer_box_only() -> None:
    from rsu.localize import in_front_of

    far = [100.0, 100.0, 300.0, 200.0]
    near = [150.0, 150.0, 350.0, 260.0]  # bottom 60 px lower: nearer the camera
    kp = np.full((2, 12, 2), np.nan)
    kp[0, :4] = [[200, 180], [120, 120], [349, 259], [360, 180]]  # in, out, in (edge), out
    kp[1, :2] = [[200, 180], [120, 190]]  # inside the far box: the far one hides nothing
    hidden = in_front_of(kp, np.array([far, near]))
    assert hidden[0].tolist() == [True, False, True] + [False] * 9
    assert not hidden[1].any()
    # about the same depth (bottoms within 5 % of the far box's height): nothing hidden
    level = [150.0, 150.0, 350.0, 204.0]
    assert not in_front_of(kp, np.array([far, level])).any()
    assert in_front_of(kp, np.array([far, level]), margin=0.0)[0, 0]
    assert in_front_of(kp[:1], np.array([far])).shape == (1, 12)
    with pytest.raises(InputError, match="in_front_of"):
        in_front_of(kp, np.array([far]))
    with pytest.raises(InputError, match="margin"):
        in_front_of(kp, np.array([far, near]), margin=1.0)


def test_dropping_keypoints_a_nearer_car_took_recovers_the_hidden_car(camera) -> None:
    """A car queued 3 m behind another in the same lane, the camera looking along it: the
    nearer car hides the far one's wheels and lights, and the network puts them on the
    nearer car's (score 1). Eight of twelve keypoints wrong is more than the robust fit
    can shrug off: trusted, they place the hidden car metres off; dropping the keypoints
    inside the nearer car's box leaves the roof, which places it right."""
    from rsu.localize import in_front_of

    rng = np.random.default_rng(5)
    poses = [(0.0, 50.0, 0.0), (0.0, 47.0, 0.0)]  # hidden (far), nearer
    kp, boxes = synth(camera, poses, ["car", "car"], rng, noise_px=0.5)
    scores = np.ones((2, 12))
    behind = in_front_of(kp, boxes)
    assert behind[0, :8].all() and not behind[0, 8:].any() and not behind[1].any()
    mistaken = kp.copy()
    mistaken[0, behind[0]] = kp[1, behind[0]]  # placed on the nearer car's
    trusted = localize(camera, mistaken, scores, ["car", "car"], boxes)
    drop = in_front_of(mistaken, boxes)
    np.testing.assert_array_equal(drop, behind)
    cleaned = mistaken.copy()
    cleaned[drop] = np.nan
    fixed = localize(camera, cleaned, scores, ["car", "car"], boxes)
    err_trusted = np.hypot(*(trusted.xy[0] - poses[0][:2]))
    err_fixed = np.hypot(*(fixed.xy[0] - poses[0][:2]))
    assert fixed.from_keypoints[0]
    # measured: 2.23 m trusted, 0.08 m with the keypoints dropped
    assert err_fixed < 0.3, err_fixed
    assert err_trusted > 1.5, err_trusted
    np.testing.assert_allclose(fixed.xy[1], poses[1][:2], atol=0.3)


def body_boxes(camera, shape, poses, bottom=719.0):
    """Boxes (N, 4) of the projected bodies (L x W x H cuboids) of ``shape`` at poses
    (x, y, ψ) of the footprint centre, cut at row ``bottom``."""
    boxes = []
    for x, y, psi in poses:
        fwd = np.array([np.cos(psi), np.sin(psi)])
        right = np.array([np.sin(psi), -np.cos(psi)])
        corners = [np.r_[np.array([x, y]) + a * shape.length_m / 2 * fwd
                         + b * shape.width_m / 2 * right, z]
                   for a in (-1, 1) for b in (-1, 1) for z in (0.0, shape.height_m)]
        uv = camera.project(np.array(corners))
        boxes.append([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(),
                      min(uv[:, 1].max(), bottom)])
    return np.array(boxes)


def test_box_top_fix_places_a_vehicle_cut_by_the_bottom_border(camera) -> None:
    # cars just below the camera, their boxes (the projected bodies) cut by the bottom
    # border of a 1280x720 picture: the top edge still places them
    from calibration.templates import TEMPLATES
    from rsu.localize import BOX_DEPTH_FACTOR, box_top_fix

    car = TEMPLATES["car"]
    poses = [(1.75, 12.0, np.pi / 2), (-1.75, 11.0, -np.pi / 2), (4.0, 12.5, np.pi / 2)]
    boxes = body_boxes(camera, car, poses)
    assert np.all(boxes[:, 3] == 719)  # all three cut
    n = len(poses)
    dims = [np.full(n, v) for v in (car.length_m, car.width_m, car.height_m)]
    heading = np.array([p[2] for p in poses])
    truth = np.array(poses)[:, :2]
    fix, ok = box_top_fix(camera, boxes, *dims, heading, 720)
    assert np.all(ok)
    err = np.linalg.norm(fix - truth, axis=1)
    # the far top edge lies L/2 beyond the centre, the depth factor takes π/8 L off it:
    # (1/2 − π/8) L = 0.53 m farther for a car seen along its axis
    assert np.all(err < 0.7), err
    assert np.all(err > 0.3), err
    gap = (0.5 - BOX_DEPTH_FACTOR) * car.length_m
    np.testing.assert_allclose(np.linalg.norm(fix[:2] - truth[:2], axis=1), gap, atol=0.1)
    # without a heading, a quarter of length + width (1.68 m, where the along-axis view's
    # far edge is 2.44 m beyond the centre): 0.87-1.01 m
    blind, ok = box_top_fix(camera, boxes, *dims, np.full(n, np.nan), 720)
    assert np.all(ok)
    assert np.all(np.linalg.norm(blind - truth, axis=1) < 1.1)
    # a bus taken for a car: its top meets the ray at a car's height metres too far,
    # where a car would look far narrower than the box — implausible, with a heading or
    # without one
    bus = TEMPLATES["bus"]
    bus_boxes = body_boxes(camera, bus, poses)
    wrong, ok = box_top_fix(camera, bus_boxes, *dims, heading, 720)
    assert np.all(np.linalg.norm(wrong - truth, axis=1) > 3.0) and not np.any(ok)
    assert not np.any(box_top_fix(camera, bus_boxes, *dims, np.full(n, np.nan), 720)[1])
    right, ok = box_top_fix(camera, bus_boxes, np.full(n, bus.length_m),
                            np.full(n, bus.width_m), np.full(n, bus.height_m), heading, 720)
    # with its own size it is plausible and nearer, though a 12 m body this close is
    # placed only to 2-3 m (its box's top-centre is not above its axis)
    assert np.all(ok)
    near = np.linalg.norm(right - truth, axis=1)
    assert np.all(near < 0.6 * np.linalg.norm(wrong - truth, axis=1)) and np.all(near < 3.5)
    with pytest.raises(InputError, match="height"):
        box_top_fix(camera, boxes, *dims[:2], np.ones(2), heading, 720)


def test_hidden_feet_flags_a_box_whose_bottom_a_nearer_box_covers() -> None:
    from rsu.localize import hidden_feet

    far = [200.0, 100.0, 240.0, 130.0]  # bottom-centre (220, 130)
    near = [180.0, 120.0, 300.0, 200.0]  # covers it, bottom 70 px lower
    aside = [250.0, 120.0, 360.0, 200.0]  # as near, but beside the far box's foot
    assert hidden_feet(np.array([far, near])).tolist() == [True, False]
    assert hidden_feet(np.array([far, aside])).tolist() == [False, False]
    # about the same depth: neither hides the other
    level = [180.0, 120.0, 300.0, 131.0]
    assert not hidden_feet(np.array([far, level])).any()
    # a nearer box whose top edge the foot sits on (within 5 % of the far box's height):
    # the far box may be the part of its vehicle above the nearer one's roof
    touching = [180.0, 131.0, 300.0, 200.0]
    assert hidden_feet(np.array([far, touching]))[0]
    assert not hidden_feet(np.array([far, touching]), margin=0.0)[0]
    # one whose top lies below the foot: the far vehicle's wheels are in sight...
    below = [180.0, 133.0, 300.0, 200.0]
    assert not hidden_feet(np.array([far, below])).any()
    # ... unless the gap is within above_px (a detector's box edges are a few pixels off)
    assert hidden_feet(np.array([far, below]), above_px=3.0).tolist() == [True, False]
    assert not hidden_feet(np.array([far, below]), above_px=2.5).any()
    assert hidden_feet(np.zeros((0, 4))).shape == (0,)
    assert not hidden_feet(np.array([far])).any()
    with pytest.raises(InputError, match="margin"):
        hidden_feet(np.array([far, near]), margin=1.0)
    with pytest.raises(InputError, match="above_px"):
        hidden_feet(np.array([far, near]), above_px=-1.0)


def test_a_car_whose_wheels_a_nearer_truck_hides_is_flagged_and_its_box_fix_is_off(
        camera) -> None:
    # a car 100-115 m out driving up behind a truck that stands 60 m out in its lane: its
    # box is the part above the truck's roof, whose bottom edge is the truck's
    from calibration.templates import TEMPLATES
    from rsu.localize import _box_fix, hidden_feet

    car, truck = TEMPLATES["car"], TEMPLATES["truck"]
    ys = np.array([100.0, 107.0, 115.0])
    truth = np.column_stack([np.zeros(3), ys])
    stopped = body_boxes(camera, truck, [(0.0, 60.0, -np.pi / 2)])[0]
    cars = body_boxes(camera, car, truth_poses(ys), bottom=stopped[1])
    whole = body_boxes(camera, car, truth_poses(ys))
    # the wheels hidden, the roof in sight
    assert np.all(cars[:, 3] < whole[:, 3] - 1) and np.all(cars[:, 1] < cars[:, 3] - 3)
    for c in cars:
        assert hidden_feet(np.array([c, stopped])).tolist() == [True, False]
    heading = np.full(3, -np.pi / 2)  # coming towards the camera
    by_bottom = _box_fix(camera, cars, np.full(3, car.length_m), np.full(3, car.width_m),
                         heading)
    # the ray through the truck's roof line meets the road behind the car, the farther
    # the more of it is hidden: measured 19.7 / 12.7 / 4.7 m
    err = np.linalg.norm(by_bottom - truth, axis=1)
    assert np.all(err > 4.0) and err[0] > err[1] > err[2], err


def truth_poses(ys):
    return [(0.0, float(y), -np.pi / 2) for y in ys]
