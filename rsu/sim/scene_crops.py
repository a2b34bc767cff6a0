"""Keypoint training crops cut from full rendered scenes, framed on the detector's boxes.

:mod:`rsu.sim.crops` renders one vehicle per crop, framed on its tight true box. At run
time the keypoint network sees something else: the edge pipeline's CenterNet box (loose,
shifted), of a vehicle drawn by the full-frame renderer (small and soft when far away,
partly hidden when queued behind another), on the contrast-enhanced frame. This module
makes crops of exactly that kind, so a fine-tune sees the run-time input:

1. a clip is set up by :func:`rsu.detect.simframes.randomised_clip`, as the detector's
   training frames (randomised built-in scenario, frames at t = 8 + 1.2 k + U(0, 1.2) s),
   rendered at full resolution;
2. the frame goes through the pipeline's preprocessing (:class:`rsu.preprocess.
   ContrastEnhancer` from the default config) and its detector (``centernet`` with the
   options :class:`rsu.pipeline.EdgePipeline` passes);
3. vehicle detections are matched greedily by IoU to the true vehicles; each match gives a
   square region centred on the *detector* box, ``context × 1.2 ×`` its longer side (room
   for ``keypoints.data.make_example`` to re-crop with the run-time margin and jitter),
   scaled down to ``max_side`` px when larger, with the true keypoints and class.

Crops are deterministic given ``(seed, clip)``; the stored format is that of
:func:`rsu.sim.crops.write_crops` (``keypoints.data.load_crops_dir`` reads both).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calibration.templates import VEHICLE_CLASSES
from keypoints.crop import crop_transform
from rsu.detect.simframes import randomised_clip
from rsu.detections import box_iou
from rsu.errors import InputError
from rsu.sim.crops import CropSample, crop_record

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: The detector the edge pipeline runs for ``rsu demo --detector centernet``.
DETECTOR_SPEC = "centernet"
#: Detector class names that get keypoints (as :data:`rsu.pipeline.KEYPOINT_CLASSES`).
_VEHICLE_NAMES = frozenset(VEHICLE_CLASSES) | {"vehicle"}
#: Names of the counters in ``meta.json`` and of ``iter_scene_crops(stats=...)``.
COUNTERS = ("frames", "detections", "matched", "unmatched", "no_visible", "crops")


def pipeline_config(spec: str = DETECTOR_SPEC) -> Any:
    """The default edge configuration with detector ``spec`` (as ``rsu demo`` builds it)."""
    from rsu.config import validate_config

    return validate_config({"detector": {"spec": spec}}, "scene-crops")


def pipeline_detector(config: Any = None, *, threads: int | None = None) -> Any:
    """The detector :class:`rsu.pipeline.EdgePipeline` builds from ``config``.

    Same options as the pipeline (spec, ``conf_threshold``, ``motion_gate``); ``threads``
    overrides the pipeline's onnxruntime thread count (None: the pipeline's choice). No
    region of interest: the default configuration has none.
    """
    from rsu.detect import create_detector, detector_takes_threads
    from rsu.pipeline import _half_cores

    c = config if config is not None else pipeline_config()
    opts: dict[str, Any] = {}
    if c.detector.conf_threshold is not None:
        opts["conf_threshold"] = c.detector.conf_threshold
    if threads is None:
        threads = c.detector.threads or (_half_cores() if c.detector.ahead else None)
    if threads is not None and detector_takes_threads(c.detector.spec):
        opts["threads"] = threads
    return create_detector(c.detector.spec, motion_gate=c.detector.motion_gate, **opts)


def pipeline_enhancer(config: Any = None) -> Any:
    """The pipeline's preprocessing :class:`rsu.preprocess.ContrastEnhancer` for ``config``."""
    from rsu.preprocess import ContrastEnhancer

    c = config if config is not None else pipeline_config()
    return ContrastEnhancer(c.preprocess.clahe, dark_threshold=c.preprocess.dark_luminance)


def region_transform(box: FloatArray, context: float, max_side: int
                     ) -> tuple[FloatArray, int, int]:
    """(2, 3) frame px → region px, native side and output side for detector ``box``.

    The region is the square of side ``context × 1.2 × max(w, h)`` centred on the box
    (the :func:`keypoints.crop.crop_transform` convention, pixel centres on integers),
    cut at ``native = ceil(side)`` px and shrunk to ``max_side`` px when larger; the
    matrix includes the shrink (``cv2.resize`` maps x → (x + 0.5) r − 0.5).
    """
    w, h = box[2] - box[0], box[3] - box[1]
    side = context * 1.2 * max(w, h)
    native = max(int(np.ceil(side)), 1)
    margin = (context * 1.2 - 1.0) / 2.0
    a = crop_transform(box, native, margin)
    out = min(native, int(max_side))
    if out < native:
        r = out / native
        shrink = np.array([[r, 0.0, 0.5 * r - 0.5], [0.0, r, 0.5 * r - 0.5], [0, 0, 1]])
        a = (shrink @ np.vstack([a, [0.0, 0.0, 1.0]]))[:2]
    return a, native, out


