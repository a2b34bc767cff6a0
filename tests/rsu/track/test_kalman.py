from __future__ import annotations

import math

import numpy as np
import pytest

from rsu.errors import ConfigError, InputError
from rsu.track import MOTION_FILTERS, create_motion_filter
from rsu.track.kalman import GroundKalman

FPS = 25.0
DURATION = 12.0
NOISE_M = 0.3
SETTLE_S = 2.0  # errors are measured after the filters' start-up transient


def _trajectory():
    """Constant-acceleration path: v0 = (12, 4) m/s (45.5 km/h), a = (-1.2, 0.8) m/s²;
    the vehicle slows and turns (heading 18° → 77°) — speed, heading and the
    longitudinal acceleration all change over the 12 s."""
    t = np.arange(int(DURATION * FPS)) / FPS
    v0, a = np.array([12.0, 4.0]), np.array([-1.2, 0.8])
    pos = v0 * t[:, None] + 0.5 * a * t[:, None] ** 2
    vel = v0 + a * t[:, None]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    accel = (vel @ a) / speed
    return t, pos, speed, heading, accel


def _angle_err(a, b):
    return np.abs((a - b + np.pi) % (2 * np.pi) - np.pi)


def _errors(name: str, seeds=range(5)):
    """Mean absolute speed (m/s), heading (deg) and acceleration (m/s²) errors over the
    seeds, and the fraction of frames where |speed error| < 2σ (CA/CV only)."""
    t, pos, speed, heading, accel = _trajectory()
    k = t >= SETTLE_S
    rows = []
    for seed in seeds:
        z = pos + np.random.default_rng(seed).normal(0, NOISE_M, pos.shape)
        f = create_motion_filter(name)
        states = [f.update(ti, zi, NOISE_M) for ti, zi in zip(t, z, strict=True)]
        sp = np.array([s.speed_mps for s in states])
        hd = np.array([s.heading_rad for s in states])
        ac = np.array([s.accel_mps2 for s in states])
        sd = np.array([s.speed_std_mps for s in states])
        rows.append(
            [
                np.mean(np.abs(sp - speed)[k]),
                math.degrees(np.mean(_angle_err(hd, heading)[k])),
                np.mean(np.abs(ac - accel)[k]),
                np.mean((np.abs(sp - speed) < 2 * sd)[k]),
            ]
        )
    return np.mean(rows, axis=0)


@pytest.fixture(scope="module")
def errors():
    return {name: _errors(name) for name in MOTION_FILTERS}


def test_constant_acceleration_track_within_tolerances(errors):
    """25 fps, 0.3 m position noise, 5 noise seeds. Tolerances: CA speed MAE < 0.35 m/s
    (1.26 km/h), heading MAE < 2°, longitudinal acceleration MAE < 0.5 m/s²; CV (which
    lags an accelerating vehicle) speed < 0.5 m/s, heading < 3.5°; the IMM of the two
    in between. Measured when written:
    CA 0.23 m/s, 1.3°, 0.28 m/s²; CV 0.32 m/s, 2.3°; seed-003 baseline 0.55 m/s, 3.6°,
    3.6 m/s²."""
    ca, cv, imm = errors["kalman-ca"], errors["kalman-cv"], errors["kalman-imm"]
    assert ca[0] < 0.35 and ca[1] < 2.0 and ca[2] < 0.5
    assert cv[0] < 0.5 and cv[1] < 3.5
    # the mixture, on a track its constant-acceleration model fits exactly: between the
    # two (measured 0.27 m/s, 1.9°, 0.36 m/s²)
    assert imm[0] < 0.3 and imm[1] < 2.5 and imm[2] < 0.45


def test_kalman_beats_seed003_baseline(errors):
    """The CA filter is better than the seed-003 refinement on speed, heading and
    acceleration on the same noisy track (online comparison, both at the current frame)."""
    ca, base = errors["kalman-ca"], errors["seed003"]
    assert ca[0] < 0.7 * base[0]
    assert ca[1] < 0.7 * base[1]
    assert ca[2] < 0.5 * base[2]
    assert errors["kalman-ca"][0] < errors["kalman-cv"][0]


