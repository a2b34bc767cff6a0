"""Frame preprocessing: contrast enhancement at night and stabilisation against pole sway.

Two independent tools and a small composite (seed 004):

* :class:`ContrastEnhancer` — CLAHE on the L channel of CIELAB when the scene is dark
  (mean luminance below a threshold; ``mode="auto"``), always (``"on"``) or never
  (``"off"``). Working on L only equalises brightness without shifting colours.
* :class:`Stabilizer` — registers each frame to a reference frame with features and
  RANSAC, rotation + translation only, and returns the 2×3 transform that maps pixel
  coordinates of the current frame into the reference frame. Applying it to the few
  detection coordinates is far cheaper than warping whole frames, and the camera
  calibration stays valid in the reference frame.
* :class:`Preprocessor` — both, one :class:`PreprocessedFrame` per frame.

Frames are ``(H, W, 3)`` BGR or ``(H, W)`` grey ``uint8`` arrays and are never modified.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from rsu.errors import ConfigError, InputError

log = logging.getLogger(__name__)

# Lucas-Kanade window and pyramid depth: sway moves the image by a few pixels per frame,
# well inside what a 15 px window over 3 pyramid levels (about ±30 px) follows.
_LK_WIN = (15, 15)
_LK_LEVELS = 2

ClaheMode = Literal["auto", "on", "off"]
FeatureMethod = Literal["gftt", "orb"]


def _check_frame(frame: np.ndarray, name: str = "frame") -> None:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        raise InputError(
            f"{name} must be a uint8 numpy array, got "
            f"{type(frame).__name__} {getattr(frame, 'dtype', '')}"
        )
    if not (frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] in (1, 3))):
        raise InputError(f"{name} must have shape (H, W) or (H, W, 3), got {frame.shape}")
    if frame.shape[0] < 8 or frame.shape[1] < 8:
        raise InputError(f"{name} is too small: {frame.shape}")


def _gray(frame: np.ndarray) -> np.ndarray:
    if frame.ndim == 2:
        return frame
    if frame.shape[2] == 1:
        return frame[:, :, 0]
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def mean_luminance(frame: np.ndarray) -> float:
    """Mean luminance of ``frame`` on the 0–255 scale.

    Measured on a grey version sub-sampled 4× in each direction: the mean of a smooth
    statistic needs no full-resolution pass and this keeps the night check nearly free.
    """
    _check_frame(frame)
    return float(_gray(frame)[::4, ::4].mean())


# ---------------------------------------------------------------------------------------
# contrast
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Enhanced:
    """Result of :meth:`ContrastEnhancer.apply`.

    Attributes:
        image: the frame to hand on (the input array itself when nothing was applied).
        applied: whether CLAHE ran.
        mean_luminance: the input's mean luminance, 0–255.
    """

    image: np.ndarray
    applied: bool
    mean_luminance: float


class ContrastEnhancer:
    """CLAHE on the CIELAB L channel, automatically when the scene is dark.

    Args:
        mode: ``"auto"`` (apply when mean luminance < ``dark_threshold``), ``"on"``, ``"off"``.
        dark_threshold: mean luminance (0–255) below which a scene counts as dark.
        clip_limit: CLAHE contrast limit; bounds the noise amplified in black regions.
        tile_grid: CLAHE tiles per side.
    """

    def __init__(
        self,
        mode: ClaheMode = "auto",
        *,
        dark_threshold: float = 70.0,
        clip_limit: float = 2.0,
        tile_grid: int = 8,
    ) -> None:
        if mode not in ("auto", "on", "off"):
            raise ConfigError(f"clahe mode must be 'auto', 'on' or 'off', got {mode!r}")
        if not 0.0 <= dark_threshold <= 255.0:
            raise ConfigError(f"dark_threshold must be in [0, 255], got {dark_threshold}")
        if clip_limit <= 0:
            raise ConfigError(f"clip_limit must be > 0, got {clip_limit}")
        if not 1 <= tile_grid <= 64:
            raise ConfigError(f"tile_grid must be in [1, 64], got {tile_grid}")
        self.mode = mode
        self.dark_threshold = float(dark_threshold)
        self._clahe = cv2.createCLAHE(
            clipLimit=float(clip_limit), tileGridSize=(tile_grid, tile_grid)
        )

    def is_dark(self, frame: np.ndarray) -> bool:
        """Whether ``frame``'s mean luminance is below the dark threshold."""
        return mean_luminance(frame) < self.dark_threshold

    def apply(self, frame: np.ndarray) -> Enhanced:
        """Enhance ``frame`` if the mode (and for ``auto`` its darkness) says so."""
        lum = mean_luminance(frame)
        if self.mode == "off" or (self.mode == "auto" and lum >= self.dark_threshold):
            return Enhanced(frame, False, lum)
        return Enhanced(self.clahe(frame), True, lum)

    def clahe(self, frame: np.ndarray) -> np.ndarray:
        """CLAHE unconditionally: on L of LAB for colour frames, directly on grey ones."""
        _check_frame(frame)
        if frame.ndim == 2 or frame.shape[2] == 1:
            return self._clahe.apply(_gray(frame))
        lab = cv2.cvtColor(frame, cv2.COLOR_BGR2LAB)
        lab[:, :, 0] = self._clahe.apply(lab[:, :, 0])
        return cv2.cvtColor(lab, cv2.COLOR_LAB2BGR)


