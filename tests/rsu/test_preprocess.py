from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from rsu.errors import ConfigError, InputError
from rsu.preprocess import (
    ContrastEnhancer,
    Preprocessor,
    Stabilizer,
    apply_transform,
    fit_rigid,
    invert_transform,
    mean_luminance,
    rigid_transform,
)


def _texture(h: int = 480, w: int = 640, seed: int = 0) -> np.ndarray:
    """Blurred noise: corners everywhere, smooth enough for sub-pixel tracking."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.float32), (0, 0), 2.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def _grid(w: int = 640, h: int = 480) -> np.ndarray:
    return np.array([[x, y] for x in np.linspace(0, w, 9) for y in np.linspace(0, h, 7)])


# --- contrast -----------------------------------------------------------------------
def test_mean_luminance_known_values():
    assert mean_luminance(np.full((40, 40, 3), 100, np.uint8)) == pytest.approx(100, abs=0.5)
    assert mean_luminance(np.full((40, 40), 30, np.uint8)) == pytest.approx(30)


def test_clahe_auto_applies_only_when_dark():
    rng = np.random.default_rng(1)
    dark = (rng.random((120, 160, 3)) * 40).astype(np.uint8)  # mean ≈ 20
    bright = np.clip(dark.astype(int) + 150, 0, 255).astype(np.uint8)  # mean ≈ 170
    dark_before = dark.copy()
    enh = ContrastEnhancer("auto", dark_threshold=70)
    d, b = enh.apply(dark), enh.apply(bright)
    assert d.applied and not b.applied
    assert b.image is bright  # untouched frame passed through
    # CLAHE widens the dark frame's luminance spread
    lum = cv2.cvtColor(d.image, cv2.COLOR_BGR2LAB)[:, :, 0]
    lum0 = cv2.cvtColor(dark, cv2.COLOR_BGR2LAB)[:, :, 0]
    assert lum.std() > 1.5 * lum0.std()
    assert d.mean_luminance == pytest.approx(mean_luminance(dark))
    np.testing.assert_array_equal(dark, dark_before)  # input not modified


def test_clahe_modes_and_colour_kept():
    img = np.zeros((64, 64, 3), np.uint8)
    img[:, :32] = (40, 10, 10)  # dark blue-ish half
    img[:, 32:] = (10, 10, 50)  # dark red-ish half
    on = ContrastEnhancer("on").apply(img)
    off = ContrastEnhancer("off").apply(img)
    assert on.applied and not off.applied and off.image is img
    # only L changes: the hue order of the two halves survives
    assert on.image[10, 5, 0] > on.image[10, 5, 2] and on.image[10, 50, 2] > on.image[10, 50, 0]
    grey = ContrastEnhancer("on").apply(img[:, :, 0].copy())
    assert grey.image.ndim == 2


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"mode": "sometimes"}, "mode"),
        ({"dark_threshold": 300}, "dark_threshold"),
        ({"clip_limit": 0}, "clip_limit"),
        ({"tile_grid": 0}, "tile_grid"),
    ],
)
def test_enhancer_config_errors_name_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        ContrastEnhancer(**kwargs)


def test_bad_frame_rejected():
    with pytest.raises(InputError, match="uint8"):
        mean_luminance(np.zeros((10, 10), np.float32))
    with pytest.raises(InputError, match="shape"):
        mean_luminance(np.zeros((10, 10, 4), np.uint8))


# --- rigid geometry -----------------------------------------------------------------
def test_rigid_transform_and_fit_round_trip():
    a = rigid_transform(30.0, (5, -2), center=(10, 10))
    # centre maps to itself plus the shift
    np.testing.assert_allclose(apply_transform([[10, 10]], a), [[15, 8]])
    pts = np.random.default_rng(2).random((20, 2)) * 100
    fitted = fit_rigid(pts, apply_transform(pts, a))
    np.testing.assert_allclose(fitted, a, atol=1e-9)
    np.testing.assert_allclose(
        apply_transform(apply_transform(pts, a), invert_transform(a)), pts, atol=1e-9
    )


# --- stabilisation ------------------------------------------------------------------
@pytest.mark.parametrize(("angle", "shift"), [(0.4, (3.25, -1.8)), (-0.9, (-6.6, 4.1))])
def test_stabilizer_recovers_known_rotation_and_shift(angle, shift):
    """Tolerance: 0.1 px anywhere in the image, 0.05° in angle (gftt + LK, sub-pixel)."""
    ref = _texture()
    a = rigid_transform(angle, shift, center=(320, 240))  # reference -> swayed frame
    swayed = cv2.warpAffine(
        ref, a, (640, 480), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )
    st = Stabilizer(ref)
    res = st.register(swayed)
    assert res.ok and res.n_inliers >= 100
    truth = invert_transform(a)  # swayed px -> reference px
    err = np.abs(apply_transform(_grid(), res.transform) - apply_transform(_grid(), truth))
    assert err.max() < 0.1
    assert abs(res.rotation_deg - (-angle)) < 0.05
    assert res.transform.shape == (2, 3)


def test_stabilizer_ignores_moving_object_and_handles_large_frames():
    """A 'vehicle' pasted in a different place is an outlier RANSAC rejects; a frame over
    max_side is registered at reduced size and the transform scaled back (0.1 px)."""
    ref = cv2.resize(_texture(seed=3), (1280, 960), interpolation=cv2.INTER_CUBIC)
    a = rigid_transform(0.3, (4.0, 2.5), center=(640, 480))
    swayed = cv2.warpAffine(ref, a, (1280, 960), borderMode=cv2.BORDER_REFLECT)
    patch = ref[100:300, 100:400].copy()
    swayed[500:700, 700:1000] = patch  # moved object
    res = Stabilizer(ref, max_side=640).register(swayed)
    err = np.abs(
        apply_transform(_grid(1280, 960), res.transform)
        - apply_transform(_grid(1280, 960), invert_transform(a))
    )
    assert res.ok and err.max() < 0.1


def test_orb_method_within_a_pixel():
    ref = _texture(seed=4)
    a = rigid_transform(1.0, (8.0, -5.0), center=(320, 240))
    swayed = cv2.warpAffine(ref, a, (640, 480), borderMode=cv2.BORDER_REFLECT)
    res = Stabilizer(ref, method="orb").register(swayed)
    err = np.abs(
        apply_transform(_grid(), res.transform) - apply_transform(_grid(), invert_transform(a))
    )
    assert res.ok and err.max() < 1.0


def test_stabilizer_first_frame_is_reference_and_failure_keeps_last():
    ref = _texture(seed=5)
    st = Stabilizer()
    first = st.register(ref)
    assert first.ok and np.allclose(first.transform, [[1, 0, 0], [0, 1, 0]])
    flat = np.full_like(ref, 128)  # nothing to match
    bad = st.register(flat)
    assert not bad.ok and np.allclose(bad.transform, first.transform)
    with pytest.raises(InputError, match="differs from the reference"):
        st.register(ref[:100])
    with pytest.raises(ConfigError, match="method"):
        Stabilizer(method="sift")


def test_preprocessor_combines_both():
    ref = _texture(seed=6)
    dark = (ref // 6).astype(np.uint8)
    pre = Preprocessor(ContrastEnhancer("auto"), Stabilizer(dark))
    a = rigid_transform(0.5, (2.0, 1.0), center=(320, 240))
    out = pre(cv2.warpAffine(dark, a, (640, 480), borderMode=cv2.BORDER_REFLECT))
    assert out.enhanced and out.stabilization is not None
    assert math.isclose(out.stabilization.rotation_deg, -0.5, abs_tol=0.1)
    plain = Preprocessor()(ref)
    assert not plain.enhanced and plain.stabilization is None
    np.testing.assert_array_equal(plain.transform, [[1, 0, 0], [0, 1, 0]])


def test_stabilizer_on_real_pole_camera_frames(shared_data):
    """video02 (pole camera, traffic moving): frame 0 is the reference, frame 100 (other
    vehicles everywhere) is swayed by a known 0.5° + (2, −1) px. The fixed camera's own
    drift over those 4 s is unknown but tiny, so the tolerance is 0.25 px / 0.05°
    (measured when written: 0.05 px, 0.003°)."""
    cap = cv2.VideoCapture(str(shared_data / "clips" / "video02.avi"))
    frames = [cap.read()[1] for _ in range(101)]
    cap.release()
    a = rigid_transform(0.5, (2.0, -1.0), center=(160, 120))
    swayed = cv2.warpAffine(frames[100], a, (320, 240), borderMode=cv2.BORDER_REFLECT)
    res = Stabilizer(frames[0]).register(swayed)
    err = np.abs(
        apply_transform(_grid(320, 240), res.transform)
        - apply_transform(_grid(320, 240), invert_transform(a))
    )
    assert res.ok and err.max() < 0.25
    assert abs(res.rotation_deg + 0.5) < 0.05