def test_reported_speed_uncertainty_is_consistent(errors):
    """|speed error| < 2σ on 85-100 % of frames (95 % if the σ were exact; first-order
    propagation and the filter's conservative process noise make it a little wide)."""
    assert 0.85 <= errors["kalman-ca"][3] <= 1.0
    assert 0.85 <= errors["kalman-cv"][3] <= 1.0
    assert 0.85 <= errors["kalman-imm"][3] <= 1.0


def test_irregular_time_steps_and_predict():
    """Constant velocity (10, 0) m/s sampled at irregular times without noise: the filter
    converges to the exact velocity; predict() extrapolates without a measurement."""
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.02, 0.12, 200))
    kf = GroundKalman("cv", pos_std_m=0.05)
    for ti in t:
        s = kf.update(ti, [10.0 * ti, 5.0])
    assert s.speed_mps == pytest.approx(10.0, abs=0.02)
    assert s.heading_rad == pytest.approx(0.0, abs=1e-3)
    assert math.isinf(s.accel_std_mps2) and s.accel_mps2 == 0.0
    p = kf.predict(t[-1] + 1.0)
    assert p.x == pytest.approx(10.0 * (t[-1] + 1.0), abs=0.05)
    assert p.pos_std_m > s.pos_std_m  # uncertainty grows without measurements
    with pytest.raises(InputError, match="backwards"):
        kf.update(t[0], [0, 0])


def test_heading_convention_and_stationary_object():
    kf = GroundKalman("ca")
    for k in range(50):
        s = kf.update(k / 25, [0.0, 2.0 * k / 25])  # moving along +y at 2 m/s
    assert s.heading_rad == pytest.approx(math.pi / 2, abs=0.02)  # atan2(vy, vx)
    still = GroundKalman("ca")
    for k in range(50):
        s = still.update(k / 25, [3.0, 4.0])
    assert s.speed_mps < 0.3 and s.heading_std_rad == pytest.approx(math.pi)


def test_measurement_covariance_and_errors():
    kf = GroundKalman("ca")
    kf.update(0.0, [0, 0], np.diag([0.01, 4.0]))
    s = kf.state()
    assert s.cov[0, 0] == pytest.approx(0.01) and s.cov[1, 1] == pytest.approx(4.0)
    with pytest.raises(InputError, match=r"\(2, 2\)"):
        kf.update(0.1, [0, 0], np.eye(3))
    with pytest.raises(InputError, match="2 finite numbers"):
        kf.update(0.1, [np.nan, 0])
    with pytest.raises(InputError, match="before the first update"):
        GroundKalman().predict(1.0)
    with pytest.raises(ConfigError, match="motion model"):
        GroundKalman("singer")
    with pytest.raises(ConfigError, match="valid: kalman-ca, kalman-cv, kalman-imm, seed003"):
        create_motion_filter("particle")


