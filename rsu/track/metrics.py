"""Tracking quality against ground truth: CLEAR-MOT identity switches and MOTA.

Per frame, truth objects are matched to tracker outputs by IoU (at least
``iou_threshold``): a truth object keeps its previous partner when they still overlap
enough (the CLEAR-MOT rule, so a swap is not hidden by a marginally better IoU), the
rest are assigned by the Hungarian method. An *identity switch* is a truth object
matched to a tracker id different from the one it was last matched to.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import linear_sum_assignment

from rsu.detections import box_iou
from rsu.errors import InputError


@dataclass(frozen=True, eq=False)
class FrameBoxes:
    """Ids (K,) and xyxy boxes (K, 4) px of one frame, truth or tracker output."""

    ids: ArrayLike
    xyxy: ArrayLike


@dataclass(frozen=True)
class TrackingMetrics:
    """CLEAR-MOT counts over a sequence.

    Attributes:
        id_switches: truth objects re-matched to a different tracker id.
        matches: matched (truth, tracker) pairs over all frames.
        misses: truth objects unmatched, summed over frames.
        false_positives: tracker boxes unmatched, summed over frames.
        n_truth: truth objects summed over frames.
        mota: 1 − (misses + false_positives + id_switches) / n_truth.
    """

    id_switches: int
    matches: int
    misses: int
    false_positives: int
    n_truth: int

    @property
    def mota(self) -> float:
        if self.n_truth == 0:
            return float("nan")
        return 1.0 - (self.misses + self.false_positives + self.id_switches) / self.n_truth


def clear_mot(
    truth: Sequence[FrameBoxes], tracked: Sequence[FrameBoxes], iou_threshold: float = 0.5
) -> TrackingMetrics:
    """CLEAR-MOT metrics of ``tracked`` against ``truth`` (same number of frames)."""
    if len(truth) != len(tracked):
        raise InputError(f"truth has {len(truth)} frames, tracked has {len(tracked)}")
    last: dict[int, int] = {}  # truth id -> tracker id it was last matched to
    switches = matches = misses = fps = n_truth = 0
    for gt, tr in zip(truth, tracked, strict=True):
        g_ids = np.asarray(gt.ids, np.int64).reshape(-1)
        t_ids = np.asarray(tr.ids, np.int64).reshape(-1)
        g_box = np.asarray(gt.xyxy, np.float64).reshape(-1, 4)
        t_box = np.asarray(tr.xyxy, np.float64).reshape(-1, 4)
        if len(g_ids) != len(g_box) or len(t_ids) != len(t_box):
            raise InputError("ids and boxes differ in length in a frame")
        n_truth += len(g_ids)
        iou = box_iou(g_box, t_box)
        pairs: list[tuple[int, int]] = []
        used_g: set[int] = set()
        used_t: set[int] = set()
        # keep previous correspondences that still overlap enough
        t_index = {int(t): j for j, t in enumerate(t_ids)}
        for i, g in enumerate(g_ids):
            j = t_index.get(last.get(int(g), -(10**9)))
            if j is not None and j not in used_t and iou[i, j] >= iou_threshold:
                pairs.append((i, j))
                used_g.add(i)
                used_t.add(j)
        rest_g = [i for i in range(len(g_ids)) if i not in used_g]
        rest_t = [j for j in range(len(t_ids)) if j not in used_t]
        if rest_g and rest_t:
            sub = iou[np.ix_(rest_g, rest_t)]
            r, c = linear_sum_assignment(-sub)
            for a, b in zip(r, c, strict=True):
                if sub[a, b] >= iou_threshold:
                    pairs.append((rest_g[a], rest_t[b]))
                    used_g.add(rest_g[a])
                    used_t.add(rest_t[b])
        for i, j in pairs:
            g, t = int(g_ids[i]), int(t_ids[j])
            if g in last and last[g] != t:
                switches += 1
            last[g] = t
        matches += len(pairs)
        misses += len(g_ids) - len(used_g)
        fps += len(t_ids) - len(used_t)
    return TrackingMetrics(switches, matches, misses, fps, n_truth)
