"""``SelfCalibrator``: the running camera estimate fed by passing vehicles.

Use::

    cal = SelfCalibrator(image_size=(1280, 720))
    for obs in observations:          # VehicleObservation, one per vehicle per frame
        cal.update(obs)               # cheap: bookkeeping, a closed-form pose, move check
        if cal.pending >= 10:
            cal.refine()              # off the hot path: robust joint fit of the window
    est = cal.estimate()              # camera, uncertainty, n_vehicles, converged flag
    cam = cal.published               # the last camera *version* handed to the pipeline

How it works: observations accumulate in a bounded sliding window of tracks. The first
refinement with enough vehicles bootstraps the camera by a grid over focal length and tilt
(:mod:`calibration.selfcal.init`) and the best hypotheses are polished by the joint fit;
later refinements warm-start from the current estimate, so a refinement after a few new
vehicles takes a few iterations. When the window is full, the oldest tracks are
marginalised into a Gaussian prior on the camera, so the cost of a refinement stays flat
while the information of every vehicle seen is kept. Keypoints whose residual exceeds
``outlier_sigmas`` noise levels are rejected (and re-admitted if a later camera explains
them); observations left with too few keypoints are dropped. A new camera version is
published only when it is better supported than the published one (its uncertainty,
normalised by the accuracy goals, shrank by ``publish_improvement``).

Camera moved: once a version is published, the first observation of every new vehicle is
placed on the ground with the current camera (pose and size factor, a 4-parameter robust
fit) and its median keypoint residual and size factor recorded.
When the median over the last ``moved_window`` vehicles exceeds ``moved_ratio`` times the
median of the vehicles before them, or their fitted size factor shifts by more than
``moved_scale`` (a bumped pole, a re-aimed or re-zoomed camera), the
calibrator forgets every vehicle but the suspicious recent ones, drops its prior, and
bootstraps again; the next estimate with ``publish_min_vehicles`` vehicles becomes a new
version regardless of the old camera's support. ``moved_events`` records each detection.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from calibration.camera import Camera
from calibration.errors import CalibrationError
from calibration.selfcal.init import bootstrap_candidates
from calibration.selfcal.joint import (
    FitResult,
    FitSettings,
    GaussianPrior,
    WindowData,
    fit,
    globals_to_camera_terms,
    marginal_information,
    reprojection,
)
from calibration.selfcal.model import ground_poses, undistort_observed
from calibration.selfcal.observation import VehicleObservation
from calibration.templates import NUM_KEYPOINTS, TEMPLATES, VehicleTemplate

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Keypoint planes of the contract (wheels, lights, roof).
_PLANE_OF_KEYPOINT = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2])


@dataclass(frozen=True)
class SelfCalConfig:
    """Settings of the self-calibrator (defaults suit 1-2 px keypoint noise).

    Attributes:
        sigma_px: keypoint noise, px (the floor when ``sigma_fraction`` is set).
        sigma_fraction: keypoint noise as a fraction of the vehicle's keypoint extent
            (the diagonal of its visible keypoints' bounding box); a network's keypoint
            errors grow with the crop it sees, so a near bus must not outweigh ten far
            cars. Each observation's noise is ``max(sigma_px, sigma_fraction × extent)``;
            0 (the default) keeps one noise level for all.
        size_prior_std: relative spread of vehicle size within a class (prior on the
            per-vehicle size factor ``s ~ N(1, std²)``).
        loss: robust loss: soft_l1, cauchy, huber or linear.
        f_scale: loss scale, in noise units.
        estimate_k1: also estimate the Tsai radial distortion.
        accel_std: m/s², acceleration std of tracked vehicles (the motion term that ties
            the observations of one track together; 0 disables).
        yaw_rate_std: rad/s, yaw-rate std of tracked vehicles (0 disables).
        motion_loss: robust loss of those motion terms (cauchy; linear = quadratic), so
            that a tracker's identity switch does not bend the camera.
        plane_weights: residual weight of wheel, light and roof keypoints (the source
            report found the wheel and light planes the most reliable across models).
        min_visible: observations with fewer visible keypoints are ignored.
        bootstrap_vehicles: vehicles needed before the first camera is attempted.
        bootstrap_max_obs: vehicles used by the bootstrap grid.
        max_tracks: sliding-window size in tracks; older tracks are marginalised.
        max_obs_per_track: observations kept per track (consecutive frames add little).
        min_track_dt: s between kept observations of one track.
        outlier_sigmas: keypoints with a residual beyond this many noise levels are
            rejected.
        max_iter: LM iterations per refinement.
        converged_rel_std: the estimate counts as converged when the relative std of f and
            of the height are below this...
        converged_angle_std_deg: ...and the std of tilt and roll below this (deg)...
        converged_min_vehicles: ...with at least this many vehicles.
        goal_rel: relative accuracy goal of f and height (normalises the support score).
        goal_angle_deg: accuracy goal of tilt and roll, deg.
        publish_min_vehicles: vehicles needed before the first camera version.
        publish_improvement: a new version needs the support score to drop by this
            fraction.
        publish_stable: the first version (and the first after a moved camera) waits until
            this many consecutive estimates, the newest resting on more observations than
            the oldest, agree on f and height within ``publish_stable_rel`` (1: publish the
            first estimate with enough vehicles). Early solves can sit in the wrong branch
            of the f / tilt ambiguity with an uncertainty that does not show it.
        publish_stable_rel: relative spread (max / min − 1) allowed for that agreement.
            8 %: on the real clip video03 the estimates on 13-16 vehicles still drift
            5-6 % in height from one refinement to the next (5 % left two runs of three
            uncalibrated at the end of its 28 s); the wrong-branch solves before them
            jump 10-40 %.
        max_rmse_sigmas: a fit whose inlier reprojection RMSE exceeds this many noise
            levels is not trusted (the camera is re-bootstrapped at the next refinement).
        max_history: refinement summaries kept in ``history`` (the oldest are dropped).
        moved_window: vehicles whose placement residual is compared with the earlier ones
            to detect a moved camera (0 disables the detection).
        moved_ratio: the camera counts as moved when the median placement residual of the
            last ``moved_window`` vehicles exceeds this multiple of the earlier median...
        moved_scale: ...or their median log size factor differs from the earlier one by
            more than this (0.05: 5 %; a zoom shows here).
        moved_min_baseline: earlier vehicles needed before the comparison is made.
        moved_confirm: consecutive new vehicles for which the test must hold.
    """

    sigma_px: float = 1.5
    sigma_fraction: float = 0.0
    size_prior_std: float = 0.04
    loss: str = "soft_l1"
    f_scale: float = 2.0
    estimate_k1: bool = False
    accel_std: float = 1.5
    yaw_rate_std: float = 0.15
    motion_loss: str = "cauchy"
    plane_weights: tuple[float, float, float] = (1.0, 1.0, 0.8)
    min_visible: int = 5
    bootstrap_vehicles: int = 5
    bootstrap_max_obs: int = 12
    max_tracks: int = 150
    max_obs_per_track: int = 8
    min_track_dt: float = 0.25
    outlier_sigmas: float = 4.0
    max_iter: int = 60
    converged_rel_std: float = 0.005
    converged_angle_std_deg: float = 0.15
    converged_min_vehicles: int = 20
    goal_rel: float = 0.01
    goal_angle_deg: float = 0.3
    publish_min_vehicles: int = 5
    publish_improvement: float = 0.1
    publish_stable: int = 3
    publish_stable_rel: float = 0.08
    max_rmse_sigmas: float = 4.0
    max_history: int = 1000
    moved_window: int = 10
    moved_ratio: float = 1.6
    moved_scale: float = 0.05
    moved_min_baseline: int = 15
    moved_confirm: int = 3

    def fit_settings(self) -> FitSettings:
        return FitSettings(
            sigma_px=self.sigma_px,
            size_prior_std=self.size_prior_std,
            loss=self.loss,
            f_scale=self.f_scale,
            estimate_k1=self.estimate_k1,
            accel_std=self.accel_std,
            yaw_rate_std=self.yaw_rate_std,
            motion_loss=self.motion_loss,
        )


@dataclass(frozen=True)
class SelfCalEstimate:
    """One camera estimate of the self-calibrator.

    Attributes:
        camera: the camera in the scene frame (yaw 0, above the origin).
        f: px; height: m; tilt, roll: rad; k1: 1/px².
        covariance: (n, n) covariance of ``[f px, height m, tilt rad, roll rad(, k1)]``.
        n_vehicles: vehicles (tracks) the estimate rests on, marginalised ones included.
        n_observations: observations used (window plus marginalised).
        rmse_px: inlier keypoint reprojection RMSE over the window, px.
        converged: uncertainty below the configured thresholds (see SelfCalConfig).
        support: max of the stds normalised by the accuracy goals (lower is better).
        version: camera version if this estimate was published, else None.
    """

    camera: Camera
    f: float
    height: float
    tilt: float
    roll: float
    k1: float
    covariance: FloatArray
    n_vehicles: int
    n_observations: int
    rmse_px: float
    converged: bool
    support: float
    version: int | None = None

    @property
    def std(self) -> FloatArray:
        """Standard deviations of ``[f, height, tilt, roll(, k1)]`` (px, m, rad, rad)."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def summary(self) -> dict[str, Any]:
        """History entry: n_vehicles, f_px, camera_height_m, tilt_deg, roll_deg."""
        return {
            "n_vehicles": self.n_vehicles,
            "f_px": self.f,
            "camera_height_m": self.height,
            "tilt_deg": math.degrees(self.tilt),
            "roll_deg": math.degrees(self.roll),
        }

    def to_json(self) -> dict[str, Any]:
        """The ``rsu calibrate vehicles`` output fields (without ``history``)."""
        sd = self.std
        unc: dict[str, Any] = {
            "f_px": float(sd[0]),
            "camera_height_m": float(sd[1]),
            "tilt_deg": math.degrees(float(sd[2])),
            "roll_deg": math.degrees(float(sd[3])),
            "converged": self.converged,
            "support": self.support,
            "covariance": self.covariance.tolist(),
            "covariance_order": ["f_px", "camera_height_m", "tilt_rad", "roll_rad"]
            + (["k1"] if len(sd) > 4 else []),
        }
        if len(sd) > 4:
            unc["k1"] = float(sd[4])
        return {
            "f_px": self.f,
            "camera_height_m": self.height,
            "tilt_deg": math.degrees(self.tilt),
            "roll_deg": math.degrees(self.roll),
            "k1": self.k1,
            "cx": float(self.camera.cx),
            "cy": float(self.camera.cy),
            "R": self.camera.R.tolist(),
            "T": self.camera.T.tolist(),
            "n_vehicles": self.n_vehicles,
            "n_observations": self.n_observations,
            "reprojection_rmse_px": self.rmse_px,
            "uncertainty": unc,
        }


@dataclass
class _Obs:
    t: float
    track_id: int
    cls: str
    uv: FloatArray  # (12, 2)
    weight: FloatArray  # (12,) score × plane weight × (sigma_px / sigma)², 0 = unseen
    tmpl: FloatArray  # (12, 3)
    sigma: float = 0.0  # this observation's keypoint noise, px (0: ``sigma_px``)
    pose: FloatArray | None = None
    inlier: NDArray[np.bool_] = field(default_factory=lambda: np.ones(NUM_KEYPOINTS, bool))
    active: bool = True


@dataclass
class _Track:
    obs: list[_Obs] = field(default_factory=list)
    scale: float = 1.0
    last_t: float = -math.inf


class SelfCalibrator:
    """Camera self-calibration from vehicle keypoints (see the module docstring).

    Args:
        image_size: (W, H) px.
        principal_point: (cx, cy) px; default the image centre.
        templates: class → template; default the built-in ones.
        config: settings.
    """

    def __init__(
        self,
        image_size: tuple[int, int],
        principal_point: tuple[float, float] | None = None,
        templates: dict[str, VehicleTemplate] | None = None,
        config: SelfCalConfig | None = None,
    ) -> None:
        w, h = (int(v) for v in image_size)
        if w <= 0 or h <= 0:
            raise CalibrationError(f"image_size: must be positive, got {image_size}")
        self.image_size = (w, h)
        cx, cy = principal_point if principal_point is not None else (w / 2.0, h / 2.0)
        if not (np.isfinite(cx) and np.isfinite(cy)):
            raise CalibrationError(f"principal_point: must be finite, got {principal_point}")
        self.cx, self.cy = float(cx), float(cy)
        self.r_ref = 0.5 * math.hypot(w, h)
        self.templates = dict(templates) if templates is not None else dict(TEMPLATES)
        if not self.templates:
            raise CalibrationError("templates: empty")
        self.config = config or SelfCalConfig()
        self._settings = self.config.fit_settings()
        self._plane_w = np.asarray(self.config.plane_weights, dtype=np.float64)[_PLANE_OF_KEYPOINT]
        self._tracks: OrderedDict[int, _Track] = OrderedDict()
        self._glob: FloatArray | None = None
        self._prior: GaussianPrior | None = None
        self._n_marg_tracks = 0
        self._n_marg_obs = 0
        self._pending = 0
        self._estimate: SelfCalEstimate | None = None
        self._published: SelfCalEstimate | None = None
        self._version = 0
        self.history: list[dict[str, Any]] = []
        #: the latest estimates before the first version: (observations, f, height)
        self._candidates: list[tuple[int, float, float]] = []
        self.n_seen = 0
        # Camera-moved detection: (track id, residual px) of the newest vehicles, and the
        # residuals of the vehicles before them (the reference).
        self._recent: deque[tuple[int, float, float]] = deque(
            maxlen=max(1, self.config.moved_window)
        )  # (track id, residual px, log size factor)
        self._reference: deque[tuple[float, float]] = deque(maxlen=200)
        self._rebase = False
        self._suspect = 0
        self.moved_events: list[dict[str, Any]] = []

    # --- feeding ----------------------------------------------------------------------------
    @property
    def pending(self) -> int:
        """Observations accepted since the last refinement."""
        return self._pending

    @property
    def n_vehicles(self) -> int:
        """Tracks with at least one active observation, marginalised ones included."""
        live = sum(1 for tr in self._tracks.values() if any(o.active for o in tr.obs))
        return live + self._n_marg_tracks

    def wants(self, track_id: int) -> bool:
        """Whether an observation of ``track_id`` could still be kept: False once the
        calibrator holds ``max_obs_per_track`` of it (it refuses the rest). True again after
        a moved camera dropped the track. A cheap read, safe from another thread than the
        one feeding :meth:`update` (producers use it to skip work on refused vehicles)."""
        track = self._tracks.get(track_id)
        return track is None or len(track.obs) < self.config.max_obs_per_track

    def update(self, obs: VehicleObservation) -> bool:
        """Take one observation; returns whether it was kept.

        Cheap: validates, applies the per-track thinning, and when a camera is known
        places the vehicle on the ground in closed form; once a version is published, the
        first observation of each new vehicle also gets a 4-parameter placement fit for
        the camera-moved check (a few ms). Raises CalibrationError for a class without a
        template.
        """
        self.n_seen += 1
        tmpl = self.templates.get(obs.cls)
        if tmpl is None:
            raise CalibrationError(
                f"class {obs.cls!r}: no template (known: {', '.join(sorted(self.templates))})"
            )
        vis = obs.visible
        if int(vis.sum()) < self.config.min_visible:
            return False
        track = self._tracks.get(obs.track_id)
        if track is not None:
            if len(track.obs) >= self.config.max_obs_per_track:
                return False
            if obs.t - track.last_t < self.config.min_track_dt:
                return False
        else:
            track = _Track()
            self._tracks[obs.track_id] = track
        weight = np.where(vis, obs.keypoints[:, 2] * self._plane_w, 0.0)
        sigma = self.config.sigma_px
        if self.config.sigma_fraction > 0:
            uv = obs.uv[vis]
            extent = float(np.hypot(*(uv.max(axis=0) - uv.min(axis=0))))
            sigma = max(sigma, self.config.sigma_fraction * extent)
            weight = weight * (self.config.sigma_px / sigma) ** 2
        item = _Obs(obs.t, obs.track_id, obs.cls, obs.uv.copy(), weight, tmpl.keypoints,
                    sigma=sigma)
        if self._glob is not None:
            item.pose = self._closed_form_poses([item])[0]
        new_track = not track.obs
        track.obs.append(item)
        track.last_t = obs.t
        self._pending += 1
        if new_track:
            self._watch_for_move(item)
        return True

    # --- camera moved -----------------------------------------------------------------------
    @property
    def camera_moved(self) -> int:
        """How many times a moved camera was detected."""
        return len(self.moved_events)

    def _placement_check(self, item: _Obs) -> tuple[float, float]:
        """Place ``item`` with the current camera: a 4-parameter robust fit of its pose and
        size factor from the closed-form start. Returns (median keypoint residual px,
        log size factor); (inf, 0) when it cannot be placed.

        A camera that moved shows in both: tilt/height changes leave shape residuals, a
        zoom (f) is absorbed by the size factor, which then leaves its class' range.
        """
        from scipy.optimize import least_squares

        if item.pose is None or not np.all(np.isfinite(item.pose)):
            return math.inf, 0.0
        data, _ = self._window([item])
        vis = data.weight[0] > 0
        glob = self._glob

        def resid(x: FloatArray) -> FloatArray:
            err, _ = reprojection(glob, x[None, :3], np.exp(x[3:4]), data)
            return err[0][vis].ravel()

        x0 = np.r_[item.pose, 0.0]
        sigma = max(item.sigma, self.config.sigma_px)
        try:
            sol = least_squares(resid, x0, loss="soft_l1", f_scale=2.0 * sigma, max_nfev=30)
        except ValueError:  # non-finite residuals at the start
            return math.inf, 0.0
        norm = np.linalg.norm(sol.fun.reshape(-1, 2), axis=1) * (self.config.sigma_px / sigma)
        return float(np.median(norm)), float(sol.x[3])

    def _watch_for_move(self, item: _Obs) -> None:
        cfg = self.config
        if cfg.moved_window <= 0 or self._published is None or self._glob is None:
            return
        if len(self._recent) == self._recent.maxlen:
            self._reference.append(self._recent[0][1:])
        res, log_s = self._placement_check(item)
        self._recent.append((item.track_id, res, log_s))
        if len(self._reference) < cfg.moved_min_baseline or len(self._recent) < cfg.moved_window:
            return
        ref = np.array(self._reference)
        rec = np.array([r[1:] for r in self._recent])
        ref_res, ref_s = np.median(ref, axis=0)
        now_res, now_s = np.median(rec, axis=0)
        # Size test: the median log size factor of the window against the reference's,
        # beyond 4 standard errors of a median (robust spread) and moved_scale at least.
        mad = 1.4826 * float(np.median(np.abs(ref[:, 1] - ref_s)))
        s_thr = max(cfg.moved_scale, 4.0 * 1.25 * mad / math.sqrt(len(rec)))
        res_moved = now_res > cfg.moved_ratio * max(ref_res, 0.5 * cfg.sigma_px)
        size_moved = abs(now_s - ref_s) > s_thr
        if not (res_moved or size_moved):
            self._suspect = 0
            return
        self._suspect += 1
        if self._suspect < cfg.moved_confirm:
            return  # a few odd vehicles in a row are not yet a moved camera
        self._suspect = 0
        # The suspicious vehicles: those that fail the same tests one by one.
        keep = {
            tid
            for tid, r, ls in self._recent
            if (res_moved and r > cfg.moved_ratio * ref_res)
            or (
                size_moved
                and (ls - ref_s) * (now_s - ref_s) > 0
                and abs(ls - ref_s) > 0.5 * abs(now_s - ref_s)
            )
        }
        event = {
            "n_seen": self.n_seen,
            "t": item.t,
            "residual_px": float(now_res),
            "reference_px": float(ref_res),
            "size_factor": math.exp(now_s - ref_s),
            "kept_vehicles": len(keep),
            "version_before": self._version,
        }
        self.moved_events.append(event)
        log.warning(
            "camera moved? placement residual %.1f px vs %.1f px before, size factor %.3f: "
            "re-calibrating from the %d newest vehicles",
            event["residual_px"],
            event["reference_px"],
            event["size_factor"],
            len(keep),
        )
        self._forget(keep)

    def _forget(self, keep: set[int]) -> None:
        """Start over after a moved camera: drop every track but ``keep`` and every
        estimate; the kept tracks' observations are re-placed by the next solve."""
        for tid in list(self._tracks):
            if tid not in keep:
                del self._tracks[tid]
        for tr in self._tracks.values():
            tr.scale = 1.0
            for o in tr.obs:
                o.pose, o.active = None, True
                o.inlier = np.ones(NUM_KEYPOINTS, dtype=bool)
        self._glob = None
        self._prior = None
        self._n_marg_tracks = self._n_marg_obs = 0
        self._estimate = None
        self._recent.clear()
        self._reference.clear()
        self._candidates.clear()
        self._rebase = True

    # --- estimation -------------------------------------------------------------------------
    def estimate(self, *, refine: bool = True) -> SelfCalEstimate | None:
        """The current estimate (refined first when observations are pending)."""
        if refine and (self._pending or self._estimate is None):
            self.refine()
        return self._estimate

    @property
    def published(self) -> SelfCalEstimate | None:
        """The last published camera version (None before the first)."""
        return self._published

    @property
    def version(self) -> int:
        """Number of camera versions published so far."""
        return self._version

    def refine(self, *, full: bool = False) -> SelfCalEstimate | None:
        """Robust joint fit of the window; returns the new estimate (None when there are
        not yet enough vehicles to bootstrap, or the bootstrap failed).

        Normally incremental: poses, sizes and outlier flags carry over from the last
        refinement and only new vehicles start from their closed-form placement.
        ``full=True`` starts every vehicle afresh from the current camera (all keypoints
        re-admitted), e.g. after the camera was bumped.
        """
        self._pending = 0
        if full:
            for tr in self._tracks.values():
                tr.scale = 1.0
                for o in tr.obs:
                    o.pose, o.active = None, True
                    o.inlier = np.ones(NUM_KEYPOINTS, dtype=bool)
        if self._glob is None and not self._bootstrap():
            return None
        self._marginalise_overflow()
        result, items = self._fit_window(self._glob)
        if result is None:
            return self._estimate
        rmse = self._rmse(result)
        sig = np.array([max(o.sigma, self.config.sigma_px) for o in items])[:, None]
        rmse_sigmas = self._rmse_of(result.residual_px / sig)
        if not np.isfinite(rmse_sigmas) or rmse_sigmas > self.config.max_rmse_sigmas:
            log.warning("self-calibration fit rejected (rmse %.2f px); re-bootstrapping", rmse)
            self._glob = None
            self._prior = None
            self._n_marg_tracks = self._n_marg_obs = 0
            self._recent.clear()  # residuals against a camera no longer trusted
            self._reference.clear()
            return self._estimate
        self._glob = result.glob
        est = self._make_estimate(result, items, rmse)
        self._estimate = est
        self.history.append(est.summary())
        del self.history[: -self.config.max_history]
        self._maybe_publish(est)
        return self._estimate

    # --- internals --------------------------------------------------------------------------
    def _closed_form_poses(self, items: list[_Obs]) -> FloatArray:
        assert self._glob is not None
        f, h, tilt, roll, k1 = globals_to_camera_terms(self._glob, self.r_ref)
        uv = np.stack([o.uv for o in items])
        w = np.stack([o.weight * o.inlier for o in items])
        tm = np.stack([o.tmpl for o in items])
        uv_u = undistort_observed(uv, k1, self.cx, self.cy)
        return ground_poses(uv_u, w, tm, f, h, tilt, roll, self.cx, self.cy)

    def _window(self, items: list[_Obs]) -> tuple[WindowData, FloatArray]:
        """WindowData of ``items`` and the start scales of their tracks."""
        track_ids = list(dict.fromkeys(o.track_id for o in items))
        index = {tid: i for i, tid in enumerate(track_ids)}
        slots: dict[int, int] = {}
        slot = np.empty(len(items), dtype=np.int64)
        for i, o in enumerate(items):
            slot[i] = slots.get(o.track_id, 0)
            slots[o.track_id] = slot[i] + 1
        data = WindowData(
            uv=np.stack([o.uv for o in items]),
            weight=np.stack([o.weight * o.inlier for o in items]),
            tmpl=np.stack([o.tmpl for o in items]),
            track=np.array([index[o.track_id] for o in items], dtype=np.int64),
            slot=slot,
            n_tracks=len(track_ids),
            cx=self.cx,
            cy=self.cy,
            r_ref=self.r_ref,
            t=np.array([o.t for o in items]),
        )
        scales = np.array([self._tracks[tid].scale for tid in track_ids])
        return data, scales

    def _active_items(self) -> list[_Obs]:
        return [o for tr in self._tracks.values() for o in tr.obs if o.active]

    def _bootstrap(self) -> bool:
        tracks = [tr for tr in self._tracks.values() if any(o.active for o in tr.obs)]
        if len(tracks) < self.config.bootstrap_vehicles:
            return False
        # One observation per track, the best-seen ones, for the grid.
        firsts = [
            max((o for o in tr.obs if o.active), key=lambda o: o.weight.sum()) for tr in tracks
        ]
        firsts.sort(key=lambda o: -float(np.count_nonzero(o.weight)))
        sample = firsts[: self.config.bootstrap_max_obs]
        data, _ = self._window(sample)
        cands = bootstrap_candidates(
            data.uv,
            data.weight,
            data.tmpl,
            self.image_size,
            self.cx,
            self.cy,
            trunc_px=8.0 * self.config.sigma_px,
        )
        best: tuple[float, FloatArray] | None = None
        for f0, h0, t0, r0 in cands:
            glob0 = np.array([f0, h0, t0, r0] + ([0.0] if self._settings.estimate_k1 else []))
            self._glob = glob0
            poses = self._closed_form_poses(sample)
            ok = np.all(np.isfinite(poses), axis=1)
            if ok.sum() < 3:
                continue
            sub = [o for o, k in zip(sample, ok, strict=True) if k]
            d_sub, s_sub = self._window(sub)
            res = fit(
                d_sub,
                glob0,
                poses[ok],
                np.ones_like(s_sub),
                self._settings,
                max_iter=self.config.max_iter,
            )
            # Compare hypotheses by cost per observation so dropping some is not rewarded.
            score = res.cost / len(sub)
            if best is None or score < best[0]:
                best = (score, res.glob)
        self._glob = None
        if best is None:
            log.info("self-calibration bootstrap found no camera yet")
            return False
        self._glob = best[1]
        for o in self._active_items():
            o.pose = None  # re-placed against the bootstrap camera
        log.info("self-calibration bootstrapped: f %.1f px, h %.2f m", best[1][0], best[1][1])
        return True

    def _fit_window(self, glob0: FloatArray | None) -> tuple[FitResult | None, list[_Obs]]:
        assert glob0 is not None
        cfg = self.config
        result: FitResult | None = None
        items: list[_Obs] = []
        glob = glob0
        for _round in range(3):
            items = self._active_items()
            need = [o for o in items if o.pose is None or not np.all(np.isfinite(o.pose))]
            if need:
                self._glob = glob
                for o, p in zip(need, self._closed_form_poses(need), strict=True):
                    o.pose = p
                    if not np.all(np.isfinite(p)):
                        o.active = False
                items = [o for o in items if o.active]
            if len(items) < 2:
                return None, items
            data, scales = self._window(items)
            poses = np.stack([o.pose for o in items])
            result = fit(
                data, glob, poses, scales, self._settings, self._prior, max_iter=cfg.max_iter
            )
            glob = result.glob
            for o, p in zip(items, result.poses, strict=True):
                o.pose = p
            for tid, s in zip(dict.fromkeys(o.track_id for o in items), result.scales, strict=True):
                self._tracks[tid].scale = float(s)
            # Re-classify every visible keypoint against the new camera.
            full = WindowData(
                uv=data.uv,
                weight=np.stack([o.weight for o in items]),
                tmpl=data.tmpl,
                track=data.track,
                slot=data.slot,
                n_tracks=data.n_tracks,
                cx=data.cx,
                cy=data.cy,
                r_ref=data.r_ref,
            )
            err, depth = reprojection(result.glob, result.poses, result.scales, full)
            norm = np.linalg.norm(err, axis=-1)
            changed = False
            for k, o in enumerate(items):
                thr = cfg.outlier_sigmas * max(o.sigma, cfg.sigma_px)
                inl = (o.weight > 0) & (norm[k] < thr) & (depth[k] > 0)
                if not np.array_equal(inl, o.inlier & (o.weight > 0)):
                    changed = True
                o.inlier = inl | (o.weight == 0)
                if int(np.count_nonzero(inl)) < 4:
                    o.active = False
                    changed = True
            if not changed:
                break
        return result, items

    @staticmethod
    def _rmse_of(residuals: FloatArray) -> float:
        vals = residuals[np.isfinite(residuals)]
        return float(np.sqrt(np.mean(vals**2))) if vals.size else math.nan

    @classmethod
    def _rmse(cls, result: FitResult) -> float:
        """Inlier reprojection RMSE of a fit, px."""
        return cls._rmse_of(result.residual_px)

    def _marginalise_overflow(self) -> None:
        """Fold the oldest tracks beyond ``max_tracks`` into the prior on the camera."""
        assert self._glob is not None
        live = [tid for tid, tr in self._tracks.items() if any(o.active for o in tr.obs)]
        excess = len(live) - self.config.max_tracks
        if excess <= 0:
            return
        drop = live[:excess]
        items = [
            o
            for tid in drop
            for o in self._tracks[tid].obs
            if o.active and o.pose is not None and np.all(np.isfinite(o.pose))
        ]
        if items:
            data, scales = self._window(items)
            poses = np.stack([o.pose for o in items])
            info = marginal_information(data, self._glob, poses, scales, self._settings)
            self._prior = info if self._prior is None else self._prior.combine(info)
            self._n_marg_obs += len(items)
        self._n_marg_tracks += len(drop)
        # Tracks older than the dropped ones whose observations were all rejected carry
        # no information; forget them too so the track table stays bounded.
        last = list(self._tracks).index(drop[-1])
        for tid in list(self._tracks)[: last + 1]:
            del self._tracks[tid]

    def _make_estimate(self, result: FitResult, items: list[_Obs], rmse: float) -> SelfCalEstimate:
        cfg = self.config
        f, h, tilt, roll, k1 = globals_to_camera_terms(result.glob, self.r_ref)
        cov = result.global_cov.copy()
        if cov.shape[0] > 4:  # kappa → k1
            scale = np.ones(cov.shape[0])
            scale[4] = 1.0 / self.r_ref**2
            cov = cov * np.outer(scale, scale)
        camera = Camera.from_pose(
            f, h, tilt, roll, 0.0, cx=self.cx, cy=self.cy, k1=k1, image_size=self.image_size
        )
        sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        goal_a = math.radians(cfg.goal_angle_deg)
        support = float(
            max(sd[0] / f / cfg.goal_rel, sd[1] / h / cfg.goal_rel, sd[2] / goal_a, sd[3] / goal_a)
        )
        n_veh = len({o.track_id for o in items if o.active}) + self._n_marg_tracks
        ang = math.radians(cfg.converged_angle_std_deg)
        converged = bool(
            np.all(np.isfinite(sd))
            and n_veh >= cfg.converged_min_vehicles
            and sd[0] / f <= cfg.converged_rel_std
            and sd[1] / h <= cfg.converged_rel_std
            and sd[2] <= ang
            and sd[3] <= ang
        )
        return SelfCalEstimate(
            camera=camera,
            f=f,
            height=h,
            tilt=tilt,
            roll=roll,
            k1=k1,
            covariance=cov,
            n_vehicles=n_veh,
            n_observations=sum(o.active for o in items) + self._n_marg_obs,
            rmse_px=rmse,
            converged=converged,
            support=support if np.isfinite(support) else math.inf,
        )

    def _stable(self) -> bool:
        """The last ``publish_stable`` candidate estimates (since the last restart) agree,
        and the newest rests on more evidence (observations) than the oldest."""
        k = self.config.publish_stable
        if k <= 1:
            return True
        if len(self._candidates) < k or self._candidates[-1][0] <= self._candidates[0][0]:
            return False
        for col in (1, 2):
            v = [c[col] for c in self._candidates]
            if min(v) <= 0 or max(v) / min(v) - 1.0 > self.config.publish_stable_rel:
                return False
        return True

    def _maybe_publish(self, est: SelfCalEstimate) -> None:
        cfg = self.config
        if est.n_vehicles < cfg.publish_min_vehicles or not np.isfinite(est.support):
            return
        pub = self._published
        if (
            pub is not None
            and not self._rebase
            and est.support > (1.0 - cfg.publish_improvement) * pub.support
        ):
            return
        if pub is None or self._rebase:
            self._candidates.append((est.n_observations, est.f, est.height))
            del self._candidates[:-max(cfg.publish_stable, 1)]
            if not self._stable():
                return
        self._rebase = False  # a moved camera's first estimate replaces the old camera
        self._version += 1
        published = SelfCalEstimate(**{**est.__dict__, "version": self._version})
        self._published = published
        self._estimate = published
        log.info(
            "camera version %d: f %.1f px, h %.3f m, tilt %.2f°, roll %.2f° (%d vehicles)",
            self._version,
            est.f,
            est.height,
            math.degrees(est.tilt),
            math.degrees(est.roll),
            est.n_vehicles,
        )