def test_innovation_gate_damps_an_outlier_and_follows_a_real_jump():
    """A stationary object fixed to 0.1 m, then one fix 5 m off: the gated filter (3σ)
    moves a few times less than the plain one. When the object really is elsewhere from
    then on, the gated filter is within 0.3 m of it after 2 s (its covariance grows while
    the fixes disagree)."""
    rng = np.random.default_rng(7)
    plain, gated = GroundKalman("cv"), GroundKalman("cv", gate=3.0)
    t = 0.0
    for k in range(50):
        t = k / 10
        z = rng.normal(0.0, 0.1, 2)
        plain.update(t, z, 0.1)
        gated.update(t, z, 0.1)
    assert gated.n_gated <= 2  # 3σ: an in-distribution fix is rarely down-weighted
    before = gated.n_gated
    t += 0.1
    sp, sg = plain.update(t, [5.0, 0.0], 0.1), gated.update(t, [5.0, 0.0], 0.1)
    jump_plain, jump_gated = math.hypot(sp.x, sp.y), math.hypot(sg.x, sg.y)
    assert gated.n_gated == before + 1
    assert jump_gated < jump_plain / 3, (jump_gated, jump_plain)
    for _ in range(20):
        t += 0.1
        s = gated.update(t, np.array([5.0, 0.0]) + rng.normal(0.0, 0.1, 2), 0.1)
    assert math.hypot(s.x - 5.0, s.y) < 0.3, s
    with pytest.raises(ConfigError, match="gate"):
        GroundKalman(gate=0.0)


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_a_filter_whose_fixes_stay_outside_the_gate_starts_again_at_them(model) -> None:
    """A track that took over another road user: its filter is sure of a car standing
    still (fixes σ 0.2 m, zero-velocity updates), while the fixes now put the car it holds
    4 m away. The gate alone lets it creep (3 m off after 2.4 s); with ``reset_after_s``
    0.5 it starts again at the fixes and is within 0.3 m of them from 0.6 s on. An
    isolated outlier still only nudges a settled filter."""
    def run(reset: float | None) -> tuple[GroundKalman, list[float], list[bool]]:
        rng = np.random.default_rng(3)
        kf = GroundKalman(model, gate=3.0, reset_after_s=reset)
        t = 0.0
        for k in range(100):  # the old vehicle, standing at the origin
            t = k / FPS
            kf.update(t, rng.normal(0, 0.2, 2), 0.2)
            kf.hold_still()
        errs, disputed = [], []
        for _ in range(60):  # the one the track holds now, 4 m behind
            t += 1 / FPS
            kf.update(t, np.array([-4.0, 0.0]) + rng.normal(0, 0.2, 2), 0.2)
            disputed.append(kf.disputed)
            s = kf.hold_still()
            errs.append(math.hypot(s.x + 4.0, s.y))
        return kf, errs, disputed

    creep, errs_creep, disputed_creep = run(None)
    reset, errs_reset, disputed_reset = run(0.5)
    assert creep.n_resets == 0 and errs_creep[-1] > 2.5, errs_creep[-1]
    assert reset.n_resets == 1
    assert max(errs_reset[int(0.6 * FPS):]) < 0.3, errs_reset
    # the filter says its fixes disagree with it: from the first fix 4 m off for as long
    # as the gate holds them off, and until its restart on them
    assert all(disputed_creep)
    restart = int(0.5 * FPS)
    assert all(disputed_reset[:restart]) and not any(disputed_reset[restart + 1:])
    t, s = reset.t, reset.state()
    out = reset.update(t + 1 / FPS, [s.x + 5.0, s.y], 0.2)
    assert reset.n_resets == 1 and abs(out.x - s.x) < 1.0
    with pytest.raises(ConfigError, match="reset_after_s"):
        GroundKalman(gate=3.0, reset_after_s=-1.0)


@pytest.mark.parametrize("model", ["cv", "ca"])
def test_hold_still_removes_the_speed_that_position_jitter_makes(model) -> None:
    """A parked car fixed with 0.8 m of jitter (a far vehicle's template fits): position
    updates alone leave a spurious speed; with the zero-velocity update the speed is near
    0 and the position is averaged rather than chased."""
    rng = np.random.default_rng(1)
    t = np.arange(250) / FPS
    fixes = np.array([30.0, 45.0]) + rng.normal(0, 0.8, (len(t), 2))
    free, held = GroundKalman(model), GroundKalman(model)
    sp_free, sp_held, pos_held = [], [], []
    for k, (tk, z) in enumerate(zip(t, fixes, strict=True)):
        a = free.update(tk, z, 0.8)
        held.update(tk, z, 0.8)
        b = held.hold_still()
        if k >= 50:
            sp_free.append(a.speed_mps)
            sp_held.append(b.speed_mps)
            pos_held.append(math.hypot(b.x - 30.0, b.y - 45.0))
    assert np.mean(sp_free) > 0.4  # measured ≈ 0.6-1 m/s of made-up speed
    assert np.mean(sp_held) < 0.05
    assert np.sqrt(np.mean(np.square(pos_held))) < 0.3  # averaged: well under the 0.8 m
    if model == "ca":
        assert abs(b.accel_mps2) < 0.05
    with pytest.raises(InputError, match="before the first update"):
        GroundKalman(model).hold_still()


