"""Interacting-multiple-model ground filter: constant velocity and constant acceleration.

A vehicle cruising is best followed by a constant-velocity model (its acceleration states
only turn position noise into speed noise), one braking or pulling away by a
constant-acceleration one (a constant-velocity filter lags it). :class:`GroundIMM` runs
both on one six-element state ``(x, y, vx, vy, ax, ay)`` — the constant-velocity model
holds the acceleration at zero — and mixes them by how well each predicted the fixes
(Blom and Bar-Shalom's IMM: mix, predict, update, weigh by likelihood, combine). The
combined estimate and covariance (moment-matched) is what :meth:`state` reports, so the
acceleration and its σ come from the mixture: near zero while the vehicle cruises.

Same interface as :class:`rsu.track.kalman.GroundKalman` (it is one, with ``model``
``"imm"``): ``update``, ``predict``, ``hold_still``, ``state``, the innovation gate and
the restart after a run of gated fixes.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from rsu.errors import ConfigError, InputError
from rsu.track.kalman import GroundKalman, GroundState, _transition

#: Acceleration variance the constant-velocity model adds per step (m²/s⁴): it keeps the
#: model's covariance invertible while its acceleration is held at zero.
_CV_ACCEL_VAR = 1e-4
#: Default (constant velocity, constant acceleration) process noise.
DEFAULT_Q = (0.1, 3.0)


def _cv6(dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant velocity on the six-element state: acceleration reset to zero."""
    f1 = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    q1 = np.array([[q * dt**3 / 3, q * dt**2 / 2, 0.0], [q * dt**2 / 2, q * dt, 0.0],
                   [0.0, 0.0, _CV_ACCEL_VAR]])
    return np.kron(f1, np.eye(2)), np.kron(q1, np.eye(2))


