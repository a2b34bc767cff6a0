"""The joint robust fit: one camera shared by many vehicles, each with its own ground pose.

Unknowns (DESIGN.md scene frame):
  * global: focal length ``f`` (px), camera height ``h`` (m), ``tilt`` and ``roll`` (rad),
    optionally the Tsai radial term, carried as ``kappa = k1 · r_ref²`` so that every
    unknown has a comparable scale (``r_ref`` is half the image diagonal, px);
  * per observation: the vehicle's ground pose ``(x, y, yaw)`` (m, m, rad);
  * per track: a size factor ``s`` with prior ``N(1, size_prior_std²)``. The images are
    unchanged when the height, every position and every size factor are scaled together,
    so the metric scale of the whole solution — the camera height — comes from this
    prior alone, and its error shrinks like ``size_prior_std / sqrt(n_vehicles)``.

Residuals: keypoint reprojection errors divided by the keypoint noise (weighted by score
and by the reliability of the keypoint's plane) under a robust loss (soft-L1 by default);
the size priors; for tracked vehicles, smooth-motion terms (bounded acceleration and yaw
rate between consecutive observations of a track, see ``_Problem._build_motion``); and a
Gaussian prior on the globals that carries the information of vehicles that have left the
sliding window (marginalised, :func:`marginal_information`).

Solver: Levenberg-Marquardt with iteratively re-weighted robust loss on the bundle-
adjustment structure. The Jacobian is block sparse — a keypoint row touches the 4-5
globals, its observation's pose and its track's size — so the normal equations are an
"arrow": one small dense block per track plus the global block. Eliminating the track
blocks (Schur complement) leaves a 4×4 or 5×5 system, so an iteration costs O(vehicles).
Derivatives are central finite differences, but vectorised by block: perturbing pose
component k of *every* observation at once is exact because observations do not share
poses, so a whole Jacobian costs 2·(n_global + 4) residual evaluations. (scipy's
``least_squares`` with ``jac_sparsity`` was tried first: its LSMR trust-region steps took
seconds and hundreds of evaluations for 100 vehicles; the structured solve takes tens of
milliseconds.)
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calibration.camera import rotation_from_pose
from calibration.selfcal.model import (
    MIN_DEPTH_M,
    place_template,
    project_scene,
    undistort_observed,
)

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

N_KP = 12
#: Lower/upper bounds of the globals (f px, h m, tilt rad, roll rad, kappa).
_G_LO = np.array([1.0, 0.1, np.radians(-10.0), np.radians(-45.0), -0.5])
_G_HI = np.array([1e6, 1e3, np.radians(89.0), np.radians(45.0), 0.5])
_S_LO, _S_HI = 0.3, 3.0


@dataclass(frozen=True)
class WindowData:
    """Everything the fit needs about the observations in the window.

    Attributes:
        uv: (M, 12, 2) observed (distorted) pixels.
        weight: (M, 12) residual weights, 0 for invisible or rejected keypoints.
        tmpl: (M, 12, 3) class templates, m, vehicle frame.
        track: (M,) track index of each observation, 0..n_tracks-1.
        slot: (M,) position of the observation within its track, 0..K-1 (unique per
            track).
        n_tracks: number of tracks (size factors).
        cx, cy: principal point, px.
        r_ref: px, k1 scaling radius.
        t: (M,) observation times, s (for the motion terms); None disables them.
    """

    uv: FloatArray
    weight: FloatArray
    tmpl: FloatArray
    track: IntArray
    slot: IntArray
    n_tracks: int
    cx: float
    cy: float
    r_ref: float
    t: FloatArray | None = None

    @property
    def n_obs(self) -> int:
        return int(self.uv.shape[0])

    @property
    def slots(self) -> int:
        return int(self.slot.max()) + 1 if self.n_obs else 1


@dataclass(frozen=True)
class GaussianPrior:
    """``N(mean, info⁻¹)`` on the global unknowns (solver coordinates)."""

    mean: FloatArray
    info: FloatArray

    def combine(self, other: GaussianPrior) -> GaussianPrior:
        """Product of the two Gaussians (information adds)."""
        info = self.info + other.info
        rhs = self.info @ self.mean + other.info @ other.mean
        mean = np.linalg.lstsq(info, rhs, rcond=1e-12)[0]
        return GaussianPrior(mean, 0.5 * (info + info.T))


@dataclass(frozen=True)
class FitSettings:
    """Weights and loss of the joint fit.

    Attributes:
        sigma_px: keypoint noise, px (the residual unit).
        size_prior_std: relative std of vehicle size within a class.
        loss: robust loss of the keypoint rows: soft_l1, cauchy, huber or linear.
        f_scale: loss scale in units of ``sigma_px``.
        estimate_k1: also fit the radial distortion.
        accel_std: m/s², std of a tracked vehicle's acceleration (motion term: the second
            divided difference of its ground positions); 0 disables.
        yaw_rate_std: rad/s, std of its yaw rate (first difference of yaws); 0 disables.
        max_link_dt: s, observations of a track further apart are not linked.
        motion_loss: robust loss of the motion rows (an acceleration triplet's x and y
            together, a yaw-rate row alone): a tracker's identity switch joins two
            vehicles into one track, and a quadratic term then bends the camera to
            explain the jump. ``linear`` keeps them quadratic.
        motion_f_scale: its scale, in units of the stds above.
    """

    sigma_px: float = 1.5
    size_prior_std: float = 0.04
    loss: str = "soft_l1"
    f_scale: float = 2.0
    estimate_k1: bool = False
    accel_std: float = 1.5
    yaw_rate_std: float = 0.15
    max_link_dt: float = 3.0
    motion_loss: str = "cauchy"
    motion_f_scale: float = 3.0

    @property
    def n_global(self) -> int:
        return 5 if self.estimate_k1 else 4


@dataclass(frozen=True)
class FitResult:
    """Solution of :func:`fit`.

    Attributes:
        glob: (4,) or (5,) f, h, tilt, roll[, kappa].
        poses: (M, 3); scales: (n_tracks,).
        cost: final robust cost ½ Σ ρ(r²) in residual units.
        iterations: LM iterations used.
        converged: the step or the cost change fell below tolerance.
        global_cov: (n_global, n_global) covariance of the globals, solver coordinates.
        residual_px: (M, 12) reprojection error norms, px (NaN where weight is 0).
    """

    glob: FloatArray
    poses: FloatArray
    scales: FloatArray
    cost: float
    iterations: int
    converged: bool
    global_cov: FloatArray
    residual_px: FloatArray


def globals_to_camera_terms(glob: FloatArray, r_ref: float) -> tuple[float, ...]:
    """(f, h, tilt, roll, k1) from solver coordinates."""
    k1 = float(glob[4]) / r_ref**2 if len(glob) > 4 else 0.0
    return float(glob[0]), float(glob[1]), float(glob[2]), float(glob[3]), k1


def reprojection(
    glob: FloatArray, poses: FloatArray, scales: FloatArray, data: WindowData
) -> tuple[FloatArray, FloatArray]:
    """Predicted minus observed undistorted pixels (M, 12, 2), and depths (M, 12)."""
    f, h, tilt, roll, k1 = globals_to_camera_terms(glob, data.r_ref)
    pts = place_template(data.tmpl, poses, scales[data.track])
    pred, depth = project_scene(pts, f, h, tilt, roll, data.cx, data.cy)
    obs = undistort_observed(data.uv, k1, data.cx, data.cy)
    return pred - obs, depth


def _robust(z: FloatArray, loss: str) -> tuple[FloatArray, FloatArray]:
    """ρ(z) and ρ'(z) for squared normalised residuals ``z``."""
    if loss == "soft_l1":
        t = np.sqrt(1.0 + z)
        return 2.0 * (t - 1.0), 1.0 / t
    if loss == "cauchy":
        return np.log1p(z), 1.0 / (1.0 + z)
    if loss == "huber":
        big = z > 1.0
        sq = np.sqrt(np.where(big, z, 1.0))
        return np.where(big, 2.0 * sq - 1.0, z), np.where(big, 1.0 / sq, 1.0)
    if loss == "linear":
        return z, np.ones_like(z)
    raise ValueError(f"loss: unknown {loss!r} (soft_l1, cauchy, huber, linear)")


