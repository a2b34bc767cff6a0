"""Ground-plane Kalman filter per track: position, speed, heading, acceleration ± σ.

One :class:`GroundKalman` follows one road user on the ground plane (metres, any
right-handed x/y frame, e.g. the scene frame or east/north). Two motion models:

* ``"cv"`` — constant velocity, state ``(x, y, vx, vy)``, driven by white-noise
  acceleration of spectral density ``q`` (m²/s³).
* ``"ca"`` — constant acceleration, state ``(x, y, vx, vy, ax, ay)``, driven by
  white-noise jerk of spectral density ``q`` (m²/s⁵).

Both use the exact discretisation of the continuous white-noise model for the actual
time step, so irregular frame times (dropped frames, a variable-rate stream) are
handled. Measurements are positions with a standard deviation per update
(``pos_std_m`` from localisation), or a 2×2 covariance.

Derived quantities come with first-order (Jacobian) standard deviations:
``speed = |v|``; ``heading = atan2(vy, vx)`` in the ground frame (radians,
counter-clockwise from +x; the clockwise-from-north message convention is applied by the
caller); ``accel`` = the longitudinal acceleration ``a·v/|v|`` (the rate of change of
speed, m/s²). The CV model estimates no acceleration: it reports 0 with σ = inf.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rsu.errors import ConfigError, InputError

MotionModel = Literal["cv", "ca"]

#: Below this speed (m/s) heading is undefined; its σ is reported as π.
MIN_HEADING_SPEED = 0.3


@dataclass(frozen=True, eq=False)
class GroundState:
    """Kinematic estimate of one road user at time ``t``.

    Attributes:
        t: seconds (the caller's clock, e.g. frame capture time).
        x, y: position, m. vx, vy: velocity, m/s. ax, ay: acceleration, m/s².
        pos_std_m: RMS of the x and y position standard deviations, m.
        speed_mps, speed_std_mps: speed over ground and its σ, m/s.
        heading_rad, heading_std_rad: ``atan2(vy, vx)`` and its σ, rad (σ = π when
            slower than :data:`MIN_HEADING_SPEED`).
        accel_mps2, accel_std_mps2: longitudinal acceleration and its σ, m/s².
        cov: full state covariance ((4, 4) CV or (6, 6) CA), or None (baseline).
    """

    t: float
    x: float
    y: float
    vx: float
    vy: float
    ax: float
    ay: float
    pos_std_m: float
    speed_mps: float
    speed_std_mps: float
    heading_rad: float
    heading_std_rad: float
    accel_mps2: float
    accel_std_mps2: float
    cov: NDArray[np.float64] | None = None


def _transition(model: MotionModel, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """State transition F and process noise Q for step ``dt`` s (exact discretisation)."""
    i2 = np.eye(2)
    if model == "cv":
        f1 = np.array([[1.0, dt], [0.0, 1.0]])
        q1 = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    else:
        f1 = np.array([[1.0, dt, dt**2 / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
        q1 = q * np.array(
            [
                [dt**5 / 20, dt**4 / 8, dt**3 / 6],
                [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                [dt**3 / 6, dt**2 / 2, dt],
            ]
        )
    # state order is (x, y, vx, vy[, ax, ay]): kron(per-axis block, I2)
    return np.kron(f1, i2), np.kron(q1, i2)


class GroundKalman:
    """Kalman filter on the ground plane for one track.

    Args:
        model: ``"cv"`` or ``"ca"``.
        q: process noise spectral density: acceleration (CV, m²/s³) or jerk (CA, m²/s⁵).
            Defaults: CV 2.0 (accelerations of a few m/s² over a second), CA 1.0.
        pos_std_m: default measurement standard deviation, m.
        init_speed_std: prior σ of each velocity component at the first fix, m/s.
        init_accel_std: prior σ of each acceleration component (CA), m/s², at the first
            fix and at a restart. Small: a road user's acceleration is about zero more often
            than not, and one that brakes shows it through the jerk noise within about two
            seconds (its speed lags meanwhile: tests/rsu/track/test_kalman.py); with 3.0
            the first seconds of every track fitted accelerations to the fixes' noise
            (fixed true camera, CenterNet, 60 s of the intersection, seeds 0 / 1 / 2:
            speed MAE 1.74 / 2.26 / 1.43 → 1.65 / 2.01 / 1.34 km/h with 0.3, positions
            within 1.3 %, conflicts found 12 / 24 / 23 → 12 / 25 / 22).
        gate: innovation gate, in σ of the innovation (None = off). A measurement whose
            Mahalanobis distance d from the prediction exceeds ``gate`` has its covariance
            inflated by d / gate (a Huber weight on the innovation): an outlier fix pulls
            the track a little instead of throwing it, and a track that really moved
            follows within a few updates, since its predicted covariance keeps growing.
    """

    def __init__(
        self,
        model: MotionModel = "ca",
        *,
        q: float | None = None,
        pos_std_m: float = 0.3,
        init_speed_std: float = 15.0,
        init_accel_std: float = 0.3,
        gate: float | None = None,
        reset_after_s: float | None = None,
    ) -> None:
        if model not in ("cv", "ca"):
            raise ConfigError(f"motion model must be 'cv' or 'ca', got {model!r}")
        q = (2.0 if model == "cv" else 1.0) if q is None else float(q)
        if q <= 0:
            raise ConfigError(f"process noise q must be > 0, got {q}")
        if pos_std_m <= 0:
            raise ConfigError(f"pos_std_m must be > 0, got {pos_std_m}")
        if gate is not None and not gate > 0:
            raise ConfigError(f"gate must be > 0 (or None), got {gate}")
        self.gate = None if gate is None else float(gate)
        if reset_after_s is not None and not reset_after_s >= 0:
            raise ConfigError(f"reset_after_s must be >= 0 (or None), got {reset_after_s}")
        self.reset_after_s = None if reset_after_s is None else float(reset_after_s)
        #: time of the first of the current run of gated updates (None: the last passed)
        self._gated_since: float | None = None
        #: number of times a run of gated updates re-started the filter at the measurement
        self.n_resets = 0
        #: number of updates whose measurement the gate down-weighted
        self.n_gated = 0
        self.model: MotionModel = model
        self.q = q
        self.pos_std_m = float(pos_std_m)
        self.init_speed_std = float(init_speed_std)
        self.init_accel_std = float(init_accel_std)
        self.n = 4 if model == "cv" else 6
        self.x: NDArray[np.float64] | None = None
        self.P: NDArray[np.float64] | None = None
        self.t: float | None = None
        self.n_updates = 0
        # (F, Q) per time step: frame intervals repeat, and building them dominates the cost
        self._steps: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._h = np.eye(2, self.n)
        self._eye = np.eye(self.n)

    @property
    def initialized(self) -> bool:
        return self.x is not None

    @property
    def disputed(self) -> bool:
        """True while a run of gated fixes lasts (see ``gate``): the fixes disagree with
        the state, which is then either fine and the fixes outliers, or wrong (the track
        took over another road user, the road user manoeuvred) and due a restart."""
        return self._gated_since is not None

    def _r(self, pos_std: float | ArrayLike | None) -> np.ndarray:
        if pos_std is None:
            return np.eye(2) * self.pos_std_m**2
        r = np.asarray(pos_std, np.float64)
        if r.ndim == 0:
            if not r > 0:
                raise InputError(f"pos_std must be > 0, got {float(r)}")
            return np.eye(2) * float(r) ** 2
        if r.shape != (2, 2):
            raise InputError(f"position covariance must be a scalar σ or (2, 2), got {r.shape}")
        return r

    def _predicted(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        assert self.x is not None and self.P is not None and self.t is not None
        dt = t - self.t
        if dt < 0:
            raise InputError(f"time went backwards: {t} < {self.t}")
        if dt == 0:
            return self.x, self.P
        step = self._steps.get(dt)
        if step is None:
            if len(self._steps) > 32:  # irregular stream: keep the cache small
                self._steps.clear()
            step = self._steps[dt] = _transition(self.model, dt, self.q)
        f, qm = step
        return f @ self.x, f @ self.P @ f.T + qm

    def predict(self, t: float) -> GroundState:
        """State extrapolated to time ``t`` without a measurement (a missed frame)."""
        if self.x is None:
            raise InputError("GroundKalman.predict before the first update")
        self.x, self.P = self._predicted(t)
        self.t = float(t)
        return self.state()

    def update(
        self, t: float, xy: ArrayLike, pos_std: float | ArrayLike | None = None
    ) -> GroundState:
        """Fuse a position ``xy`` (2,) m measured at ``t`` s with σ ``pos_std`` m."""
        z = np.asarray(xy, np.float64).reshape(-1)
        if z.shape != (2,) or not np.all(np.isfinite(z)):
            raise InputError(f"position must be 2 finite numbers, got {np.asarray(xy)!r}")
        r = self._r(pos_std)
        if self.x is None:
            self.x = np.zeros(self.n)
            self.x[:2] = z
            var = [r[0, 0], r[1, 1]] + [self.init_speed_std**2] * 2
            if self.n == 6:
                var += [self.init_accel_std**2] * 2
            self.P = np.diag(var)
            self.t = float(t)
            self.n_updates = 1
            return self.state()
        x, p = self._predicted(float(t))
        h = self._h
        nu = z - x[:2]
        s = p[:2, :2] + r  # H P Hᵀ + R with H selecting (x, y)
        det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
        s_inv = np.array([[s[1, 1], -s[0, 1]], [-s[1, 0], s[0, 0]]]) / det
        if self.gate is not None:
            d = math.sqrt(max(float(nu @ s_inv @ nu), 0.0))
            if self._restart_due(float(t), d > self.gate):
                return self._restart(float(t), z, r, x)
            if d > self.gate:
                r = r * (d / self.gate)
                s = p[:2, :2] + r
                det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
                s_inv = np.array([[s[1, 1], -s[0, 1]], [-s[1, 0], s[0, 0]]]) / det
                self.n_gated += 1
        k = p[:, :2] @ s_inv  # P Hᵀ S⁻¹
        x = x + k @ nu
        # Joseph form: stays symmetric positive-definite over thousands of updates
        ikh = self._eye - k @ h
        p = ikh @ p @ ikh.T + k @ r @ k.T
        self.x, self.P, self.t = x, p, float(t)
        self.n_updates += 1
        return self.state()

    def _restart_due(self, t: float, gated: bool) -> bool:
        """Track the current run of gated fixes; True when it has lasted
        ``reset_after_s`` (the caller then restarts the filter at the fix)."""
        if not gated:
            self._gated_since = None
            return False
        if self._gated_since is None:
            self._gated_since = t
            return False
        return self.reset_after_s is not None and t - self._gated_since >= self.reset_after_s

    def _restart(self, t: float, z: np.ndarray, r: np.ndarray, x: np.ndarray) -> GroundState:
        """Start again at measurement ``z``: the fixes have disagreed with the prediction
        for ``reset_after_s``, so the state is wrong (a track that took over another road
        user, a filter left behind by a manoeuvre), and the gate would only let it creep
        towards the fixes. The velocity is kept as a guess, with its prior σ."""
        x = x.copy()
        x[:2] = z
        if self.n == 6:
            x[4:] = 0.0
        var = [r[0, 0], r[1, 1]] + [self.init_speed_std**2] * 2
        if self.n == 6:
            var += [self.init_accel_std**2] * 2
        self.x, self.P, self.t = x, np.diag(var), t
        self.P[0, 1] = self.P[1, 0] = r[0, 1]
        self._gated_since = None
        self.n_resets += 1
        self.n_updates += 1
        return self.state()

    def hold_still(self, speed_std: float = 0.05, accel_std: float = 0.05) -> GroundState:
        """Fuse a zero-velocity (and, CA, zero-acceleration) pseudo-measurement at the
        current time: the road user is known to stand still (its image box has not moved),
        which its jittery ground fixes cannot tell (a zero-velocity update, as inertial
        navigation does at rest). ``speed_std`` m/s and ``accel_std`` m/s² per component."""
        if self.x is None or self.P is None:
            raise InputError("GroundKalman.hold_still before the first update")
        if not (speed_std > 0 and accel_std > 0):
            raise InputError(f"hold_still: σ must be > 0, got {speed_std}, {accel_std}")
        m = self.n - 2
        h = np.zeros((m, self.n))
        h[:, 2:] = np.eye(m)
        r = np.diag([speed_std**2] * 2 + [accel_std**2] * (m - 2))
        return self._fuse(h, r)

    def _fuse(self, h: np.ndarray, r: np.ndarray, z: np.ndarray | None = None,
              gate: float | None = None) -> GroundState:
        """Fuse the measurement ``h x = z`` (None: the pseudo-measurement ``h x = 0``)
        with covariance ``r`` (Joseph form). With ``gate``, a measurement whose
        normalised innovation exceeds it (σ, as a χ² of the measurement's dimension
        times ``gate²``) leaves the state unchanged."""
        assert self.x is not None and self.P is not None
        p = self.P
        s = h @ p @ h.T + r
        innov = -(h @ self.x) if z is None else z - h @ self.x
        if gate is not None and float(innov @ np.linalg.solve(s, innov)) > gate**2 * len(innov):
            return self.state()
        k = np.linalg.solve(s, h @ p).T  # P Hᵀ S⁻¹ (S symmetric)
        self.x = self.x + k @ innov
        ikh = self._eye - k @ h
        self.P = ikh @ p @ ikh.T + k @ r @ k.T
        return self.state()

    def observe_velocity(self, v: ArrayLike, cov: ArrayLike, lag_s: float = 0.0,
                         gate: float | None = 3.0) -> GroundState:
        """Fuse a measured velocity ``v`` (2,) m/s with covariance ``cov`` (2, 2) at the
        current time: the mean velocity over the last ``2 * lag_s`` seconds (a
        displacement over that span), i.e. the velocity ``lag_s`` ago, which the CA model
        relates to the state as ``v - a * lag_s``. Skipped (state unchanged) when its
        normalised innovation exceeds ``gate`` σ (None: never)."""
        if self.x is None or self.P is None:
            raise InputError("GroundKalman.observe_velocity before the first update")
        z = np.asarray(v, np.float64).reshape(2)
        r = np.asarray(cov, np.float64).reshape(2, 2)
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(r)) and lag_s >= 0):
            raise InputError(f"observe_velocity: bad velocity {z} / covariance / lag {lag_s}")
        h = np.zeros((2, self.n))
        h[:, 2:4] = np.eye(2)
        if self.n == 6:
            h[:, 4:6] = -lag_s * np.eye(2)
        return self._fuse(h, r, z, gate)

    def align_with_body(self, heading_rad: float, std_rad: float,
                        min_speed_mps: float = 2.0,
                        max_slip_rad: float = math.radians(30.0)) -> GroundState:
        """Fuse "no velocity across the body axis" at the current time: a vehicle moves
        along its length (no side slip at road speeds), and the template fit measures that
        axis (``heading_rad``, either direction) with σ ``std_rad``. The velocity's
        direction then comes from the fit's heading as well as from the fixes' track.
        Skipped below ``min_speed_mps`` (the direction of a crawl is noise anyway) and
        when the filter's heading is more than ``max_slip_rad`` off the axis (a fit that
        flipped the vehicle sideways, or a track that just took over another road user)."""
        if self.x is None or self.P is None:
            raise InputError("GroundKalman.align_with_body before the first update")
        if not (std_rad > 0 and math.isfinite(heading_rad)):
            raise InputError(f"align_with_body: bad heading {heading_rad} / σ {std_rad}")
        vx, vy = float(self.x[2]), float(self.x[3])
        speed = math.hypot(vx, vy)
        if speed < min_speed_mps:
            return self.state()
        c, s_ = math.cos(heading_rad), math.sin(heading_rad)
        slip = math.asin(min(1.0, abs(-s_ * vx + c * vy) / speed))
        if slip > max_slip_rad:
            return self.state()
        h = np.zeros((1, self.n))
        h[0, 2], h[0, 3] = -s_, c
        return self._fuse(h, np.array([[(speed * std_rad) ** 2 + 0.05**2]]))

    def state(self) -> GroundState:
        """Current estimate with derived speed, heading and acceleration."""
        if self.x is None or self.P is None or self.t is None:
            raise InputError("GroundKalman has no state before the first update")
        x, p = self.x, self.P
        vx, vy = x[2], x[3]
        pv = p[2:4, 2:4]
        speed = math.hypot(vx, vy)
        if speed > 1e-9:
            js = np.array([vx, vy]) / speed
            speed_std = math.sqrt(max(js @ pv @ js, 0.0))
        else:
            speed_std = math.sqrt(max(np.trace(pv) / 2, 0.0))
        heading = math.atan2(vy, vx)
        if speed >= MIN_HEADING_SPEED:
            jh = np.array([-vy, vx]) / speed**2
            heading_std = min(math.sqrt(max(jh @ pv @ jh, 0.0)), math.pi)
        else:
            heading_std = math.pi
        if self.n == 6:
            ax, ay = x[4], x[5]
            if speed > 1e-9:
                u = np.array([vx, vy]) / speed
                a = np.array([ax, ay])
                along = float(a @ u)
                # d(a·v/|v|)/dv = (a − along·u)/|v|, d/da = u
                j = np.concatenate([(a - along * u) / speed, u])
                accel_std = math.sqrt(max(j @ p[2:6, 2:6] @ j, 0.0))
            else:
                along = math.hypot(ax, ay)
                accel_std = math.sqrt(max(np.trace(p[4:6, 4:6]) / 2, 0.0))
        else:
            ax = ay = along = 0.0
            accel_std = math.inf
        cov = p.copy()
        cov.flags.writeable = False
        return GroundState(
            t=self.t,
            x=float(x[0]),
            y=float(x[1]),
            vx=float(vx),
            vy=float(vy),
            ax=float(ax),
            ay=float(ay),
            pos_std_m=math.sqrt(max((p[0, 0] + p[1, 1]) / 2, 0.0)),
            speed_mps=speed,
            speed_std_mps=speed_std,
            heading_rad=heading,
            heading_std_rad=heading_std,
            accel_mps2=float(along),
            accel_std_mps2=accel_std,
            cov=cov,
        )
