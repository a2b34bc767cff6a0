"""Standing still, and slow motion, by appearance: how far has the picture inside a
track's box moved?

The box test (:meth:`rsu.pipeline.TrackInfo.standing_still`) reads the detector's boxes,
and a learned detector's box of a stopped vehicle can jump between two shapes from one
frame to the next: the vehicle then "moves" by a few pixels, which at 50 m is metres a
second on the ground. The pixels inside the box do not jump. This test keeps, per track,
a few snapshots of the grey-level patch under its box, and compares the current frame
with the snapshot taken about a window ago *at the same place* by phase correlation: a
vehicle that stood still shows no shift there; one that moved shows its motion or, having
left the place, no clear correlation at all.

Phase correlation weighs every pixel of the patch, and the road around a small vehicle
is part of its box, so a vehicle that drove off could correlate with the road it left at
zero shift. Two guards: the current box must still cover the snapshot's place
(``min_iou``), and the correlation peak must be sharp (``min_response``).

The same snapshots measure how far a moving vehicle's picture went
(:meth:`PatchStillness.displacement`): the snapshot from a fraction of a second ago is
compared with the patch at its place moved by the box's own displacement, so what the
correlation finds is the box's error, and the picture's displacement is free of it. The
pipeline carries that to the ground as a velocity for slow vehicles.
"""

from __future__ import annotations

import functools
import math
from collections import deque
from dataclasses import dataclass, field

import cv2
import numpy as np

from rsu.detections import box_iou
from rsu.errors import ConfigError, InputError
from rsu.preprocess import apply_transform, invert_transform

#: longer side of the patch the correlation runs on (bigger boxes are shrunk to it)
_PATCH_MAX_PX = 64


def _int_box(box: np.ndarray) -> np.ndarray:
    return np.rint(np.asarray(box, np.float64)).astype(int)


def _centre(box: np.ndarray) -> np.ndarray:
    return np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2], np.float64)