class _Problem:
    """Residuals, block Jacobians and normal equations of one window."""

    def __init__(
        self, data: WindowData, settings: FitSettings, prior: GaussianPrior | None
    ) -> None:
        self.d = data
        self.s = settings
        self.ng = settings.n_global
        self.prior = prior
        self.sqrt_w = np.sqrt(data.weight)[..., None] / settings.sigma_px  # (M, 12, 1)
        self.K = data.slots
        self.D = 3 * self.K + 1
        self._build_motion()

    # motion of tracked vehicles ---------------------------------------------------------
    def _build_motion(self) -> None:
        """Linear smoothness terms along each track (consecutive observations in time).

        Acceleration rows: ``2 [(p_c − p_b)/(t_c − t_b) − (p_b − p_a)/(t_b − t_a)] /
        (t_c − t_a) / accel_std`` for x and y — zero for a vehicle driving at constant
        velocity, so equal time steps must map to equal ground steps; a wrong focal length
        or tilt stretches the ground plane unevenly with depth and violates that. Yaw rows:
        ``(yaw_b − yaw_a) / (t_b − t_a) / yaw_rate_std``.
        """
        d, st = self.d, self.s
        acc_idx: list[tuple[int, int, int]] = []
        acc_coef: list[tuple[float, float, float]] = []
        yaw_idx: list[tuple[int, int]] = []
        yaw_coef: list[float] = []
        if d.t is not None and d.n_obs > 1 and (st.accel_std > 0 or st.yaw_rate_std > 0):
            order = np.lexsort((d.t, d.track))
            for a, b in itertools.pairwise(order):
                dt = float(d.t[b] - d.t[a])
                if d.track[a] != d.track[b] or not 0 < dt <= st.max_link_dt:
                    continue
                if st.yaw_rate_std > 0:
                    yaw_idx.append((int(a), int(b)))
                    yaw_coef.append(1.0 / (dt * st.yaw_rate_std))
            if st.accel_std > 0:
                for a, b, c in zip(order[:-2], order[1:-1], order[2:], strict=True):
                    if not d.track[a] == d.track[b] == d.track[c]:
                        continue
                    t1, t2 = float(d.t[b] - d.t[a]), float(d.t[c] - d.t[b])
                    if not (0 < t1 <= st.max_link_dt and 0 < t2 <= st.max_link_dt):
                        continue
                    k = 2.0 / ((t1 + t2) * st.accel_std)
                    acc_idx.append((int(a), int(b), int(c)))
                    acc_coef.append((k / t1, -k / t1 - k / t2, k / t2))
        self.acc_idx = np.array(acc_idx, dtype=np.int64).reshape(-1, 3)
        self.acc_coef = np.array(acc_coef, dtype=np.float64).reshape(-1, 3)
        self.yaw_idx = np.array(yaw_idx, dtype=np.int64).reshape(-1, 2)
        self.yaw_coef = np.array(yaw_coef, dtype=np.float64)

    def motion_residuals(self, poses: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Acceleration rows (A, 2) and yaw-rate rows (B,)."""
        acc = np.einsum("ak,akc->ac", self.acc_coef, poses[self.acc_idx][..., :2])
        dyaw = poses[self.yaw_idx[:, 1], 2] - poses[self.yaw_idx[:, 0], 2]
        dyaw = (dyaw + np.pi) % (2 * np.pi) - np.pi
        return acc, dyaw * self.yaw_coef

    def motion_robust(self, poses: FloatArray) -> tuple[float, FloatArray, FloatArray]:
        """Robust cost of the motion rows and their IRLS weights (A,) and (B,)."""
        acc, yaw = self.motion_residuals(poses)
        c2 = self.s.motion_f_scale**2
        rho_a, w_a = _robust(np.sum(acc**2, axis=1) / c2, self.s.motion_loss)
        rho_y, w_y = _robust(yaw**2 / c2, self.s.motion_loss)
        return 0.5 * c2 * float(rho_a.sum() + rho_y.sum()), w_a, w_y

    def add_motion_blocks(self, poses: FloatArray, V: FloatArray, bl: FloatArray) -> None:
        """Accumulate the (linear) motion rows, with their IRLS weights, into the track
        blocks, in place."""
        acc, yaw = self.motion_residuals(poses)
        _, w_a, w_y = self.motion_robust(poses)
        track, slot = self.d.track, self.d.slot
        if len(self.acc_idx):
            tr = track[self.acc_idx[:, 0]]
            for comp in (0, 1):
                cols = 3 * slot[self.acc_idx] + comp  # (A, 3)
                for i in range(3):
                    for j in range(3):
                        np.add.at(
                            V,
                            (tr, cols[:, i], cols[:, j]),
                            w_a * self.acc_coef[:, i] * self.acc_coef[:, j],
                        )
                    np.add.at(bl, (tr, cols[:, i]), w_a * self.acc_coef[:, i] * acc[:, comp])
        if len(self.yaw_idx):
            tr = track[self.yaw_idx[:, 0]]
            cols = 3 * slot[self.yaw_idx] + 2  # (B, 2)
            coef = np.column_stack([-self.yaw_coef, self.yaw_coef])
            for i in range(2):
                for j in range(2):
                    np.add.at(V, (tr, cols[:, i], cols[:, j]), w_y * coef[:, i] * coef[:, j])
                np.add.at(bl, (tr, cols[:, i]), w_y * coef[:, i] * yaw)

    # residuals ----------------------------------------------------------------------------
    def pixel_residuals(
        self, glob: FloatArray, poses: FloatArray, scales: FloatArray
    ) -> FloatArray:
        """(M, 24) normalised keypoint residuals."""
        err, depth = reprojection(glob, poses, scales, self.d)
        # Points behind the camera get a large finite residual so the solver backs away.
        err = np.where((depth > 0)[..., None], err, 1e3)
        return (err * self.sqrt_w).reshape(len(poses), 2 * N_KP)

    def cost(self, glob: FloatArray, poses: FloatArray, scales: FloatArray) -> float:
        r = self.pixel_residuals(glob, poses, scales)
        c2 = self.s.f_scale**2
        rho, _ = _robust(r * r / c2, self.s.loss)
        total = 0.5 * c2 * float(rho.sum())
        total += 0.5 * float(np.sum(((scales - 1.0) / self.s.size_prior_std) ** 2))
        total += self.motion_robust(poses)[0]
        if self.prior is not None:
            dg = glob - self.prior.mean
            total += 0.5 * float(dg @ self.prior.info @ dg)
        return total

    def jacobians(
        self, glob: FloatArray, poses: FloatArray, scales: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """r (M, 24), Jg (M, 24, ng), Jp (M, 24, 3), Js (M, 24), analytic.

        Chain rule through ``u = cx + f X/Z``, ``P_c = R (P_w − (0, 0, h))`` and the
        vehicle placement ``P_w = Rot(yaw) s m + t``; rows are ordered (keypoint, u/v).
        """
        d = self.d
        f, h, tilt, roll, k1 = globals_to_camera_terms(glob, d.r_ref)
        M = len(poses)
        s = scales[d.track]
        m = d.tmpl
        c, sn = np.cos(poses[:, 2])[:, None], np.sin(poses[:, 2])[:, None]
        rx = c * m[..., 0] - sn * m[..., 1]  # rotated footprint (unscaled), (M, 12)
        ry = sn * m[..., 0] + c * m[..., 1]
        pw = np.empty(m.shape)
        pw[..., 0] = s[:, None] * rx + poses[:, 0:1]
        pw[..., 1] = s[:, None] * ry + poses[:, 1:2]
        pw[..., 2] = s[:, None] * m[..., 2] - h
        R = rotation_from_pose(tilt, roll, 0.0)
        ct, st = np.cos(tilt), np.sin(tilt)
        cr, sr = np.cos(roll), np.sin(roll)
        Mt = np.array([[1.0, 0.0, 0.0], [0.0, -st, -ct], [0.0, ct, -st]])
        dMt = np.array([[0.0, 0.0, 0.0], [0.0, -ct, st], [0.0, -st, -ct]])
        Rz = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
        dRz = np.array([[-sr, -cr, 0.0], [cr, -sr, 0.0], [0.0, 0.0, 0.0]])
        pc = pw @ R.T
        Z = pc[..., 2]
        front = Z > MIN_DEPTH_M
        Zs = np.where(front, Z, MIN_DEPTH_M)
        X, Y = pc[..., 0], pc[..., 1]
        obs = undistort_observed(d.uv, k1, d.cx, d.cy)
        r = np.empty((M, N_KP, 2))
        r[..., 0] = d.cx + f * X / Zs - obs[..., 0]
        r[..., 1] = d.cy + f * Y / Zs - obs[..., 1]
        r = np.where((Z > 0)[..., None], r, 1e3)
        # d(u, v)/d P_c: (M, 12, 2, 3)
        iz = np.where(front, 1.0 / Zs, 0.0)
        A = np.zeros((M, N_KP, 2, 3))
        A[..., 0, 0] = f * iz
        A[..., 0, 2] = -f * X * iz * iz
        A[..., 1, 1] = f * iz
        A[..., 1, 2] = -f * Y * iz * iz
        AR = A @ R  # d(u, v)/d P_w
        jg = np.empty((M, N_KP, 2, self.ng))
        jg[..., 0, 0] = X * iz
        jg[..., 1, 0] = Y * iz
        jg[..., 1] = -AR[..., 2]
        jg[..., 2] = np.einsum("mkij,mkj->mki", A, pw @ (Rz @ dMt).T)
        jg[..., 3] = np.einsum("mkij,mkj->mki", A, pw @ (dRz @ Mt).T)
        if self.ng > 4:
            dd = d.uv - np.array([d.cx, d.cy])
            r2 = np.sum(dd * dd, axis=-1, keepdims=True)
            jg[..., 4] = -dd * r2 / d.r_ref**2
        jp = np.empty((M, N_KP, 2, 3))
        jp[..., 0] = AR[..., 0]
        jp[..., 1] = AR[..., 1]
        sc = s[:, None]
        jp[..., 2] = AR[..., 0] * (-sc * ry)[..., None] + AR[..., 1] * (sc * rx)[..., None]
        js = (
            AR[..., 0] * rx[..., None]
            + AR[..., 1] * ry[..., None]
            + AR[..., 2] * m[..., 2][..., None]
        )
        w = self.sqrt_w  # (M, 12, 1)
        r = (r * w).reshape(M, 2 * N_KP)
        jg = (jg * w[..., None]).reshape(M, 2 * N_KP, self.ng)
        jp = (jp * w[..., None]).reshape(M, 2 * N_KP, 3)
        js = (js * w).reshape(M, 2 * N_KP)
        return r, jg, jp, js

    # normal equations -----------------------------------------------------------------------
    def normal_blocks(
        self, glob: FloatArray, poses: FloatArray, scales: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """Gauss-Newton blocks with IRLS weights.

        Returns U (ng, ng), bg (ng,), V (T, D, D), W (T, ng, D), bl (T, D) for the
        per-track unknowns ``[pose slot 0 (3), ..., pose slot K-1 (3), scale]``, and the
        IRLS weights (M, 24).
        """
        r, jg, jp, js = self.jacobians(glob, poses, scales)
        c2 = self.s.f_scale**2
        _, wts = _robust(r * r / c2, self.s.loss)
        T, D, ng = self.d.n_tracks, self.D, self.ng
        track, slot = self.d.track, self.d.slot
        rw = r * wts
        jgw = jg * wts[..., None]
        jpw = jp * wts[..., None]
        jsw = js * wts
        U = jgw.reshape(-1, ng).T @ jg.reshape(-1, ng)
        bg = jg.reshape(-1, ng).T @ rw.reshape(-1)
        # Local Jacobian per observation in its track's block layout: pose columns at
        # 3*slot..3*slot+2, the scale in the last column.
        V = np.zeros((T, D, D))
        W = np.zeros((T, ng, D))
        bl = np.zeros((T, D))
        jpw_t = np.transpose(jpw, (0, 2, 1))
        pp = jpw_t @ jp  # (M, 3, 3)
        ps = (jpw_t @ js[..., None])[..., 0]  # (M, 3)
        ss = np.sum(jsw * js, axis=1)
        jgw_t = np.transpose(jgw, (0, 2, 1))
        gp = jgw_t @ jp  # (M, ng, 3)
        gs = (jgw_t @ js[..., None])[..., 0]  # (M, ng)
        bp = (jp.transpose(0, 2, 1) @ rw[..., None])[..., 0]
        bs = np.sum(js * rw, axis=1)
        cols = 3 * slot[:, None] + np.arange(3)[None, :]  # (M, 3)
        # (track, slot) is unique per observation, so pose entries are plain assignments;
        # only the scale entries sum over a track's observations.
        V[track[:, None, None], cols[:, :, None], cols[:, None, :]] = pp
        V[track[:, None], cols, D - 1] = ps
        V[track[:, None], D - 1, cols] = ps
        V[:, D - 1, D - 1] = np.bincount(track, ss, T)
        W[track[:, None, None], np.arange(ng)[None, :, None], cols[:, None, :]] = gp
        for g in range(ng):
            W[:, g, D - 1] = np.bincount(track, gs[:, g], T)
        bl[track[:, None], cols] = bp
        bl[:, D - 1] = np.bincount(track, bs, T)
        inv_s2 = 1.0 / self.s.size_prior_std**2
        V[:, D - 1, D - 1] += inv_s2
        bl[:, D - 1] += (scales - 1.0) * inv_s2
        self.add_motion_blocks(poses, V, bl)
        if self.prior is not None:
            U = U + self.prior.info
            bg = bg + self.prior.info @ (glob - self.prior.mean)
        # Unused pose slots (tracks with fewer observations) get an identity so the blocks
        # stay invertible; their right-hand side is 0 so they never move.
        used = np.zeros((T, D), dtype=bool)
        used[track[:, None], cols] = True
        used[:, D - 1] = True
        idx = np.arange(D)
        V[:, idx, idx] += np.where(used, 0.0, 1.0)
        return U, bg, V, W, bl, wts

    def to_block(self, poses: FloatArray, scales: FloatArray) -> FloatArray:
        """(T, D) per-track local vectors."""
        out = np.zeros((self.d.n_tracks, self.D))
        cols = 3 * self.d.slot[:, None] + np.arange(3)[None, :]
        out[self.d.track[:, None], cols] = poses
        out[:, -1] = scales
        return out

    def from_block(self, blocks: FloatArray) -> tuple[FloatArray, FloatArray]:
        cols = 3 * self.d.slot[:, None] + np.arange(3)[None, :]
        return blocks[self.d.track[:, None], cols], blocks[:, -1].copy()


def _schur(
    U: FloatArray, bg: FloatArray, V: FloatArray, W: FloatArray, bl: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Reduced system ``S δg = −rhs`` and the per-track solves needed to back-substitute."""
    rhs_l = np.concatenate([np.transpose(W, (0, 2, 1)), bl[..., None]], axis=2)
    sol = np.linalg.solve(V, rhs_l)  # one factorisation per block for both right-hand sides
    Vinv_Wt = sol[..., :-1]  # (T, D, ng)
    Vinv_bl = sol[..., -1]  # (T, D)
    S = U - np.einsum("tgd,tdh->gh", W, Vinv_Wt)
    rhs = bg - np.einsum("tgd,td->g", W, Vinv_bl)
    return S, rhs, Vinv_Wt, Vinv_bl


def fit(
    data: WindowData,
    glob0: FloatArray,
    poses0: FloatArray,
    scales0: FloatArray,
    settings: FitSettings,
    prior: GaussianPrior | None = None,
    *,
    max_iter: int = 50,
    fix_globals: bool = False,
    tol: float = 1e-8,
) -> FitResult:
    """Robust joint Levenberg-Marquardt fit from the given start.

    ``fix_globals`` keeps the camera fixed and fits only poses and sizes.
    """
    prob = _Problem(data, settings, prior)
    ng = prob.ng
    glob = np.asarray(glob0, dtype=np.float64).copy()
    poses = np.asarray(poses0, dtype=np.float64).copy()
    scales = np.clip(np.asarray(scales0, dtype=np.float64).copy(), _S_LO, _S_HI)
    cost = prob.cost(glob, poses, scales)
    lam = 1e-3
    converged = False
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - reported below
        U, bg, V, W, bl, _ = prob.normal_blocks(glob, poses, scales)
        improved = False
        for _ in range(12):
            Vd = V * (1.0 + lam * np.eye(prob.D))[None]
            Ud = U * (1.0 + lam * np.eye(ng)) if not fix_globals else U
            if fix_globals:
                dg = np.zeros(ng)
                dl = -np.linalg.solve(Vd, bl[..., None])[..., 0]
            else:
                S, rhs, Vinv_Wt, Vinv_bl = _schur(Ud, bg, Vd, W, bl)
                try:
                    dg = -np.linalg.solve(S, rhs)
                except np.linalg.LinAlgError:
                    dg = -np.linalg.lstsq(S, rhs, rcond=1e-12)[0]
                dl = -Vinv_bl - np.einsum("tdg,g->td", Vinv_Wt, dg)
            g_new = np.clip(glob + dg, _G_LO[:ng], _G_HI[:ng])
            blocks = prob.to_block(poses, scales) + dl
            p_new, s_new = prob.from_block(blocks)
            s_new = np.clip(s_new, _S_LO, _S_HI)
            c_new = prob.cost(g_new, p_new, s_new)
            if np.isfinite(c_new) and c_new <= cost:
                rel = (cost - c_new) / max(cost, 1e-12)
                step = np.max(np.abs(dg) / np.maximum(1e-3, np.abs(glob))) if ng else 0.0
                glob, poses, scales, cost = g_new, p_new, s_new, c_new
                lam = max(lam / 3.0, 1e-9)
                improved = True
                if rel < tol or (step < tol and np.max(np.abs(dl)) < 1e-7):
                    converged = True
                break
            lam *= 4.0
        if not improved:
            converged = True  # no descent direction left at this precision
            break
        if converged:
            break
    U, bg, V, W, bl, _ = prob.normal_blocks(glob, poses, scales)
    if fix_globals:
        cov = np.zeros((ng, ng))
    else:
        S, _, _, _ = _schur(U, bg, V, W, bl)
        try:
            cov = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            cov = np.full((ng, ng), np.nan)
    err, _ = reprojection(glob, poses, scales, data)
    resid_px = np.where(data.weight > 0, np.linalg.norm(err, axis=-1), np.nan)
    return FitResult(glob, poses, scales, cost, it, converged, 0.5 * (cov + cov.T), resid_px)


def marginal_information(
    data: WindowData,
    glob: FloatArray,
    poses: FloatArray,
    scales: FloatArray,
    settings: FitSettings,
) -> GaussianPrior:
    """What the observations in ``data`` say about the globals once their own unknowns
    (poses, sizes) are eliminated: a Gaussian ``N(mean, info⁻¹)``.

    Linearises at the given estimate with the robust loss' IRLS weights and takes the
    Schur complement of the local blocks: ``Λ = U − Σ W V⁻¹ Wᵀ`` with gradient
    ``b = bg − Σ W V⁻¹ bl``; the mean is ``glob − Λ⁺ b``. Folding this into the window's
    prior lets vehicles leave the window without their information being lost.
    """
    prob = _Problem(data, settings, None)
    U, bg, V, W, bl, _ = prob.normal_blocks(glob, poses, scales)
    S, rhs, _, _ = _schur(U, bg, V, W, bl)
    mean = glob - np.linalg.lstsq(S, rhs, rcond=1e-12)[0]
    return GaussianPrior(mean, 0.5 * (S + S.T))
