"""The interacting-multiple-model ground filter against its two models alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rsu.errors import ConfigError, InputError
from rsu.track import GroundIMM, GroundKalman, create_motion_filter

FPS = 25.0
NOISE_M = 0.5


def _drive(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """12 s along x: 15 m/s cruise, 2 s braking at 4 m/s², cruise, 1.6 s pulling away at
    2 m/s², cruise; fixes with 0.5 m noise. Returns t, fixes (N, 2), speed, accel."""
    rng = np.random.default_rng(seed)
    t = np.arange(300) / FPS
    acc = np.where((t >= 4.0) & (t < 6.0), -4.0, np.where((t >= 8.0) & (t < 9.6), 2.0, 0.0))
    speed = 15.0 + np.concatenate([[0.0], np.cumsum(acc[:-1]) / FPS])
    x = np.concatenate([[0.0], np.cumsum(speed[:-1]) / FPS])
    fixes = np.column_stack([x, np.zeros_like(x)]) + rng.normal(0, NOISE_M, (len(t), 2))
    return t, fixes, speed, acc


def _run(make) -> dict[str, float]:
    out = []
    for seed in range(5):
        t, fixes, speed, acc = _drive(seed)
        f = make()
        st = [f.update(ti, zi, NOISE_M) for ti, zi in zip(t, fixes, strict=True)]
        sp = np.array([s.speed_mps for s in st])
        ac = np.array([s.accel_mps2 for s in st])
        err = np.abs(sp - speed)
        cruise = (t >= 1.0) & (t < 4.0)
        moving = t >= 4.0
        braking = (t >= 5.0) & (t < 6.0)
        out.append([err[cruise].mean(), err[moving].mean(), np.abs(ac - acc)[t >= 1.0].mean(),
                    ac[braking].mean()])
    return dict(zip(("cruise", "manoeuvres", "accel", "accel_braking"),
                    np.mean(out, axis=0).tolist(), strict=True))


def test_imm_follows_a_cruise_more_quietly_and_the_manoeuvres_as_well_as_ca() -> None:
    """Cruise, brake, cruise, pull away (25 fps, 0.5 m fixes, 5 seeds). The constant-
    acceleration filter turns position noise into speed noise while the car cruises; the
    IMM's quiet constant-velocity model takes over there, and its lively constant-
    acceleration one through the manoeuvres. Measured when written: speed MAE cruise
    0.18 against 0.35 m/s, through the manoeuvres 0.63 against 0.77, acceleration 0.99
    against 1.27 m/s², the mean acceleration in the second second of braking −3.36 m/s²
    against −3.29 (true −4)."""
    ca = _run(lambda: GroundKalman("ca", gate=3.0))
    imm = _run(lambda: GroundIMM(gate=3.0))
    assert imm["cruise"] < 0.8 * ca["cruise"], (imm, ca)
    assert imm["manoeuvres"] < ca["manoeuvres"], (imm, ca)
    assert imm["accel"] < ca["accel"], (imm, ca)
    assert -4.5 < imm["accel_braking"] < -3.0, imm


def test_the_mode_probabilities_say_which_model_fits() -> None:
    t, fixes, _, _ = _drive(0)
    f = GroundIMM(gate=3.0)
    mu_ca = []
    for ti, zi in zip(t, fixes, strict=True):
        f.update(ti, zi, NOISE_M)
        mu_ca.append(f.mu[1])
    mu_ca = np.array(mu_ca)
    assert mu_ca[(t >= 2.0) & (t < 4.0)].mean() < 0.35  # cruising: constant velocity
    assert mu_ca[(t >= 4.5) & (t < 6.0)].mean() > 0.6  # braking: constant acceleration
    assert math.isclose(float(np.sum(f.mu)), 1.0)


def test_imm_restarts_holds_still_and_predicts_like_the_kalman_filter() -> None:
    """The gate-run restart, the zero-velocity update and a prediction through a missed
    frame work on the mixture as on one filter (cf. test_kalman)."""
    rng = np.random.default_rng(3)
    f = create_motion_filter("kalman-imm", gate=3.0, reset_after_s=0.5)
    assert isinstance(f, GroundIMM) and f.model == "imm"
    t = 0.0
    for k in range(100):  # standing at the origin
        t = k / FPS
        f.update(t, rng.normal(0, 0.2, 2), 0.2)
        s = f.hold_still()
    assert s.speed_mps < 0.05 and math.hypot(s.x, s.y) < 0.1
    errs = []
    for _ in range(60):  # the track now holds a car 4 m away
        t += 1 / FPS
        f.update(t, np.array([-4.0, 0.0]) + rng.normal(0, 0.2, 2), 0.2)
        s = f.hold_still()
        errs.append(math.hypot(s.x + 4.0, s.y))
    assert f.n_resets == 1 and max(errs[int(0.6 * FPS):]) < 0.3
    p = f.predict(t + 0.5)
    assert math.hypot(p.x - s.x, p.y - s.y) < 0.1 and p.pos_std_m > s.pos_std_m
    with pytest.raises(InputError, match="backwards"):
        f.predict(t)
    with pytest.raises(ConfigError, match="switch_time_s"):
        GroundIMM(switch_time_s=0.0)
    with pytest.raises(ConfigError, match="q"):
        GroundIMM(q=(0.0, 1.0))