# ---------------------------------------------------------------------------------------
# stabilisation
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Stabilization:
    """Registration of one frame to the reference frame.

    Attributes:
        transform: (2, 3) rigid transform mapping pixel coordinates of the current frame
            to the reference frame: ``p_ref = transform[:, :2] @ p + transform[:, 2]``.
        rotation_deg: rotation angle of ``transform``, degrees (image axes, y down, so
            positive turns +x towards +y, i.e. clockwise on screen).
        shift_px: (2,) translation part of ``transform``, px.
        n_inliers: feature correspondences consistent with the transform.
        ok: False when registration failed; ``transform`` is then the last good one.
    """

    transform: NDArray[np.float64]
    rotation_deg: float
    shift_px: NDArray[np.float64]
    n_inliers: int
    ok: bool


def rigid_transform(
    rotation_deg: float, shift_px: ArrayLike, center: ArrayLike = (0.0, 0.0)
) -> NDArray[np.float64]:
    """(2, 3) transform rotating by ``rotation_deg`` about ``center`` (px), then shifting."""
    a = math.radians(rotation_deg)
    c, s = math.cos(a), math.sin(a)
    r = np.array([[c, -s], [s, c]])
    ctr = np.asarray(center, np.float64)
    t = ctr - r @ ctr + np.asarray(shift_px, np.float64)
    return np.hstack([r, t[:, None]])


