"""The seed-003 trajectory refinement, kept as a selectable baseline to the Kalman filter.

Seed 003 (Roy, Abdelhadi & Gaweesh, a calibration-free CCTV trajectory framework) refines
ground trajectories in three steps: sample the track every 5th frame, smooth the samples
with a moving average of window 3, and take the heading from the slope of the smoothed
trajectory; speed and acceleration follow from differences of the smoothed points.

Two forms:

* :func:`refine_trajectory` — offline, on a whole track, centred window (as in the seed's
  post-processing).
* :class:`SmoothingBaseline` — online, with :class:`~rsu.track.kalman.GroundKalman`'s
  ``update(t, xy)`` interface so the pipeline can select it instead of the filter; its
  window is trailing (causal), so its estimates lag by about
  ``step · (window − 1) / 2 + step / 2`` frames. It has no uncertainty model: σ fields are
  NaN.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rsu.errors import ConfigError, InputError
from rsu.track.kalman import GroundState

NAN = float("nan")


@dataclass(frozen=True, eq=False)
class RefinedTrajectory:
    """Output of :func:`refine_trajectory`; M smoothed samples.

    Attributes:
        t: (M,) s. xy: (M, 2) m. speed: (M,) m/s. heading: (M,) rad, ``atan2(dy, dx)`` of
        the trajectory slope. accel: (M,) m/s², rate of change of speed.
    """

    t: NDArray[np.float64]
    xy: NDArray[np.float64]
    speed: NDArray[np.float64]
    heading: NDArray[np.float64]
    accel: NDArray[np.float64]


def refine_trajectory(
    t: ArrayLike, xy: ArrayLike, *, step: int = 5, window: int = 3
) -> RefinedTrajectory:
    """Seed-003 refinement of one track: every ``step``-th point, centred moving average.

    Args:
        t: (N,) sample times, s, increasing.
        xy: (N, 2) ground positions, m.
        step: sub-sampling interval, frames (seed: 5).
        window: moving-average window, samples (seed: 3).

    Returns:
        :class:`RefinedTrajectory` with ``M = ceil(N / step) − window + 1`` samples;
        derivatives by central differences (one-sided at the ends).
    """
    if step < 1 or window < 1:
        raise ConfigError(f"step and window must be >= 1, got {step}, {window}")
    tt = np.asarray(t, np.float64).reshape(-1)
    p = np.asarray(xy, np.float64)
    if p.shape != (len(tt), 2):
        raise InputError(f"xy must have shape ({len(tt)}, 2), got {p.shape}")
    ts, ps = tt[::step], p[::step]
    if len(ts) < window + 1:
        raise InputError(
            f"track too short: {len(tt)} points give {len(ts)} samples at step {step}; "
            f"need at least {window + 1}"
        )
    kernel = np.ones(window) / window
    tm = np.convolve(ts, kernel, mode="valid")
    pm = np.column_stack([np.convolve(ps[:, i], kernel, mode="valid") for i in range(2)])
    v = np.gradient(pm, tm, axis=0)
    speed = np.hypot(v[:, 0], v[:, 1])
    heading = np.arctan2(v[:, 1], v[:, 0])
    accel = np.gradient(speed, tm) if len(tm) > 1 else np.zeros(1)
    return RefinedTrajectory(tm, pm, speed, heading, accel)


class SmoothingBaseline:
    """Online seed-003 refinement for one track (same interface as ``GroundKalman``).

    Args:
        step: keep every ``step``-th update (seed: 5).
        window: trailing moving average over this many kept samples (seed: 3).
    """

    model = "seed003"

    def __init__(self, *, step: int = 5, window: int = 3) -> None:
        if step < 1 or window < 1:
            raise ConfigError(f"step and window must be >= 1, got {step}, {window}")
        self.step = int(step)
        self.window = int(window)
        self._samples: deque[tuple[float, NDArray[np.float64]]] = deque(maxlen=window)
        self._smoothed: deque[tuple[float, NDArray[np.float64]]] = deque(maxlen=2)
        self._speeds: deque[tuple[float, float]] = deque(maxlen=2)
        self._count = 0
        self._t: float | None = None
        self._last_xy: NDArray[np.float64] | None = None

    @property
    def ready(self) -> bool:
        """Whether two smoothed points exist, i.e. speed and heading are defined."""
        return len(self._smoothed) == 2

    @property
    def initialized(self) -> bool:
        return self._t is not None

    def update(self, t: float, xy: ArrayLike, pos_std: object = None) -> GroundState:
        """Take a position (2,) m at ``t`` s; ``pos_std`` is accepted and ignored."""
        z = np.asarray(xy, np.float64).reshape(-1)
        if z.shape != (2,) or not np.all(np.isfinite(z)):
            raise InputError(f"position must be 2 finite numbers, got {np.asarray(xy)!r}")
        if self._t is not None and t < self._t:
            raise InputError(f"time went backwards: {t} < {self._t}")
        self._t = float(t)
        self._last_xy = z
        if self._count % self.step == 0:
            self._samples.append((float(t), z))
            if len(self._samples) == self.window:
                tm = float(np.mean([s[0] for s in self._samples]))
                pm = np.mean([s[1] for s in self._samples], axis=0)
                self._smoothed.append((tm, pm))
                if len(self._smoothed) == 2:
                    (t0, p0), (t1, p1) = self._smoothed
                    self._speeds.append(
                        (0.5 * (t0 + t1), float(np.linalg.norm(p1 - p0)) / (t1 - t0))
                    )
        self._count += 1
        return self.state()

    def predict(self, t: float) -> GroundState:
        """The baseline has no motion model: the last estimate, stamped ``t``."""
        if self._t is None:
            raise InputError("SmoothingBaseline.predict before the first update")
        self._t = float(t)
        return self.state()

    def state(self) -> GroundState:
        if self._t is None or self._last_xy is None:
            raise InputError("SmoothingBaseline has no state before the first update")
        pos = self._smoothed[-1][1] if self._smoothed else self._last_xy
        vx = vy = speed = heading = accel = 0.0
        if self.ready:
            (t0, p0), (t1, p1) = self._smoothed
            vx, vy = (p1 - p0) / (t1 - t0)
            speed = math.hypot(vx, vy)
            heading = math.atan2(p1[1] - p0[1], p1[0] - p0[0])  # trajectory slope
            if len(self._speeds) == 2:
                (ta, sa), (tb, sb) = self._speeds
                accel = (sb - sa) / (tb - ta)
        return GroundState(
            t=self._t,
            x=float(pos[0]),
            y=float(pos[1]),
            vx=float(vx),
            vy=float(vy),
            ax=NAN,
            ay=NAN,
            pos_std_m=NAN,
            speed_mps=speed,
            speed_std_mps=NAN,
            heading_rad=heading,
            heading_std_rad=NAN,
            accel_mps2=accel,
            accel_std_mps2=NAN,
            cov=None,
        )