def cut_patch(gray: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The float32 patch of ``gray`` under ``box`` (x1, y1, x2, y2 px, rounded to whole
    pixels, clipped to the image), shrunk so its longer side is at most 64 px, and the
    factor that turns its pixels back into image pixels; None when under 8 px a side."""
    h, w = gray.shape[:2]
    b = _int_box(box)
    x1, y1, x2, y2 = max(b[0], 0), max(b[1], 0), min(b[2], w), min(b[3], h)
    if x2 - x1 < 8 or y2 - y1 < 8:
        return None
    patch = gray[y1:y2, x1:x2].astype(np.float32)
    side = max(x2 - x1, y2 - y1)
    if side <= _PATCH_MAX_PX:
        return patch, 1.0
    k = _PATCH_MAX_PX / side
    size = (max(math.floor((x2 - x1) * k + 0.5), 8), max(math.floor((y2 - y1) * k + 0.5), 8))
    return cv2.resize(patch, size, interpolation=cv2.INTER_AREA), 1.0 / k


@functools.lru_cache(maxsize=512)
def _hanning(shape: tuple[int, ...]) -> np.ndarray:
    return cv2.createHanningWindow((shape[1], shape[0]), cv2.CV_32F)


def patch_shift(then: np.ndarray, now: np.ndarray) -> tuple[float, float, float]:
    """Phase correlation of two equally sized float32 patches: the shift (dx, dy) in
    patch pixels that carries ``then`` onto ``now``, and the peak's response (a sharp,
    lone peak is near 1 or above; noise, a blank patch or two unrelated patches give
    a low one)."""
    if then.shape != now.shape:
        raise InputError(f"patches differ in shape: {then.shape} vs {now.shape}")
    win = _hanning(then.shape)
    # without its (windowed) mean, a featureless patch cannot correlate: the window's
    # own peak at zero shift would otherwise read as "still" on a blank road
    then = then - float((then * win).sum() / win.sum())
    now = now - float((now * win).sum() / win.sum())
    (dx, dy), response = cv2.phaseCorrelate(then, now, win)
    return float(dx), float(dy), float(response)


@dataclass
class _Snapshot:
    t: float
    box: np.ndarray  # x1, y1, x2, y2 where the patch was cut (this frame's pixels)
    patch: np.ndarray
    scale: float
    to_ref: np.ndarray | None  # that frame's stabilisation, or None


@dataclass
class PatchStillness:
    """One track's snapshots and the test; :meth:`observe` once per frame it is seen.

    ``window_s``: how long ago the compared snapshot is (the box test's window);
    ``tol_px``: the largest shift, image pixels, that still counts as standing still;
    ``every_s``: how often a snapshot is kept."""

    window_s: float = 1.0
    tol_px: float = 1.5
    min_response: float = 0.3
    min_iou: float = 0.7
    every_s: float = 0.2
    snaps: deque[_Snapshot] = field(default_factory=deque)

    def __post_init__(self) -> None:
        if not self.window_s > 0 or not self.every_s > 0 or self.every_s > self.window_s:
            raise ConfigError(f"patch stillness: need 0 < every_s ≤ window_s, got "
                              f"{self.every_s}, {self.window_s}")
        if not self.tol_px > 0:
            raise ConfigError(f"patch stillness: tol_px must be > 0, got {self.tol_px}")

    def observe(self, t: float, gray: np.ndarray, box: np.ndarray,
                to_ref: np.ndarray | None = None, compare: bool = True) -> bool:
        """Record this frame and say whether the track stands still: the patch under
        the place of the snapshot from ``window_s`` ago (within ``every_s``) shows no
        shift above ``tol_px`` now. ``box`` is the track's box in ``gray``'s pixels;
        ``to_ref`` (2, 3), this frame's stabilisation (its pixels → the reference
        frame's): a snapshot's place is followed through pole sway, so a camera that
        moved does not make a parked car move (rotation is neglected: a fraction of a
        degree over a window). ``compare=False`` only records (False): a vehicle known
        to be moving fast need not pay for the correlation."""
        box = np.asarray(box, np.float64)
        snaps = self.snaps
        # a snapshot only compares within one stretch of sight; a gap empties it
        if snaps and t - snaps[-1].t > self.window_s + self.every_s:
            snaps.clear()
        still = False
        while len(snaps) > 1 and snaps[1].t <= t - self.window_s:
            snaps.popleft()
        if compare and snaps and abs((t - snaps[0].t) - self.window_s) <= self.every_s:
            ref = snaps[0]
            place = ref.box
            if to_ref is not None or ref.to_ref is not None:
                c = _centre(place)
                moved = _to_raw(_to_stab(c, ref.to_ref), to_ref) - c
                place = place + np.tile(moved, 2)
            if box_iou(place, box)[0, 0] >= self.min_iou:
                cut = cut_patch(gray, place)
                if cut is not None and cut[0].shape == ref.patch.shape:
                    dx, dy, resp = patch_shift(ref.patch, cut[0])
                    still = (resp >= self.min_response
                             and np.hypot(dx, dy) * ref.scale <= self.tol_px)
        if not snaps or t - snaps[-1].t >= self.every_s - 1e-9:
            cut = cut_patch(gray, box)
            if cut is not None:
                snaps.append(_Snapshot(t, box.copy(), cut[0], cut[1],
                                       None if to_ref is None else np.array(to_ref, float)))
        return still

    def displacement(self, t: float, gray: np.ndarray, box: np.ndarray,
                     to_ref: np.ndarray | None = None, lag_s: float = 0.4,
                     min_iou: float = 0.5) -> tuple[np.ndarray, np.ndarray, float] | None:
        """How far the picture of the vehicle moved over the last ``lag_s`` (call after
        :meth:`observe` of this frame): the snapshot closest to that age is compared with
        the patch at its place moved by the box's own displacement, so the box's jitter
        is measured out. Returns the snapshot's centre then and where it is now, both in
        stabilised pixels (2,), and the time between, s; None when no snapshot is of a
        fitting age, the patch left the picture, the box no longer covers it, or the
        correlation is weak."""
        box = np.asarray(box, np.float64)
        best = None
        for snap in self.snaps:
            age = t - snap.t
            if lag_s / 2 <= age <= 1.5 * lag_s and (
                    best is None or abs(age - lag_s) < abs(t - best.t - lag_s)):
                best = snap
        if best is None:
            return None
        ib = _int_box(best.box)
        step = np.rint(_centre(box) - _centre(best.box))
        place = ib + np.tile(step, 2)
        if box_iou(place, box)[0, 0] < min_iou:
            return None
        cut = cut_patch(gray, place)
        if cut is None or cut[0].shape != best.patch.shape:
            return None
        dx, dy, resp = patch_shift(best.patch, cut[0])
        if resp < self.min_response:
            return None
        p_then = _centre(ib)
        p_now = p_then + step + np.array([dx, dy]) * best.scale
        return _to_stab(p_then, best.to_ref), _to_stab(p_now, to_ref), t - best.t


def _to_stab(p: np.ndarray, to_ref: np.ndarray | None) -> np.ndarray:
    return p if to_ref is None else apply_transform(p[None], to_ref)[0]


def _to_raw(p: np.ndarray, to_ref: np.ndarray | None) -> np.ndarray:
    return p if to_ref is None else apply_transform(p[None], invert_transform(to_ref))[0]