def _cut_region(image: NDArray[np.uint8], box: FloatArray, context: float, max_side: int
                ) -> tuple[NDArray[np.uint8], FloatArray]:
    """The region image around ``box`` and its (2, 3) transform (:func:`region_transform`)."""
    a, native, out = region_transform(box, context, max_side)
    a_native = crop_transform(box, native, (context * 1.2 - 1.0) / 2.0)
    img = cv2.warpAffine(image, a_native, (native, native), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    if out < native:
        img = cv2.resize(img, (out, out), interpolation=cv2.INTER_AREA)
    return img, a


def _apply(a: FloatArray, pts: FloatArray) -> FloatArray:
    return pts @ a[:, :2].T + a[:, 2]


def match_detections(det_boxes: FloatArray, true_boxes: FloatArray, min_iou: float
                     ) -> list[tuple[int, int]]:
    """Greedy one-to-one (detection, truth) pairs by decreasing IoU, each ≥ ``min_iou``."""
    if not len(det_boxes) or not len(true_boxes):
        return []
    iou = box_iou(det_boxes, true_boxes)
    pairs: list[tuple[int, int]] = []
    used_d: set[int] = set()
    used_t: set[int] = set()
    order = np.argsort(-iou, axis=None, kind="stable")
    for flat in order:
        d, t = divmod(int(flat), iou.shape[1])
        if iou[d, t] < min_iou:
            break
        if d in used_d or t in used_t:
            continue
        pairs.append((d, t))
        used_d.add(d)
        used_t.add(t)
    return pairs


def _vehicle_detections(dets: Any, min_box_px: float) -> FloatArray:
    """(N, 4) boxes of the detections of a vehicle class with longer side ≥ ``min_box_px``."""
    if not len(dets):
        return np.zeros((0, 4))
    xyxy = np.asarray(dets.xyxy, np.float64).reshape(-1, 4)
    names = np.asarray(dets.class_name)
    long_side = np.maximum(xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1])
    keep = np.array([str(n) in _VEHICLE_NAMES for n in names], bool) & (long_side >= min_box_px)
    return xyxy[keep]


def _sample(image: NDArray[np.uint8], det_box: FloatArray, user: Any, context: float,
            max_side: int) -> CropSample | None:
    """The crop of one matched vehicle, or None when none of its keypoints is in view."""
    vis = np.asarray(user.visibility, np.int8).copy()
    kp = np.asarray(user.keypoints, np.float64).copy()
    finite = np.all(np.isfinite(kp), axis=1)
    vis[~finite] = 0
    kp[~finite] = 0.0
    if not np.any(vis > 0):
        return None
    region, a = _cut_region(image, det_box, context, max_side)
    side = region.shape[0]
    kp_r = _apply(a, kp)
    inside = np.all((kp_r >= -0.5) & (kp_r <= side - 0.5), axis=1)
    vis[~inside] = 0
    box_r = _apply(a, det_box.reshape(2, 2)).reshape(4)
    return CropSample(region, kp_r.astype(np.float32), vis, box_r.astype(np.float32),
                      str(user.cls))


def _count(stats: dict[str, int] | None, key: str, n: int = 1) -> None:
    if stats is not None:
        stats[key] = stats.get(key, 0) + n


def iter_scene_crops(seed: int, clip: int, *, frames_per_clip: int = 6, detector: Any = None,
                     min_box_px: float = 16.0, match_iou: float = 0.5, context: float = 1.6,
                     max_side: int = 192, stats: dict[str, int] | None = None,
                     ) -> Iterator[CropSample]:
    """Crops of clip ``clip`` of ``seed`` framed on the detector's boxes (module doc).

    Args:
        detector: anything with ``detect(image) -> Detections`` (default: the pipeline's
            ``centernet``, :func:`pipeline_detector`).
        min_box_px: vehicle detections with a shorter longer side are dropped (the
            pipeline's ``keypoints.min_box_px``).
        match_iou: least IoU between a detection and the true box it is matched to.
        context: region side over the run-time crop's (``1.2 ×`` the box's longer side).
        max_side: regions larger than this are shrunk to it, px.
        stats: counters (:data:`COUNTERS`) incremented in place, if given.
    """
    if frames_per_clip < 1:
        raise InputError(f"frames_per_clip: must be >= 1, got {frames_per_clip}")
    if context < 1.0 / 1.2:
        raise InputError(f"context: must be >= 1/1.2 (the run-time crop), got {context}")
    if max_side < 16:
        raise InputError(f"max_side: must be >= 16 px, got {max_side}")
    det = detector if detector is not None else pipeline_detector()
    enhancer = pipeline_enhancer()
    sim, times, _ = randomised_clip(int(seed), int(clip), frames_per_clip)
    for t in times:
        image, truth, _ = sim.render_layers(t)
        yield from _frame_crops(enhancer.apply(image).image, truth, det, min_box_px,
                                match_iou, context, max_side, stats)


