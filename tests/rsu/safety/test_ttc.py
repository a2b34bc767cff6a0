"""TTC: closed forms against hand-worked cases, boxes against brute-force time stepping."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.errors import InputError
from rsu.safety.state import RoadUsers
from rsu.safety.ttc import (
    predict_xy,
    quadratic_roots,
    stop_times,
    ttc_boxes,
    ttc_disc_ca,
    ttc_disc_cv,
    ttc_discs,
)


def users_of(rows: list[dict[str, object]]) -> RoadUsers:
    n = len(rows)
    get = lambda k, d: np.array([r.get(k, d) for r in rows], dtype=float)  # noqa: E731
    return RoadUsers(
        id=np.arange(n),
        cls=[str(r.get("cls", "car")) for r in rows],
        xy=get("xy", (0.0, 0.0)),
        v=get("v", (0.0, 0.0)),
        a=get("a", (0.0, 0.0)),
        heading=get("h", 0.0),
        length=get("L", 4.0),
        width=get("W", 2.0),
    )


# -- quadratic -------------------------------------------------------------------------------


def test_quadratic_roots_cases() -> None:
    # (t − 1)(t − 3) = t² − 4t + 3; linear 2t − 4 = 0 → 2; t² + 1 has no real root;
    # 0·t + 5 has none
    r = quadratic_roots(np.array([1.0, 0.0, 1.0, 0.0]), np.array([-4.0, 2, 0, 0]), [3.0, -4, 1, 5])
    np.testing.assert_allclose(np.sort(r[0]), [1.0, 3.0])
    assert np.nanmax(r[1]) == pytest.approx(2.0) and np.isnan(r[1]).sum() == 1
    assert np.all(np.isnan(r[2])) and np.all(np.isnan(r[3]))
    # no cancellation for a tiny root: t² − 1e8 t + 1 has a root ≈ 1e−8
    small = np.nanmin(quadratic_roots(1.0, -1e8, 1.0))
    assert small == pytest.approx(1e-8, rel=1e-12)


# -- discs, constant velocity: |p + w t| = R -------------------------------------------------


def test_disc_cv_hand_worked() -> None:
    p = np.array([[20.0, 0], [20, 3], [8, 6], [1, 0], [-20, 0]])
    w = np.array([[-10.0, 0], [-10, 0], [-4, -3], [1, 0], [-10, 0]])
    got = ttc_disc_cv(p, w, 2.0)
    # 1) head-on along x: 20 − 10t = 2 → t = 1.8
    # 2) lateral offset 3 > R = 2: never
    # 3) p = (8, 6) (|p| = 10) closing straight along it at |w| = 5: (10 − 2)/5 = 1.6
    # 4) overlapping now (|p| = 1 < 2): 0
    # 5) moving apart: never (both roots negative)
    np.testing.assert_allclose(got, [1.8, np.inf, 1.6, 0.0, np.inf])


# -- discs, constant acceleration: ¼|b|²t⁴ + (b·w)t³ + (|w|² + p·b)t² + 2(p·w)t + |p|² − R² ----


def test_disc_ca_hand_worked() -> None:
    p = np.array([[10.0, 0], [12, 0], [0, 5], [10, 0]])
    w = np.array([[0.0, 0], [-2, 0], [4, 0], [-2, 0]])
    b = np.array([[-2.0, 0], [-2, 0], [-4, -2], [0, 0]])
    r = np.array([1.0, 4.0, 1.0, 2.0])
    got = ttc_disc_ca(p, w, b, r, horizon_s=10.0)
    # 1) d = 10 − t²: quartic t⁴ − 20t² + 99 = 0 → t² ∈ {9, 11} → first t = 3
    # 2) d = 12 − 2t − t², R = 4: t⁴ + 4t³ − 20t² − 48t + 128 = 0; t = 2 (d = 4) is a root
    #    (16 + 32 − 80 − 96 + 128 = 0) and d > 4 before it
    # 3) d = (4t − 2t², 5 − t²): at t = 2, d = (0, 1), |d| = 1 = R; |d| > 1 before (checked
    #    at 1.5: 3.13, 1.9: 1.44, 1.95: 1.21)
    # 4) b = 0 degrades to the CV quadratic: 10 − 2t = 2 → t = 4
    np.testing.assert_allclose(got, [3.0, 2.0, 2.0, 4.0], atol=1e-9)


def test_disc_ca_matches_dense_sampling() -> None:
    rng = np.random.default_rng(1)
    m = 200
    p = rng.uniform(-30, 30, (m, 2))
    # aim roughly at each other so that both outcomes are common
    w = -p / rng.uniform(1.5, 6, (m, 1)) + rng.uniform(-1.5, 1.5, (m, 2))
    b = rng.uniform(-3, 3, (m, 2))
    r = rng.uniform(1, 4, m)
    got = ttc_disc_ca(p, w, b, r, horizon_s=6.0)
    dt = 5e-4
    t = np.arange(0.0, 6.0 + dt / 2, dt)
    d = (
        p[:, None, :]
        + w[:, None, :] * t[None, :, None]
        + 0.5 * b[:, None, :] * t[None, :, None] ** 2
    )
    inside = np.hypot(d[..., 0], d[..., 1]) <= r[:, None]
    has = inside.any(axis=1)
    first = np.where(has, t[np.argmax(inside, axis=1)], np.inf)
    assert 40 < has.sum() < m - 40  # both outcomes well represented
    # the exact time lies within one step before the first sample inside
    assert np.all((got[has] >= first[has] - dt - 1e-9) & (got[has] <= first[has] + 1e-9))
    # a contact missed by sampling can only be a graze shorter than the step
    assert np.all(np.isinf(got[~has]) | (got[~has] > 0))


def test_disc_input_shapes_checked() -> None:
    with pytest.raises(InputError, match=r"expected shape \(2, 2\)"):
        ttc_disc_cv(np.zeros((2, 2)), np.zeros((3, 2)), 1.0)


# -- boxes ---------------------------------------------------------------------------------


def test_boxes_cv_hand_worked() -> None:
    # A (4 × 2 along +x) at the origin drives at 7 m/s towards B, parked across at x = 10 with
    # its body along +y, so B's extent along x is its width 2. Gap = 10 − 2 − 1 = 7 m → 1 s.
    u = users_of([{"v": (7.0, 0)}, {"xy": (10.0, 0), "h": np.pi / 2}])
    assert ttc_boxes(u, [0], [1], model="cv")[0] == pytest.approx(1.0)
    # B moved 2.5 m sideways (its half-length 2 + A's half-width 1 = 3 > 2.5): still hits;
    # at 3.5 m it passes by
    u2 = users_of([{"v": (7.0, 0)}, {"xy": (10.0, 2.5), "h": np.pi / 2}])
    u3 = users_of([{"v": (7.0, 0)}, {"xy": (10.0, 3.5), "h": np.pi / 2}])
    assert ttc_boxes(u2, [0], [1], model="cv")[0] == pytest.approx(1.0)
    assert ttc_boxes(u3, [0], [1], model="cv")[0] == np.inf


def test_boxes_rotated_corner_contact() -> None:
    # B is a 2 × 2 square turned 45°: its corner points at A along −x, at distance √2 from its
    # centre. A (4 × 2) at the origin moves at 1 m/s; B's centre at x = 10: contact when
    # A's front (x = 2 + t) meets the corner at 10 − √2 → t = 8 − √2.
    u = users_of([{"v": (1.0, 0)}, {"xy": (10.0, 0), "h": np.pi / 4, "L": 2.0, "W": 2.0}])
    assert ttc_boxes(u, [0], [1], model="cv")[0] == pytest.approx(8 - np.sqrt(2), abs=1e-9)


def test_boxes_braking_leader_stops_instead_of_reversing() -> None:
    # Leader 20 m ahead at 10 m/s braking at 5 m/s² stops after 2 s, 10 m on (centre at 30).
    # Follower at a steady 10 m/s. Boxes 4 m long: contact when the centre gap is 4 m.
    #   stop at rest: 30 − 10t = 4 → t = 2.6
    #   pure CA (leader reverses): 20 − 2.5t² = 4 → t = √6.4 ≈ 2.5298
    #   CV ignores the braking: never
    u = users_of([{"v": (10.0, 0)}, {"xy": (20.0, 0), "v": (10.0, 0), "a": (-5.0, 0)}])
    assert stop_times(u.v, u.a)[1] == pytest.approx(2.0)
    assert ttc_boxes(u, [0], [1], model="ca")[0] == pytest.approx(2.6)
    assert ttc_boxes(u, [0], [1], model="ca", stop_at_rest=False)[0] == pytest.approx(np.sqrt(6.4))
    assert ttc_boxes(u, [0], [1], model="cv")[0] == np.inf
    # circumscribed discs (radius √5 each) touch first: 30 − 10t = 2√5 → t = 2.5528
    assert ttc_discs(u, [0], [1])[0] == pytest.approx((30 - 2 * np.sqrt(5)) / 10)
    np.testing.assert_allclose(predict_xy(u, [1, 1], [1.0, 3.0]), [[27.5, 0], [30.0, 0]])


def test_boxes_overlapping_now_and_horizon() -> None:
    u = users_of([{}, {"xy": (3.0, 0.5)}, {"xy": (100.0, 0), "v": (-10.0, 0)}])
    got = ttc_boxes(u, [0, 0], [1, 2], model="cv", horizon_s=5.0)
    # overlapping now → 0; the far one would touch at (100 − 4)/10 = 9.6 s > horizon
    assert got[0] == 0.0 and got[1] == np.inf
    assert ttc_boxes(u, [0], [2], model="cv", horizon_s=10.0)[0] == pytest.approx(9.6)


def test_boxes_velocity_margin_hand_worked() -> None:
    # Contact certain for any relative-velocity error up to δ: slabs |n·d(t)| ≤ h − δ t.
    # Rear-end, 4 m boxes, follower 20 m/s, leader 20 m ahead at 12 m/s: plain TTC
    # (20 − 4) / 8 = 2 s; with δ = 0.5: 20 − 8t = 4 − 0.5t → t = 16 / 7.5 (lateral slab
    # |0| ≤ 2 − 0.5t still holds then)
    rear = users_of([{"v": (20.0, 0)}, {"xy": (20.0, 0), "v": (12.0, 0)}])
    assert ttc_boxes(rear, [0], [1], model="cv")[0] == pytest.approx(2.0)
    got = ttc_boxes(rear, [0], [1], model="cv", velocity_margin_mps=0.5)[0]
    assert got == pytest.approx(16 / 7.5)
    # side by side 3.4 m apart (lateral half-widths 1 + 1), B drifting over at 0.8 m/s:
    # plain 1.4 / 0.8 = 1.75 s; with δ = 0.3: 3.4 − 0.8t = 2 − 0.3t → t = 2.8 s
    side = users_of([{"v": (10.0, 0)}, {"xy": (0.0, 3.4), "v": (10.0, -0.8)}])
    assert ttc_boxes(side, [0], [1], model="cv")[0] == pytest.approx(1.75)
    assert ttc_boxes(side, [0], [1], model="cv", velocity_margin_mps=0.3)[0] == pytest.approx(2.8)
    kw = {"model": "cv", "velocity_margin_mps": 0.3, "horizon_s": 2.5}
    assert ttc_boxes(side, [0], [1], **kw)[0] == np.inf  # type: ignore[arg-type]
    # drifting at 0.5 m/s: plain 2.8 s, but never certain — 3.4 − 0.5t ≤ 2 − 0.3t needs
    # t ≥ 7 s, by when the 2 m lateral half-width has eroded away (2 − 0.3t < 0 after 6.7 s)
    slow = users_of([{"v": (10.0, 0)}, {"xy": (0.0, 3.4), "v": (10.0, -0.5)}])
    assert ttc_boxes(slow, [0], [1], model="cv")[0] == pytest.approx(2.8)
    assert ttc_boxes(slow, [0], [1], model="cv", velocity_margin_mps=0.3)[0] == np.inf
    # CA pieces: the margin grows from now, not from the start of a piece. The braking
    # leader (test_boxes_braking_leader_stops_instead_of_reversing) is at rest at x = 30
    # from t = 2: 30 − 10t = 4 − 0.5t → t = 26 / 9.5
    brake = users_of([{"v": (10.0, 0)}, {"xy": (20.0, 0), "v": (10.0, 0), "a": (-5.0, 0)}])
    got = ttc_boxes(brake, [0], [1], model="ca", velocity_margin_mps=0.5)[0]
    assert got == pytest.approx(26 / 9.5)
    # boxes that overlap now stay at 0; a negative or NaN margin is refused
    now = users_of([{}, {"xy": (3.0, 0.5)}])
    assert ttc_boxes(now, [0], [1], model="cv", velocity_margin_mps=1.0)[0] == 0.0
    with pytest.raises(InputError, match="velocity_margin_mps"):
        ttc_boxes(now, [0], [1], velocity_margin_mps=-0.1)


def _sat_overlap(ca: np.ndarray, cb: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Independent polygon test over S time samples: corners (S, 4, 2) each -> (S,) bool,
    True where no edge normal of either polygon separates them."""
    overlap = np.ones(ca.shape[0], dtype=bool)
    for poly in (ca, cb):
        for k in range(2):  # a rectangle has two distinct edge directions
            e = poly[:, k + 1] - poly[:, k]
            n = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.hypot(e[:, 0], e[:, 1])[:, None]
            pa = np.einsum("skd,sd->sk", ca, n)
            pb = np.einsum("skd,sd->sk", cb, n)
            sep = (pa.max(axis=1) < pb.min(axis=1) - tol) | (pb.max(axis=1) < pa.min(axis=1) - tol)
            overlap &= ~sep
    return overlap


