"""Predicted PET at the crossing of two paths: hand-worked cases and brute-force occupancy."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.safety.pet import predicted_pet, time_to_travel
from rsu.safety.state import RoadUsers


def two(xa, va, xb, vb, aa=(0.0, 0.0), ab=(0.0, 0.0), ha=None, hb=None) -> RoadUsers:
    v = np.array([va, vb], dtype=float)
    h = [
        np.arctan2(va[1], va[0]) if ha is None else ha,
        np.arctan2(vb[1], vb[0]) if hb is None else hb,
    ]
    return RoadUsers(
        id=[1, 2],
        cls=["car", "car"],
        xy=[xa, xb],
        v=v,
        a=[aa, ab],
        heading=h,
        length=[4.0, 4.0],
        width=[2.0, 2.0],
    )


def test_time_to_travel() -> None:
    # 20 m at 10 m/s: 2 s; 21 m from 4 m/s at 2 m/s²: 4t + t² = 21 → t = 3; braking from
    # 10 m/s at 5 m/s² stops after 10 m, so 27 m is never reached; behind already: 0
    t = time_to_travel(
        np.array([20.0, 21, 27, -1]), np.array([10.0, 4, 10, 5]), np.array([0.0, 2, -5, 0])
    )
    np.testing.assert_allclose(t, [2.0, 3.0, np.inf, 0.0])
    np.testing.assert_allclose(time_to_travel(np.array([20.0]), np.array([10.0])), [2.0])


def test_right_angle_crossing_hand_worked() -> None:
    # A east along y = 0 from x = −20, B north along x = 0 from y = −30, both 10 m/s, 4 × 2 m.
    # Conflict area |x| ≤ 1, |y| ≤ 1. A's front reaches x = −1 when its centre is at −3
    # (t = 1.7 s) and its rear clears x = 1 at centre 3 (t = 2.3 s); B's front reaches y = −1
    # at centre −3 (t = 2.7 s). PET = 2.7 − 2.3 = 0.4 s.
    u = two((-20, 0), (10, 0), (0, -30), (0, 10))
    r = predicted_pet(u, [0], [1])
    assert r.pet_s[0] == pytest.approx(0.4)
    assert r.t_leave_s[0] == pytest.approx(2.3) and r.t_arrive_s[0] == pytest.approx(2.7)
    assert r.first_is_i[0]
    np.testing.assert_allclose(r.point[0], [0.0, 0.0], atol=1e-12)
    # symmetric in the pair order
    r2 = predicted_pet(u, [1], [0])
    assert r2.pet_s[0] == pytest.approx(0.4) and not r2.first_is_i[0]


def test_acceleration_changes_pet() -> None:
    # B from y = −24 at 4 m/s accelerating at 2 m/s²: front at −1 after 21 m → t = 3 s (CA),
    # 21/4 = 5.25 s (CV). A leaves at 2.3 s as above: PET 0.7 s (CA) vs 2.95 s (CV).
    u = two((-20, 0), (10, 0), (0, -24), (0, 4), ab=(0, 2))
    assert predicted_pet(u, [0], [1], model="ca").pet_s[0] == pytest.approx(0.7)
    assert predicted_pet(u, [0], [1], model="cv").pet_s[0] == pytest.approx(2.95)
    # braking to a stop before the area: B never arrives
    u = two((-20, 0), (10, 0), (0, -30), (0, 10), ab=(0, -5))
    assert np.isnan(predicted_pet(u, [0], [1], model="ca").pet_s[0])


def test_no_pet_cases() -> None:
    # overlapping occupancy gives 0: B from y = −20 arrives at 1.7 s while A is inside
    assert predicted_pet(two((-20, 0), (10, 0), (0, -20), (0, 10)), [0], [1]).pet_s[0] == 0.0
    # parallel paths do not cross; A already past the crossing; B standing still
    for u in (
        two((-20, 0), (10, 0), (-40, 3), (10, 0)),
        two((10, 0), (10, 0), (0, -30), (0, 10)),
        two((-20, 0), (10, 0), (0, -30), (0, 0), hb=np.pi / 2),
    ):
        assert np.isnan(predicted_pet(u, [0], [1]).pet_s[0])


def _convex_overlap(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(S,) bool: convex polygons p (S, K, 2) and q (L, 2) overlap (SAT over all edges)."""
    ok = np.ones(p.shape[0], dtype=bool)
    edges = [p[:, (k + 1) % p.shape[1]] - p[:, k] for k in range(p.shape[1])]
    edges += [np.broadcast_to(q[(k + 1) % len(q)] - q[k], p[:, 0].shape) for k in range(len(q))]
    for e in edges:
        n = np.stack([-e[:, 1], e[:, 0]], axis=1)
        pp = np.einsum("skd,sd->sk", p, n)
        qq = q @ n.T  # (L, S)
        ok &= ~((pp.max(axis=1) < qq.min(axis=0)) | (qq.max(axis=0) < pp.min(axis=1)))
    return ok