def test_hold_still_lets_a_starting_vehicle_go() -> None:
    """After holding still, fixes of a vehicle pulling away (2 m/s² from rest) bring its
    speed up within a second of the last zero-velocity update."""
    kf = GroundKalman("ca")
    for k in range(50):
        kf.update(k / FPS, (0.0, 0.0), 0.3)
        kf.hold_still()
    t0 = 50 / FPS
    for k in range(50):
        tk = t0 + k / FPS
        s = kf.update(tk, (0.5 * 2.0 * (tk - t0) ** 2, 0.0), 0.3)
    assert s.speed_mps == pytest.approx(2.0 * (49 / FPS), abs=0.6)


def test_a_small_acceleration_prior_settles_a_new_tracks_speed_sooner() -> None:
    """The first two seconds of 200 tracks at 30 fps (0.3 m fixes): one cruising at 10 m/s,
    one braking at 3 m/s² from 12 m/s. With the default prior (0.3 m/s²) the cruiser's
    speed error in its second second is well below the one with the old 3.0 m/s²
    (measured 0.25 against 0.34 m/s). The braking car pays for it while the jerk noise
    brings its deceleration in (0.58 against 0.33 m/s in its second second), and has
    caught up by the end of it (0.26 against 0.24 m/s): asserted within 0.25 m/s."""
    fps, n = 30.0, 60
    t = np.arange(n) / fps
    rng = np.random.default_rng(7)
    cases = {"cruise": (10.0, 0.0), "brake": (12.0, -3.0)}
    late = t >= 1.0

    def errors(accel_std: float | None, v0: float, a: float) -> tuple[float, float]:
        second, last = [], []
        for _ in range(200):
            x = v0 * t + 0.5 * a * t**2
            z = np.column_stack([x, np.zeros(n)]) + rng.normal(0, 0.3, (n, 2))
            kw = {} if accel_std is None else {"init_accel_std": accel_std}
            f = GroundKalman("ca", **kw)
            err = np.array([abs(f.update(tk, zk, 0.3).speed_mps - (v0 + a * tk))
                            for tk, zk in zip(t, z, strict=True)])
            second.append(err[late].mean())
            last.append(err[-5:].mean())
        return float(np.mean(second)), float(np.mean(last))

    new_cruise, _ = errors(None, *cases["cruise"])
    old_cruise, _ = errors(3.0, *cases["cruise"])
    assert new_cruise < 0.8 * old_cruise, (new_cruise, old_cruise)
    _, new_brake = errors(None, *cases["brake"])
    _, old_brake = errors(3.0, *cases["brake"])
    assert new_brake < old_brake + 0.25, (new_brake, old_brake)


def _moving_filter(vx: float, vy: float) -> GroundKalman:
    """A CA filter that has tracked a vehicle at velocity (vx, vy) m/s for 2 s (25 fps,
    exact fixes)."""
    f = GroundKalman("ca")
    for k in range(50):
        t = k / 25.0
        f.update(t, (vx * t, vy * t), 0.3)
    return f


def test_the_body_axis_steadies_the_direction_of_travel() -> None:
    """50 vehicles at 10 m/s along +x for 3 s (25 fps, 0.5 m fixes): with a template
    fit's heading (σ 5°, drawn either way round: a fit may see the vehicle from behind)
    fused every frame the heading error after the first second is well below the fixes'
    alone (measured 1.18° against 1.79°), and the speed no worse (0.314 against 0.308
    m/s)."""
    rng = np.random.default_rng(3)
    t = np.arange(75) / 25.0
    late = t >= 1.0
    err = {False: [], True: []}
    spd = {False: [], True: []}
    for _ in range(50):
        z = np.column_stack([10.0 * t, np.zeros_like(t)]) + rng.normal(0, 0.5, (75, 2))
        axis = rng.normal(0, math.radians(5.0), 75) + np.pi * rng.integers(0, 2, 75)
        for body in (False, True):
            f = GroundKalman("ca")
            h, v = [], []
            for k in range(75):
                s = f.update(t[k], z[k], 0.5)
                if body:
                    s = f.align_with_body(float(axis[k]), math.radians(10.0))
                h.append(abs(s.heading_rad))
                v.append(abs(s.speed_mps - 10.0))
            err[body].append(np.mean(np.array(h)[late]))
            spd[body].append(np.mean(np.array(v)[late]))
    assert np.mean(err[True]) < 0.75 * np.mean(err[False]), (np.mean(err[True]),
                                                           np.mean(err[False]))
    assert np.mean(spd[True]) < np.mean(spd[False]) + 0.02


