from __future__ import annotations

import math

import numpy as np
import pytest

from rsu.errors import ConfigError, InputError
from rsu.track.smoothing_baseline import SmoothingBaseline, refine_trajectory


def test_offline_refinement_known_answers():
    """Noise-free straight line at 8 m/s, 30° from +x, accelerating 1 m/s², 25 fps.
    Sub-sampling every 5th of 100 points gives 20 samples, the 3-window leaves 18;
    interior speeds, headings and accelerations are exact (central differences of a
    quadratic)."""
    t = np.arange(100) / 25
    d = 8 * t + 0.5 * t**2
    u = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    r = refine_trajectory(t, d[:, None] * u)
    assert len(r.t) == 18
    np.testing.assert_allclose(r.t[0], t[5])  # mean of samples 0, 5, 10
    inner = slice(1, -1)
    np.testing.assert_allclose(r.speed[inner], 8 + r.t[inner], atol=1e-9)
    np.testing.assert_allclose(r.heading, math.radians(30), atol=1e-9)
    np.testing.assert_allclose(r.accel[2:-2], 1.0, atol=1e-9)


def test_offline_smoothing_reduces_noise():
    rng = np.random.default_rng(0)
    t = np.arange(250) / 25
    truth = np.column_stack([10 * t, np.zeros_like(t)])
    r = refine_trajectory(t, truth + rng.normal(0, 0.3, truth.shape))
    raw_speed = (
        np.linalg.norm(np.diff(truth + rng.normal(0, 0.3, truth.shape), axis=0), axis=1) * 25
    )
    assert np.std(r.speed) < 0.2 * np.std(raw_speed)
    assert abs(np.mean(r.speed) - 10) < 0.3


def test_online_baseline_lags_and_is_exact_without_noise():
    """Online on the same 8 m/s line (no acceleration): speed and heading exact once
    ready; the reported position is the mean of the last three samples (frames k-10,
    k-5, k when k is a sampled frame), i.e. 5 frames behind."""
    b = SmoothingBaseline()
    states = []
    for k in range(60):
        states.append(b.update(k / 25, [8 * k / 25, 0.0]))
    assert not states[14].speed_mps  # needs two smoothed points: 4 samples = frame 15
    s = states[55]
    assert b.ready and s.speed_mps == pytest.approx(8.0)
    assert s.heading_rad == pytest.approx(0.0)
    assert s.x == pytest.approx(8 * 50 / 25)  # mean of frames 45, 50, 55
    assert s.accel_mps2 == pytest.approx(0.0, abs=1e-9)
    assert math.isnan(s.speed_std_mps)
    assert b.predict(3.0).t == 3.0


def test_baseline_errors():
    with pytest.raises(ConfigError, match="step and window"):
        SmoothingBaseline(step=0)
    with pytest.raises(InputError, match="too short"):
        refine_trajectory(np.arange(10), np.zeros((10, 2)))
    with pytest.raises(InputError, match=r"\(10, 2\)"):
        refine_trajectory(np.arange(10), np.zeros((10, 3)))
    b = SmoothingBaseline()
    b.update(1.0, [0, 0])
    with pytest.raises(InputError, match="backwards"):
        b.update(0.5, [0, 0])