def apply_transform(points: ArrayLike, transform: ArrayLike) -> NDArray[np.float64]:
    """Map ``points`` (N, 2) px by a (2, 3) affine ``transform`` → (N, 2) px."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    a = np.asarray(transform, np.float64)
    if a.shape != (2, 3):
        raise InputError(f"transform must have shape (2, 3), got {a.shape}")
    return p @ a[:, :2].T + a[:, 2]


def invert_transform(transform: ArrayLike) -> NDArray[np.float64]:
    """Inverse of a (2, 3) affine transform."""
    a = np.asarray(transform, np.float64)
    return cv2.invertAffineTransform(a).astype(np.float64)


def fit_rigid(src: NDArray[np.float64], dst: NDArray[np.float64]) -> NDArray[np.float64]:
    """Least-squares rotation + translation (no scale) mapping ``src`` (N, 2) → ``dst``.

    Closed-form 2-D Procrustes: the angle is atan2 of the summed cross and dot products
    of the centred point sets.
    """
    ms, md = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - ms, dst - md
    dot = float(np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
    cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    ang = math.atan2(cross, dot)
    c, s = math.cos(ang), math.sin(ang)
    r = np.array([[c, -s], [s, c]])
    return np.hstack([r, (md - r @ ms)[:, None]])


class Stabilizer:
    """Register frames to a reference frame against pole sway (rotation + translation).

    ``gftt`` (default) finds Shi–Tomasi corners in the reference once, refines them to
    sub-pixel and follows them into each frame with pyramidal Lucas–Kanade (with a
    forward–backward check); ``orb`` matches ORB descriptors, which copes with larger
    jumps but localises features only to about a pixel. Either way
    ``cv2.estimateAffinePartial2D`` with RANSAC rejects correspondences on moving vehicles,
    and a closed-form rigid fit on the inliers drops the scale it would allow.

    Args:
        reference: the reference frame; by default the first frame registered.
        method: ``"gftt"`` or ``"orb"``.
        max_features: corners / keypoints taken from the reference.
        ransac_threshold_px: RANSAC inlier distance, px (at the working resolution).
        min_inliers: fewer inliers than this count as a failed registration.
        max_side: frames wider/taller than this are registered at reduced size (the
            transform is scaled back to full-resolution pixels).
        mask: optional (H, W) mask of static scene (non-zero = use), e.g. without the road.
    """

    def __init__(
        self,
        reference: np.ndarray | None = None,
        *,
        method: FeatureMethod = "gftt",
        max_features: int = 200,
        ransac_threshold_px: float = 1.0,
        min_inliers: int = 12,
        max_side: int = 640,
        mask: np.ndarray | None = None,
    ) -> None:
        if method not in ("gftt", "orb"):
            raise ConfigError(f"stabilisation method must be 'gftt' or 'orb', got {method!r}")
        if max_features < 8:
            raise ConfigError(f"max_features must be >= 8, got {max_features}")
        if ransac_threshold_px <= 0:
            raise ConfigError(f"ransac_threshold_px must be > 0, got {ransac_threshold_px}")
        if min_inliers < 3:
            raise ConfigError(f"min_inliers must be >= 3, got {min_inliers}")
        if max_side < 64:
            raise ConfigError(f"max_side must be >= 64, got {max_side}")
        self.method = method
        self.max_features = int(max_features)
        self.ransac_threshold_px = float(ransac_threshold_px)
        self.min_inliers = int(min_inliers)
        self.max_side = int(max_side)
        self._mask = None if mask is None else (np.asarray(mask) > 0).astype(np.uint8) * 255
        self._last = np.hstack([np.eye(2), np.zeros((2, 1))])
        self._ref_gray: np.ndarray | None = None
        self._ref_shape: tuple[int, int] | None = None
        self._scale = 1.0
        if reference is not None:
            self.set_reference(reference)

    @property
    def has_reference(self) -> bool:
        return self._ref_gray is not None

    def _prepare(self, frame: np.ndarray) -> np.ndarray:
        gray = _gray(frame)
        if self._scale != 1.0:
            gray = cv2.resize(
                gray, None, fx=self._scale, fy=self._scale, interpolation=cv2.INTER_AREA
            )
        return gray

    def set_reference(self, frame: np.ndarray) -> None:
        """Make ``frame`` the reference; later transforms map into its pixel frame."""
        _check_frame(frame, "reference")
        h, w = frame.shape[:2]
        self._ref_shape = (h, w)
        self._scale = min(1.0, self.max_side / max(h, w))
        gray = self._prepare(frame)
        mask = None
        if self._mask is not None:
            if self._mask.shape != (h, w):
                raise InputError(
                    f"stabilisation mask must have shape {(h, w)}, got {self._mask.shape}"
                )
            mask = cv2.resize(
                self._mask, (gray.shape[1], gray.shape[0]), interpolation=cv2.INTER_NEAREST
            )
        self._ref_gray = gray
        self._last = np.hstack([np.eye(2), np.zeros((2, 1))])
        if self.method == "gftt":
            pts = cv2.goodFeaturesToTrack(gray, self.max_features, 0.01, 8, mask=mask, blockSize=7)
            if pts is None or len(pts) < self.min_inliers:
                n = 0 if pts is None else len(pts)
                log.warning("stabilisation reference has only %d corners", n)
                self._ref_pts = np.zeros((0, 1, 2), np.float32)
                return
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
            self._ref_pts = cv2.cornerSubPix(gray, pts.astype(np.float32), (5, 5), (-1, -1), crit)
        else:
            self._orb = cv2.ORB_create(nfeatures=self.max_features)
            self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
            self._ref_kp, self._ref_desc = self._orb.detectAndCompute(gray, mask)

    def _correspondences(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Matched points (cur (N, 2), ref (N, 2)) at working resolution."""
        assert self._ref_gray is not None
        if self.method == "gftt":
            ref = self._ref_pts
            if len(ref) == 0:
                return np.zeros((0, 2)), np.zeros((0, 2))
            lk = {
                "winSize": _LK_WIN,
                "maxLevel": _LK_LEVELS,
                "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
            }
            cur, st, _ = cv2.calcOpticalFlowPyrLK(self._ref_gray, gray, ref, None, **lk)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(gray, self._ref_gray, cur, None, **lk)
            # Forward-backward consistency drops corners that LK followed onto the wrong
            # texture (occluded by a vehicle, or on a moving vehicle).
            fb = np.linalg.norm((back - ref).reshape(-1, 2), axis=1)
            good = (st.ravel() == 1) & (st2.ravel() == 1) & (fb < 0.5)
            return cur.reshape(-1, 2)[good].astype(np.float64), ref.reshape(-1, 2)[good].astype(
                np.float64
            )
        kp, desc = self._orb.detectAndCompute(gray, None)
        if desc is None or self._ref_desc is None:
            return np.zeros((0, 2)), np.zeros((0, 2))
        matches = self._matcher.match(desc, self._ref_desc)
        cur = np.array([kp[m.queryIdx].pt for m in matches], np.float64).reshape(-1, 2)
        ref = np.array([self._ref_kp[m.trainIdx].pt for m in matches], np.float64).reshape(-1, 2)
        return cur, ref

    def register(self, frame: np.ndarray) -> Stabilization:
        """Transform mapping ``frame``'s pixels into the reference frame.

        The first frame registered becomes the reference when none was given (identity).
        On failure (too few inliers) the last good transform is returned with ``ok=False``.
        """
        _check_frame(frame)
        if self._ref_gray is None:
            self.set_reference(frame)
            return self._result(self._last, 0, True)
        if frame.shape[:2] != self._ref_shape:
            raise InputError(
                f"frame shape {frame.shape[:2]} differs from the reference {self._ref_shape}"
            )
        gray = self._prepare(frame)
        cur, ref = self._correspondences(gray)
        if len(cur) < self.min_inliers:
            log.debug("stabilisation: only %d correspondences", len(cur))
            return self._result(self._last, len(cur), False)
        _, inl = cv2.estimateAffinePartial2D(
            cur,
            ref,
            method=cv2.RANSAC,
            ransacReprojThreshold=self.ransac_threshold_px,
            maxIters=2000,
            confidence=0.995,
            refineIters=0,
        )
        inliers = np.zeros(len(cur), bool) if inl is None else inl.ravel().astype(bool)
        if inliers.sum() < self.min_inliers:
            return self._result(self._last, int(inliers.sum()), False)
        a = fit_rigid(cur[inliers], ref[inliers])
        # One re-selection with the rigid model: RANSAC's similarity may have admitted
        # points that only fit thanks to its scale freedom.
        res = np.linalg.norm(apply_transform(cur, a) - ref, axis=1)
        keep = res < self.ransac_threshold_px
        if keep.sum() >= self.min_inliers:
            a = fit_rigid(cur[keep], ref[keep])
            inliers = keep
        if self._scale != 1.0:
            # working px p_s = s·p + c with c = (s − 1)/2 (pixel-centre convention of the
            # area resize), so in full-resolution px the translation is (R c + t − c) / s
            c = np.full(2, (self._scale - 1.0) / 2)
            a = np.hstack([a[:, :2], ((a[:, :2] @ c + a[:, 2] - c) / self._scale)[:, None]])
        self._last = a
        return self._result(a, int(inliers.sum()), True)

    @staticmethod
    def _result(a: np.ndarray, n: int, ok: bool) -> Stabilization:
        a = np.array(a, np.float64)
        a.flags.writeable = False
        return Stabilization(a, math.degrees(math.atan2(a[1, 0], a[0, 0])), a[:, 2].copy(), n, ok)