def _frame_crops(image: NDArray[np.uint8], truth: Any, detector: Any, min_box_px: float,
                 match_iou: float, context: float, max_side: int,
                 stats: dict[str, int] | None) -> Iterator[CropSample]:
    """The crops of one (preprocessed) frame."""
    _count(stats, "frames")
    boxes = _vehicle_detections(detector.detect(image), min_box_px)
    users = [u for u in truth.users if u.keypoints is not None and u.box is not None
             and u.visibility is not None]
    true_boxes = np.array([np.asarray(u.box, np.float64) for u in users]).reshape(-1, 4)
    pairs = match_detections(boxes, true_boxes, match_iou)
    _count(stats, "detections", len(boxes))
    _count(stats, "matched", len(pairs))
    _count(stats, "unmatched", len(boxes) - len(pairs))
    for d, t in pairs:
        sample = _sample(image, boxes[d], users[t], context, max_side)
        if sample is None:
            _count(stats, "no_visible")
            continue
        _count(stats, "crops")
        yield sample


# --- writing ---------------------------------------------------------------------------------

_WORKER_DETECTOR: Any = None


def _init_worker() -> None:
    """Pool initializer: one single-threaded detector per worker process."""
    global _WORKER_DETECTOR
    _WORKER_DETECTOR = pipeline_detector(threads=1)


_Encoded = tuple[list[tuple[bytes, dict[str, object]]], dict[str, int]]


def _encode_clip(args: tuple[int, int, int, Any]) -> _Encoded:
    """Render one clip's crops and JPEG-encode them (quality 95), with its counters."""
    seed, clip, frames_per_clip, detector = args
    det = detector if detector is not None else _WORKER_DETECTOR
    stats = dict.fromkeys(COUNTERS, 0)
    out = []
    for sample in iter_scene_crops(seed, clip, frames_per_clip=frames_per_clip, detector=det,
                                   stats=stats):
        ok, buf = cv2.imencode(".jpg", sample.image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:  # pragma: no cover - cv2 encodes any uint8 BGR image
            raise RuntimeError("JPEG encoding failed")
        out.append((buf.tobytes(), crop_record(sample, "")))
    return out, stats


def write_scene_crops(n_clips: int, out: str | Path, *, seed: int, first_clip: int = 0,
                      frames_per_clip: int = 6, workers: int = 1,
                      progress: Callable[[int], None] | None = None) -> Path:
    """Write ``out/images/%06d.jpg``, ``out/labels.jsonl`` and ``out/meta.json``.

    Clips ``first_clip`` … ``first_clip + n_clips - 1``; the labels are
    :func:`rsu.sim.crops.crop_record` lines, numbered in clip order, so the output does
    not depend on ``workers``. ``meta.json`` holds the seed, the clips and the counters
    (:data:`COUNTERS`). Returns the labels path.

    Args:
        workers: processes rendering clips in parallel (spawned, each with its own
            single-threaded detector); 1 = in this process with the pipeline's threads.
        progress: called with the number of clips finished (e.g. ``tqdm.update``).
    """
    if n_clips < 1:
        raise InputError(f"n_clips: must be >= 1, got {n_clips}")
    if workers < 1:
        raise InputError(f"workers: must be >= 1, got {workers}")
    if first_clip < 0:
        raise InputError(f"first_clip: must be >= 0, got {first_clip}")
    root = Path(out)
    (root / "images").mkdir(parents=True, exist_ok=True)
    labels = root / "labels.jsonl"
    clips = range(first_clip, first_clip + n_clips)
    totals = dict.fromkeys(COUNTERS, 0)
    with labels.open("w") as fh:
        if workers == 1:
            det = pipeline_detector()
            jobs = [(seed, c, frames_per_clip, det) for c in clips]
            _write_results(root, fh, map(_encode_clip, jobs), totals, progress)
        else:
            import multiprocessing as mp

            jobs = [(seed, c, frames_per_clip, None) for c in clips]
            with mp.get_context("spawn").Pool(workers, initializer=_init_worker) as pool:
                _write_results(root, fh, pool.imap(_encode_clip, jobs), totals, progress)
    meta = {"seed": int(seed), "first_clip": int(first_clip), "clips": int(n_clips),
            "frames_per_clip": int(frames_per_clip), "detector": DETECTOR_SPEC,
            "counts": totals}
    (root / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    log.info("scene crops: %d crops from %d frames (%d detections, %d matched) in %s",
             totals["crops"], totals["frames"], totals["detections"], totals["matched"], root)
    return labels


def _write_results(root: Path, fh: Any,
                   results: Iterator[_Encoded],
                   totals: dict[str, int], progress: Callable[[int], None] | None) -> None:
    for batch, stats in results:
        for data, rec in batch:
            rec["file"] = f"images/{totals['crops']:06d}.jpg"
            (root / str(rec["file"])).write_bytes(data)
            fh.write(json.dumps(rec) + "\n")
            totals["crops"] += 1
        for key in COUNTERS:
            if key != "crops":
                totals[key] += stats[key]
        if progress is not None:
            progress(1)


__all__ = ["COUNTERS", "iter_scene_crops", "match_detections", "pipeline_detector",
           "pipeline_enhancer", "region_transform", "write_scene_crops"]