class GroundIMM(GroundKalman):
    """IMM of a constant-velocity and a constant-acceleration Kalman filter.

    Args:
        q: (constant velocity, constant acceleration) process noise: white-noise
            acceleration (m²/s³) and jerk (m²/s⁵); default (0.1, 3.0): a quiet cruise
            model and a lively manoeuvre model (each filter alone needs a compromise:
            2.0 and 1.0). A single number scales both defaults.
        switch_time_s: mean time between changes of motion mode, s: the chance of a
            switch in a step of ``dt`` is ``1 − exp(−dt / switch_time_s)``.
        Others as :class:`GroundKalman`.
    """

    def __init__(self, *, q: float | tuple[float, float] | None = None,
                 switch_time_s: float = 3.0, **options: object) -> None:
        if q is None:
            qs = DEFAULT_Q
        elif isinstance(q, tuple):
            qs = (float(q[0]), float(q[1]))
        else:
            qs = (DEFAULT_Q[0] * float(q), DEFAULT_Q[1] * float(q))
        if not (qs[0] > 0 and qs[1] > 0):
            raise ConfigError(f"process noise q must be > 0, got {q}")
        if not switch_time_s > 0:
            raise ConfigError(f"switch_time_s must be > 0, got {switch_time_s}")
        super().__init__("ca", q=qs[1], **options)  # type: ignore[arg-type]
        self.model = "imm"  # type: ignore[assignment]
        self.q_models = qs
        self.switch_time_s = float(switch_time_s)
        #: per-model states and covariances; mode probabilities (cv, ca)
        self.xs: list[np.ndarray] = []
        self.Ps: list[np.ndarray] = []
        self.mu = np.array([0.5, 0.5])
        self._imm_steps: dict[float, tuple[tuple[np.ndarray, np.ndarray], ...]] = {}

    # --- the IMM cycle --------------------------------------------------------------------
    def _models(self, dt: float) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        steps = self._imm_steps.get(dt)
        if steps is None:
            if len(self._imm_steps) > 32:
                self._imm_steps.clear()
            steps = self._imm_steps[dt] = (_cv6(dt, self.q_models[0]),
                                           _transition("ca", dt, self.q_models[1]))
        return steps

    def _mixed_prediction(self, t: float) -> tuple[list[np.ndarray], list[np.ndarray],
                                                   np.ndarray]:
        assert self.t is not None
        dt = t - self.t
        if dt < 0:
            raise InputError(f"time went backwards: {t} < {self.t}")
        if dt == 0:
            return [x.copy() for x in self.xs], [p.copy() for p in self.Ps], self.mu.copy()
        p_sw = -math.expm1(-dt / self.switch_time_s)
        pi = np.array([[1.0 - p_sw, p_sw], [p_sw, 1.0 - p_sw]])
        c = pi.T @ self.mu  # predicted mode probabilities
        w = pi * self.mu[:, None] / np.maximum(c[None, :], 1e-300)  # w[i, j] = P(i | j)
        xs, ps = [], []
        for j, (f, qm) in enumerate(self._models(dt)):
            x0 = w[0, j] * self.xs[0] + w[1, j] * self.xs[1]
            p0 = sum(w[i, j] * (self.Ps[i] + np.outer(self.xs[i] - x0, self.xs[i] - x0))
                     for i in range(2))
            xs.append(f @ x0)
            ps.append(f @ p0 @ f.T + qm)
        return xs, ps, c

    def _split(self) -> None:
        """Both models start from the single estimate in ``x``, ``P``, equally likely."""
        self.xs, self.Ps = [self.x.copy(), self.x.copy()], [self.P.copy(), self.P.copy()]
        self.mu = np.array([0.5, 0.5])

    def _combine(self) -> None:
        x = self.mu[0] * self.xs[0] + self.mu[1] * self.xs[1]
        p = sum(self.mu[i] * (self.Ps[i] + np.outer(self.xs[i] - x, self.xs[i] - x))
                for i in range(2))
        self.x, self.P = x, 0.5 * (p + p.T)

    def predict(self, t: float) -> GroundState:
        """State extrapolated to time ``t`` without a measurement (a missed frame)."""
        if self.x is None:
            raise InputError("GroundIMM.predict before the first update")
        self.xs, self.Ps, self.mu = self._mixed_prediction(float(t))
        self.t = float(t)
        self._combine()
        return self.state()

    def update(self, t: float, xy: ArrayLike,
               pos_std: float | ArrayLike | None = None) -> GroundState:
        """Fuse a position ``xy`` (2,) m measured at ``t`` s with σ ``pos_std`` m."""
        z = np.asarray(xy, np.float64).reshape(-1)
        if z.shape != (2,) or not np.all(np.isfinite(z)):
            raise InputError(f"position must be 2 finite numbers, got {np.asarray(xy)!r}")
        r = self._r(pos_std)
        if self.x is None:
            state = super().update(t, z, r)
            self._split()
            return state
        t = float(t)
        xs, ps, c = self._mixed_prediction(t)
        log_l = np.zeros(2)
        gated = []
        for j in range(2):
            x, p = xs[j], ps[j]
            nu = z - x[:2]
            rj = r
            s = p[:2, :2] + rj
            d2 = float(nu @ np.linalg.solve(s, nu))
            if self.gate is not None and math.sqrt(max(d2, 0.0)) > self.gate:
                rj = r * (math.sqrt(d2) / self.gate)
                s = p[:2, :2] + rj
                d2 = float(nu @ np.linalg.solve(s, nu))
                gated.append(True)
            else:
                gated.append(False)
            k = np.linalg.solve(s, p[:2, :]).T  # P Hᵀ S⁻¹
            ikh = self._eye - k @ self._h
            xs[j] = x + k @ nu
            ps[j] = ikh @ p @ ikh.T + k @ rj @ k.T
            log_l[j] = -0.5 * d2 - 0.5 * math.log(max(float(np.linalg.det(s)), 1e-300))
        if self._restart_due(t, all(gated)):
            state = self._restart(t, z, r, self.x)  # the last combined state as the guess
            self._split()
            return state
        if all(gated):
            self.n_gated += 1
        lw = np.log(np.maximum(c, 1e-300)) + log_l
        mu = np.exp(lw - lw.max())
        self.mu = mu / mu.sum()
        self.xs, self.Ps, self.t = xs, ps, t
        self.n_updates += 1
        self._combine()
        return self.state()

    def hold_still(self, speed_std: float = 0.05, accel_std: float = 0.05) -> GroundState:
        """The zero-velocity update of :meth:`GroundKalman.hold_still`, in both models."""
        if self.x is None:
            raise InputError("GroundIMM.hold_still before the first update")
        for j in range(2):
            self.x, self.P = self.xs[j], self.Ps[j]
            super().hold_still(speed_std, accel_std)
            self.xs[j], self.Ps[j] = self.x, self.P
        self._combine()
        return self.state()

    def observe_velocity(self, v: ArrayLike, cov: ArrayLike, lag_s: float = 0.0,
                         gate: float | None = 3.0) -> GroundState:
        """The velocity measurement of :meth:`GroundKalman.observe_velocity`, in both
        models (the CV model, kept in CA form with zero acceleration, ignores the lag)."""
        if self.x is None:
            raise InputError("GroundIMM.observe_velocity before the first update")
        for j in range(2):
            self.x, self.P = self.xs[j], self.Ps[j]
            super().observe_velocity(v, cov, lag_s if j == 1 else 0.0, gate)
            self.xs[j], self.Ps[j] = self.x, self.P
        self._combine()
        return self.state()