# ---------------------------------------------------------------------------------------
# composite
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PreprocessedFrame:
    """Output of :class:`Preprocessor` for one frame.

    Attributes:
        image: frame to hand to the detector (enhanced when dark; never warped).
        transform: (2, 3) current-frame px → reference-frame px (identity when
            stabilisation is off). Apply it to detection coordinates.
        enhanced: whether CLAHE ran.
        mean_luminance: 0–255.
        stabilization: the registration details, or None when stabilisation is off.
    """

    image: np.ndarray
    transform: NDArray[np.float64]
    enhanced: bool
    mean_luminance: float
    stabilization: Stabilization | None


class Preprocessor:
    """Contrast enhancement plus optional stabilisation, one call per frame."""

    def __init__(
        self, enhancer: ContrastEnhancer | None = None, stabilizer: Stabilizer | None = None
    ) -> None:
        self.enhancer = enhancer if enhancer is not None else ContrastEnhancer()
        self.stabilizer = stabilizer

    def __call__(self, frame: np.ndarray) -> PreprocessedFrame:
        enh = self.enhancer.apply(frame)
        # Registration runs on the raw frame: CLAHE switching on and off at dusk would
        # otherwise change the texture being matched against the reference.
        stab = self.stabilizer.register(frame) if self.stabilizer is not None else None
        transform = stab.transform if stab is not None else np.hstack([np.eye(2), np.zeros((2, 1))])
        return PreprocessedFrame(enh.image, transform, enh.applied, enh.mean_luminance, stab)