def test_oblique_crossings_match_brute_force() -> None:
    rng = np.random.default_rng(5)
    dt = 1e-3
    steps = np.arange(0.0, 8.0, dt)
    n_checked = n_positive = 0
    for _ in range(25):
        # two paths through a common point at a random angle (> 25°), various sizes
        point = rng.uniform(-10, 10, 2)
        ang_a = rng.uniform(-np.pi, np.pi)
        ang_b = ang_a + rng.choice([-1, 1]) * rng.uniform(np.radians(25), np.radians(155))
        sa, sb = rng.uniform(3, 15, 2)
        da, db = rng.uniform(10, 40, 2)
        fa = np.array([np.cos(ang_a), np.sin(ang_a)])
        fb = np.array([np.cos(ang_b), np.sin(ang_b)])
        la, lb, wa, wb = (
            rng.uniform(3, 10),
            rng.uniform(3, 10),
            rng.uniform(1.5, 2.5),
            rng.uniform(1.5, 2.5),
        )
        u = RoadUsers(
            id=[1, 2],
            cls=["car", "truck"],
            xy=[point - da * fa, point - db * fb],
            v=[sa * fa, sb * fb],
            a=np.zeros((2, 2)),
            heading=[ang_a, ang_b],
            length=[la, lb],
            width=[wa, wb],
        )
        r = predicted_pet(u, [0], [1])
        # conflict area: intersection of the two strips, vertices by solving line pairs
        na, nb = np.array([-fa[1], fa[0]]), np.array([-fb[1], fb[0]])
        verts = [
            np.linalg.solve(
                np.array([na, nb]), [na @ u.xy[0] + s1 * wa / 2, nb @ u.xy[1] + s2 * wb / 2]
            )
            for s1, s2 in ((-1, -1), (-1, 1), (1, 1), (1, -1))
        ]
        area = np.array(verts)
        occ = []
        for k, (f, n, ln, wd) in enumerate(((fa, na, la, wa), (fb, nb, lb, wb))):
            c = u.xy[k] + u.v[k] * steps[:, None]
            loc = np.array(
                [
                    f * ln / 2 + n * wd / 2,
                    f * ln / 2 - n * wd / 2,
                    -f * ln / 2 - n * wd / 2,
                    -f * ln / 2 + n * wd / 2,
                ]
            )
            inside = _convex_overlap(c[:, None, :] + loc[None], area)
            idx = np.nonzero(inside)[0]
            occ.append((steps[idx[0]], steps[idx[-1]]) if idx.size else None)
        if occ[0] is None or occ[1] is None or occ[0][1] >= steps[-1] or occ[1][1] >= steps[-1]:
            continue
        first, second = sorted(occ, key=lambda o: o[0])
        expected = max(second[0] - first[1], 0.0)
        assert r.pet_s[0] == pytest.approx(expected, abs=2.5 * dt)
        n_checked += 1
        n_positive += expected > 0.1
    assert n_checked >= 15 and n_positive >= 5