def _corners_over_time(
    x: np.ndarray,
    v: np.ndarray,
    a: np.ndarray,
    h: float,
    length: float,
    width: float,
    t: np.ndarray,
    stop: bool,
) -> np.ndarray:
    """(S, 4, 2) corners at times t (S,), motion written out independently of the module:
    constant acceleration, braking to rest (and staying) when a opposes v and ``stop``."""
    ts = -(v @ a) / (a @ a) if stop and v @ a < 0 else np.inf
    te = np.minimum(t, ts)[:, None]
    centre = x + v * te + 0.5 * a * te * te
    f = np.array([np.cos(h), np.sin(h)])
    n = np.array([-f[1], f[0]])
    s = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=float)
    local = s[:, :1] * f * length / 2 + s[:, 1:] * n * width / 2
    return centre[:, None, :] + local[None, :, :]


@pytest.mark.parametrize(("model", "stop"), [("cv", True), ("ca", False), ("ca", True)])
def test_boxes_match_brute_force_stepping(model: str, stop: bool) -> None:
    rng = np.random.default_rng({"cv": 2, "ca": 3}[model] + stop)
    n_cases, horizon, dt = 150, 4.0, 1e-3
    u_rows = []
    for _ in range(n_cases):
        # aim the pair roughly at each other so that both outcomes are common
        xa = rng.uniform(-5, 5, 2)
        xb = xa + rng.uniform(-25, 25, 2)
        va = rng.uniform(-8, 8, 2)
        vb = va + (xa - xb) / rng.uniform(1.5, 6) + rng.uniform(-3, 3, 2)
        for x, v in ((xa, va), (xb, vb)):
            u_rows.append(
                {
                    "xy": x,
                    "v": v,
                    "a": rng.uniform(-3, 3, 2),
                    "h": rng.uniform(-np.pi, np.pi),
                    "L": rng.uniform(0.5, 12),
                    "W": rng.uniform(0.5, 2.6),
                }
            )
    u = users_of(u_rows)
    i = np.arange(0, 2 * n_cases, 2)
    got = ttc_boxes(u, i, i + 1, model=model, horizon_s=horizon, stop_at_rest=stop)  # type: ignore[arg-type]
    acc = u.a if model == "ca" else np.zeros_like(u.a)
    steps = np.arange(0.0, horizon + dt / 2, dt)

    def corners(k: int, t: np.ndarray) -> np.ndarray:
        return _corners_over_time(
            u.xy[k], u.v[k], acc[k], u.heading[k], u.length[k], u.width[k], t, stop
        )

    n_hits = 0
    for k, (ka, kb) in enumerate(zip(i, i + 1, strict=True)):
        hit = _sat_overlap(corners(ka, steps), corners(kb, steps))
        if hit.any():
            n_hits += 1
            first = steps[np.argmax(hit)]
            # the exact time lies within one step before the first overlapping sample
            assert first - dt - 1e-9 <= got[k] <= first + 1e-9, (k, got[k], first)
        elif np.isfinite(got[k]):
            # missed by sampling: only a graze shorter than a step, which must really touch
            t = np.array([got[k]])
            assert _sat_overlap(corners(ka, t), corners(kb, t), tol=1e-6)[0], (k, got[k])
    assert 40 <= n_hits <= n_cases - 40  # both outcomes well represented