def test_the_body_axis_is_ignored_for_a_crawl_or_a_fit_at_right_angles() -> None:
    slow = _moving_filter(1.0, 0.3)
    s0 = slow.state()
    s1 = slow.align_with_body(0.0, math.radians(10.0))
    assert (s1.x, s1.y, s1.vx, s1.vy) == (s0.x, s0.y, s0.vx, s0.vy)  # below 2 m/s
    fast = _moving_filter(10.0, 0.0)
    f0 = fast.state()
    f1 = fast.align_with_body(math.radians(60.0), math.radians(10.0))  # 60° of slip
    assert (f1.vx, f1.vy) == (f0.vx, f0.vy)
    with pytest.raises(InputError):
        fast.align_with_body(float("nan"), 0.1)
    with pytest.raises(InputError):
        GroundKalman("ca").align_with_body(0.0, 0.1)


@pytest.mark.parametrize("name", ["kalman-ca", "kalman-cv", "kalman-imm"])
def test_a_measured_velocity_tightens_a_slow_tracks_speed(name) -> None:
    # 1 m/s along x, fixes with 0.3 m noise: the velocity is the fixes' slope alone,
    # or that plus a 0.1 m/s velocity measurement every frame
    rng = np.random.default_rng(4)
    errs = {}
    for with_v in (False, True):
        f = create_motion_filter(name)
        e = []
        for k in range(125):
            t = k / FPS
            s = f.update(t, np.array([1.0 * t, 0.0]) + rng.normal(0, NOISE_M, 2), NOISE_M)
            if with_v:
                s = f.observe_velocity(np.array([1.0, 0.0]) + rng.normal(0, 0.1, 2),
                                       np.eye(2) * 0.01)
            if t >= SETTLE_S:
                e.append(abs(s.speed_mps - 1.0))
        errs[with_v] = float(np.mean(e))
    # measured 0.23 → 0.03 (CA), 0.33 → 0.07 (CV), 0.13 → 0.04 m/s (IMM)
    assert errs[True] < 0.1
    assert errs[True] < 0.35 * errs[False]


def test_a_measured_mean_velocity_is_read_at_its_lag_and_gated() -> None:
    # braking at 1 m/s² from 5 m/s: the picture gives the mean velocity over the last
    # 0.4 s, i.e. the velocity 0.2 s ago; read at that lag it is no bias
    f = GroundKalman("ca", init_accel_std=0.3)
    for k in range(75):
        t = k / FPS
        f.update(t, np.array([5.0 * t - 0.5 * t * t, 0.0]), 0.3)
        s = f.observe_velocity(np.array([5.0 - (t - 0.2), 0.0]), np.eye(2) * 0.01,
                               lag_s=0.2)
    assert s.vx == pytest.approx(5.0 - 74 / FPS, abs=0.05)
    assert s.ax == pytest.approx(-1.0, abs=0.1)
    # a velocity far outside the filter's belief (a correlation that locked on another
    # vehicle) is skipped
    before = (s.vx, s.vy)
    s = f.observe_velocity(np.array([-8.0, 3.0]), np.eye(2) * 0.01)
    assert (s.vx, s.vy) == before
    with pytest.raises(InputError, match="before the first update"):
        GroundKalman("cv").observe_velocity(np.zeros(2), np.eye(2))
    with pytest.raises(InputError, match="bad velocity"):
        f.observe_velocity(np.array([np.nan, 0.0]), np.eye(2))
