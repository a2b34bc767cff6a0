"""What the safety stage remembers between frames: track ages, held headings, persistence.

The road users handed to the safety stage are a ground filter's estimates, and two of their
weaknesses are systematic rather than random:

- **a new track's velocity has not settled** — a Kalman filter needs a few tenths of a
  second of measurements before its velocity means anything (errors of 10 m/s and more in
  the first frames of a simulated intersection), and a pair with such a user predicts
  contacts that are not there;
- **a slow road user's heading is noise** — the filter reports ``atan2(vy, vx)``, so a car
  waiting at a stop line spins at random, its box sweeps into the neighbouring lane and its
  TTC with the car beside it drops to 0; and the sideways part of a slow car's velocity
  (a few tenths of a m/s of noise) predicts a side-swipe with the car in the next lane.

:class:`TrackMemory` keeps per track id when it was first seen and the last heading it had
while clearly moving, and gives the engine a conditioned copy of the users: the held heading
below ``hold_speed_mps`` and, below ``rest_speed_mps``, a user at rest (velocity and
acceleration zero — what is left is filter noise that CA extrapolation would otherwise turn
into metres of motion). A slow vehicle with a held heading moves along its body axis (a car
does not move sideways): its velocity and acceleration are projected onto the held heading.
Pedestrians are not projected (they do step sideways). A slow vehicle never seen moving (a
queue already standing when its track began) keeps the heading it is given.

:class:`Persistence` counts, per key, on how many consecutive frames a condition held: a
pair warning is confirmed only once its condition persists, so one frame's velocity spike
does not raise a warning.
"""

from __future__ import annotations

import logging
from collections.abc import Hashable, Iterable

import numpy as np
import numpy.typing as npt

from rsu.errors import InputError
from rsu.safety.state import RoadUsers

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


class TrackMemory:
    """Per-track first-seen time and held heading; conditions each frame's road users.

    Args:
        hold_speed_mps: m/s; at or above it a user's heading is remembered, below it the
            remembered heading replaces the given one and a vehicle's velocity and
            acceleration are projected onto it (0: never hold).
        rest_speed_mps: m/s; below it a user is predicted at rest (v = a = 0; 0: never).
        forget_after_s: s; ids not seen for longer than this are forgotten.
        max_speed_std_mps: m/s; a heading is remembered only from a user whose speed σ
            is at most this (a restarted filter's first velocity is noise, and a bus
            remembered 75° off as it pulled away kept that heading for 10 s).
    """

    def __init__(
        self, hold_speed_mps: float, rest_speed_mps: float, forget_after_s: float = 5.0,
        max_speed_std_mps: float = np.inf,
    ) -> None:
        if not max_speed_std_mps > 0:
            raise InputError(f"TrackMemory: max_speed_std_mps must be > 0, got "
                             f"{max_speed_std_mps}")
        self.max_speed_std_mps = float(max_speed_std_mps)
        for name, value in (
            ("hold_speed_mps", hold_speed_mps),
            ("rest_speed_mps", rest_speed_mps),
            ("forget_after_s", forget_after_s),
        ):
            if not np.isfinite(value) or value < 0:
                raise InputError(f"TrackMemory: {name} must be finite and >= 0, got {value}")
        self.hold_speed_mps = float(hold_speed_mps)
        self.rest_speed_mps = float(rest_speed_mps)
        self.forget_after_s = float(forget_after_s)
        self._first: dict[int, float] = {}
        self._last: dict[int, float] = {}
        self._heading: dict[int, float] = {}

    def __len__(self) -> int:
        return len(self._first)

    def reset(self) -> None:
        self._first.clear()
        self._last.clear()
        self._heading.clear()

    def update(self, users: RoadUsers, t: float) -> tuple[RoadUsers, FloatArray]:
        """Record frame ``t`` s and return the conditioned users and their ages.

        Returns:
            users: a new :class:`RoadUsers`, same rows and ids, with held headings and
                at-rest users applied (the input is not modified);
            age: (N,) s, time since each user was first seen (0 on its first frame).
        """
        if not np.isfinite(t):
            raise InputError(f"TrackMemory.update: frame time must be finite, got {t}")
        stale = [k for k, last in self._last.items() if t - last > self.forget_after_s]
        for k in stale:
            del self._first[k], self._last[k]
            self._heading.pop(k, None)
        ids = users.id.tolist()
        speed = users.speed
        heading = users.heading.copy()
        held = np.zeros(len(ids), dtype=bool)
        age = np.empty(len(ids))
        for n, k in enumerate(ids):
            first = self._first.setdefault(k, t)
            self._last[k] = t
            age[n] = max(t - first, 0.0)
            if self.hold_speed_mps > 0.0:
                if speed[n] >= self.hold_speed_mps:
                    if users.speed_std[n] <= self.max_speed_std_mps:
                        self._heading[k] = float(heading[n])
                elif k in self._heading:
                    heading[n] = self._heading[k]
                    held[n] = True
        v, a = users.v.copy(), users.a.copy()
        along = held & ~users.is_pedestrian
        if np.any(along):
            f = np.stack([np.cos(heading[along]), np.sin(heading[along])], axis=1)
            v[along] = np.einsum("nd,nd->n", v[along], f)[:, None] * f
            a[along] = np.einsum("nd,nd->n", a[along], f)[:, None] * f
        rest = speed < self.rest_speed_mps
        v[rest] = 0.0
        a[rest] = 0.0
        out = RoadUsers(
            id=users.id,
            cls=users.cls,
            xy=users.xy,
            v=v,
            a=a,
            heading=heading,
            length=users.length,
            width=users.width,
            speed_std=users.speed_std,
        )
        return out, age


class Persistence:
    """Counts, per key, the consecutive frames on which a condition has held.

    Call :meth:`update` once per frame with the keys whose condition holds in that frame; a
    key missing from a frame starts again from zero.
    """

    def __init__(self) -> None:
        self._runs: dict[Hashable, int] = {}

    def __len__(self) -> int:
        return len(self._runs)

    def reset(self) -> None:
        self._runs.clear()

    def update(self, keys: Iterable[Hashable]) -> list[int]:
        """Run lengths (≥ 1) of ``keys`` including this frame, in the order given."""
        runs = {}
        out = []
        for k in keys:
            n = runs.get(k) or self._runs.get(k, 0) + 1
            runs[k] = n
            out.append(n)
        self._runs = runs
        return out

    def confirmed(self, keys: Iterable[Hashable], frames: int) -> BoolArray:
        """(M,) bool, keys whose condition has now held on ``frames`` consecutive frames."""
        if frames < 1:
            raise InputError(f"Persistence: frames must be >= 1, got {frames}")
        return np.array(self.update(keys), dtype=np.int64) >= frames