def test_discs_bound_boxes_from_below() -> None:
    rng = np.random.default_rng(7)
    n = 40
    u = RoadUsers(
        id=np.arange(n),
        cls=["car"] * n,
        xy=rng.uniform(-30, 30, (n, 2)),
        v=rng.uniform(-10, 10, (n, 2)),
        a=rng.uniform(-2, 2, (n, 2)),
        heading=rng.uniform(-np.pi, np.pi, n),
        length=rng.uniform(3, 10, n),
        width=rng.uniform(1.5, 2.5, n),
    )
    i, j = np.triu_indices(n, 1)
    boxes = ttc_boxes(u, i, j, horizon_s=5.0)
    discs = ttc_discs(u, i, j, horizon_s=5.0)
    assert np.isfinite(boxes).sum() > 20
    assert np.all(discs <= boxes + 1e-9)


def test_pair_indices_validated() -> None:
    u = users_of([{}, {"xy": (10.0, 0)}])
    with pytest.raises(InputError, match="out of range"):
        ttc_boxes(u, [0], [2])
    with pytest.raises(InputError, match="motion model"):
        ttc_boxes(u, [0], [1], model="xx")  # type: ignore[arg-type]
    assert ttc_boxes(u, [], []).shape == (0,)


def test_boxes_symmetric_and_translation_invariant() -> None:
    rng = np.random.default_rng(9)
    n = 30
    kw = {
        "id": np.arange(n),
        "cls": ["car"] * n,
        "v": rng.uniform(-10, 10, (n, 2)),
        "a": rng.uniform(-2, 2, (n, 2)),
        "heading": rng.uniform(-np.pi, np.pi, n),
        "length": rng.uniform(3, 10, n),
        "width": rng.uniform(1.5, 2.5, n),
    }
    xy = rng.uniform(-25, 25, (n, 2))
    u = RoadUsers(xy=xy, **kw)
    shifted = RoadUsers(xy=xy + np.array([1000.0, -500.0]), **kw)
    i, j = np.triu_indices(n, 1)
    t = ttc_boxes(u, i, j, horizon_s=5.0)
    assert np.isfinite(t).sum() > 20
    np.testing.assert_allclose(ttc_boxes(u, j, i, horizon_s=5.0), t, atol=1e-9)
    np.testing.assert_allclose(ttc_boxes(shifted, i, j, horizon_s=5.0), t, atol=1e-6)
    # without accelerations CA and CV agree
    still = RoadUsers(xy=xy, **{**kw, "a": np.zeros((n, 2))})
    np.testing.assert_array_equal(
        ttc_boxes(still, i, j, model="ca", horizon_s=5.0),
        ttc_boxes(still, i, j, model="cv", horizon_s=5.0),
    )
