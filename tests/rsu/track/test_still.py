"""Standing still by appearance (rsu/track/still.py): known shifts, blank and unrelated
patches, a box that jumps over a parked car, a car creeping or driving off."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rsu.errors import ConfigError
from rsu.preprocess import rigid_transform
from rsu.track.still import PatchStillness, cut_patch, patch_shift

RNG = np.random.default_rng(7)
#: a textured "car": smoothed noise, 50 × 30 px
CAR = cv2.GaussianBlur(RNG.uniform(0, 255, (30, 50)).astype(np.float32), (0, 0), 2.0)
#: a road with a little texture of its own
ROAD = (90 + RNG.normal(0, 2, (240, 320))).astype(np.float32)


def scene(x: float, y: float = 100.0, noise: float = 3.0, seed: int = 0) -> np.ndarray:
    """The road with the car's top-left corner at (x, y) (sub-pixel), sensor noise on top."""
    m = np.float32([[1, 0, x], [0, 1, y]])
    car = cv2.warpAffine(CAR, m, (320, 240))
    mask = cv2.warpAffine(np.ones_like(CAR), m, (320, 240))
    img = ROAD * (1 - mask) + car * mask
    img += np.random.default_rng(seed).normal(0, noise, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("dx, dy", [(0.0, 0.0), (2.0, 0.0), (0.0, 3.0), (0.0, -4.0),
                                    (1.5, 1.0), (-5.0, 0.0)])
def test_patch_shift_recovers_a_known_shift(dx, dy) -> None:
    box = np.array([100, 100, 150, 130], float)
    then = cut_patch(scene(100, 100, seed=1), box)[0]
    now = cut_patch(scene(100 + dx, 100 + dy, seed=2), box)[0]
    got_dx, got_dy, resp = patch_shift(then, now)
    # the part of the car that left the patch pulls the estimate towards 0: within 0.5 px
    # or a fifth of the shift (4 px up: measured 3.25)
    tol = max(0.5, 0.2 * np.hypot(dx, dy))
    assert got_dx == pytest.approx(dx, abs=tol) and got_dy == pytest.approx(dy, abs=tol)
    assert resp > 0.5


def test_a_shift_it_cannot_find_comes_with_a_low_response() -> None:
    # 3 px up on this texture: the correlation's peak is lost (found at (-6, 6)), but
    # it says so by its response, so the test never reads it as "still"
    box = np.array([100, 100, 150, 130], float)
    then = cut_patch(scene(100, 100, seed=1), box)[0]
    now = cut_patch(scene(100, 97, seed=2), box)[0]
    dx, dy, resp = patch_shift(then, now)
    assert np.hypot(dx, dy - -3.0) > 1.0 and resp < PatchStillness.min_response


def test_blank_and_noise_patches_do_not_read_as_still() -> None:
    flat = np.full((30, 50), 90, np.float32)
    assert patch_shift(flat, flat)[2] < 0.1  # a blank road says nothing
    rng = np.random.default_rng(3)
    passed = 0
    for _ in range(300):
        a = (flat + rng.normal(0, 3, flat.shape)).astype(np.float32)
        b = (flat + rng.normal(0, 3, flat.shape)).astype(np.float32)
        dx, dy, resp = patch_shift(a, b)
        passed += resp >= PatchStillness.min_response and np.hypot(dx, dy) <= 1.5
    # noise alone: responses up to ~0.6, but at a random shift (measured 0 of 300)
    assert passed <= 3
    with pytest.raises(ValueError, match="shape"):
        patch_shift(a, a[:20])


def test_cut_patch_shrinks_big_boxes_and_refuses_tiny_ones() -> None:
    img = np.zeros((720, 1280), np.uint8)
    patch, scale = cut_patch(img, np.array([100, 100, 356, 228]))
    assert patch.shape == (32, 64) and scale == pytest.approx(4.0)
    assert cut_patch(img, np.array([10, 10, 16, 30])) is None  # 6 px wide
    assert cut_patch(img, np.array([-20, 700, 30, 730])) is not None  # clipped to the image


def _run(xs, boxes, to_refs=None, **kw) -> list[bool]:
    test = PatchStillness(**kw)
    out = []
    for k, (x, box) in enumerate(zip(xs, boxes, strict=True)):
        t = k / 25.0
        img = scene(x, seed=k)
        out.append(test.observe(t, img, box, None if to_refs is None else to_refs[k]))
    return out


def test_a_parked_car_under_a_jumping_box_stands_still() -> None:
    # the box's bottom jumps 6 px every other frame (what fails the box test), the car
    # does not move
    boxes = [np.array([100, 100, 150, 130 + 6.0 * (k % 2)]) for k in range(50)]
    got = _run([100.0] * 50, boxes, tol_px=1.5)
    assert not any(got[:20])  # no snapshot a window old yet (1 s at 25 fps)
    assert all(got[30:])


@pytest.mark.parametrize("px_per_s, still", [(0.3, True), (3.0, False), (20.0, False),
                                             (60.0, False)])
def test_a_moving_car_does_not_stand_still(px_per_s, still) -> None:
    xs = [100 + px_per_s * k / 25 for k in range(50)]
    boxes = [np.array([x, 100, x + 50, 130]) for x in xs]
    got = _run(xs, boxes, tol_px=1.5)
    # a correlation that loses its peak for a frame (1 of 20 measured) says "not still":
    # a parked car then gets no zero-velocity update for that frame, nothing worse
    assert (np.mean(got[30:]) >= 0.9) if still else not any(got[30:])


def test_camera_sway_is_followed_through_the_stabilisation() -> None:
    # the whole picture moves 4 px over the second (pole sway); the stabilisation says
    # so (this frame → the reference); the car itself is parked
    shifts = [4.0 * k / 50 for k in range(50)]
    xs = [100 + s for s in shifts]
    boxes = [np.array([x, 100, x + 50, 130]) for x in xs]
    to_refs = [rigid_transform(0.0, (-s, 0.0), (160, 120)) for s in shifts]
    assert all(_run(xs, boxes, to_refs, tol_px=1.5)[30:])
    assert not any(_run(xs, boxes, None, tol_px=1.5)[30:])  # without it: 3-4 px "moved"


def test_a_gap_in_sight_starts_anew() -> None:
    test = PatchStillness(tol_px=1.5)
    box = np.array([100, 100, 150, 130])
    for k in range(30):
        test.observe(k / 25, scene(100, seed=k), box)
    assert test.observe(30 / 25, scene(100, seed=30), box)
    # unseen for 1.5 s: the snapshots are of another stretch of sight
    assert not test.observe(2.7, scene(100, seed=31), box)


def test_bad_settings_are_named() -> None:
    with pytest.raises(ConfigError, match="every_s"):
        PatchStillness(window_s=0.5, every_s=1.0)
    with pytest.raises(ConfigError, match="tol_px"):
        PatchStillness(tol_px=0.0)


def test_displacement_measures_the_picture_not_the_box() -> None:
    # the car drives at 20 px/s; its box jitters ±3 px at random: the picture's
    # displacement over 0.4 s is 8 px to a fraction of a pixel all the same
    rng = np.random.default_rng(5)
    test = PatchStillness(tol_px=1.5)
    got = []
    for k in range(50):
        t = k / 25.0
        x = 100 + 20.0 * t
        box = np.array([x, 100, x + 50, 130]) + rng.uniform(-3, 3, 4)
        img = scene(x, seed=k)
        test.observe(t, img, box)
        d = test.displacement(t, img, box, lag_s=0.4)
        if k < 5:
            assert d is None  # no snapshot 0.2-0.6 s old yet
        elif d is not None:
            p_then, p_now, dt = d
            got.append(((p_now - p_then)[0] / dt, (p_now - p_then)[1] / dt))
    vel = np.array(got)
    assert len(vel) >= 40
    assert np.median(vel[:, 0]) == pytest.approx(20.0, abs=0.5)  # px/s
    assert np.percentile(np.abs(vel[:, 0] - 20.0), 90) < 2.0  # the box alone: ±15 px/s
    assert np.percentile(np.abs(vel[:, 1]), 90) < 2.0


def test_displacement_follows_the_stabilisation() -> None:
    # a parked car, the picture moving 4 px/s with the pole: in the reference frame's
    # pixels the displacement is (nearly) nil; in the raw frame's it is the sway
    stab, raw = PatchStillness(tol_px=1.5), PatchStillness(tol_px=1.5)
    for k in range(25):
        t, s = k / 25.0, 4.0 * k / 25.0
        box = np.array([100 + s, 100, 150 + s, 130])
        img = scene(100 + s, seed=k)
        to_ref = rigid_transform(0.0, (-s, 0.0), (160, 120))
        stab.observe(t, img, box, to_ref)
        raw.observe(t, img, box)
        d_stab = stab.displacement(t, img, box, to_ref)
        d_raw = raw.displacement(t, img, box)
    speed = [np.hypot(*(d[1] - d[0])) / d[2] for d in (d_stab, d_raw)]
    assert speed[0] < 2.0  # measured 1.7 px/s (0.6 px of correlation error in 0.36 s)
    assert speed[1] == pytest.approx(4.0, abs=1.5)
