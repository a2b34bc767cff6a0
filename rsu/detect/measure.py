"""Measure the perception front end on this machine (a script, not a timed test).

``python -m rsu.detect.measure [--data DIR] [--repeats N] [--threads T] [--json]``

Times, as median milliseconds per call over ``--repeats`` frames:

* FastestDet on 320×240 frames (the real clip) and on 1280×720 (the clip upscaled),
* FastestDet behind the motion gate on the real clip,
* the motion detector at both sizes,
* CLAHE and stabilisation (gftt) at both sizes,
* ByteTrack with 30 synthetic objects in view;

and the ground-filter accuracy (CV, CA, seed-003 baseline) on the simulated
constant-acceleration track of ``tests/rsu/track/test_kalman.py`` (25 fps, 0.3 m noise):
online (each filter's estimate at the current frame) and, for the seed-003 baseline, also
offline (centred window over the whole track, compared at the smoothed samples' times).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rsu.bench.report import emit, format_table
from rsu.detect.fastestdet import FastestDetDetector
from rsu.detect.motion import MotionDetector
from rsu.detections import Detections
from rsu.errors import InputError
from rsu.preprocess import ContrastEnhancer, Stabilizer
from rsu.track import ByteTracker, create_motion_filter, refine_trajectory


def _default_data() -> Path:
    env = os.environ.get("RSU_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _frames(path: Path, n: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while len(frames) < n:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    if not frames:
        raise InputError(f"no frames read from {path}")
    return frames


def _time(
    fn: Callable[[np.ndarray], Any], frames: list[np.ndarray], warmup: int = 3
) -> tuple[float, float]:
    """Median and minimum ms of ``fn(frame)`` over ``frames`` (after ``warmup`` untimed
    calls); on a shared machine the minimum is the better estimate of the unloaded cost."""
    for f in frames[:warmup]:
        fn(f)
    ms = []
    for f in frames:
        t0 = time.perf_counter()
        fn(f)
        ms.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ms), min(ms)


def _tracker_frames(n_objects: int, n_frames: int, seed: int = 0) -> list[Detections]:
    rng = np.random.default_rng(seed)
    start = rng.uniform([0, 0], [1200, 680], (n_objects, 2))
    vel = rng.uniform(-4, 4, (n_objects, 2))
    size = rng.uniform(30, 90, (n_objects, 2))
    out = []
    for k in range(n_frames):
        p = start + vel * k
        xyxy = np.hstack([p, p + size]) + rng.normal(0, 0.7, (n_objects, 4))
        out.append(
            Detections(
                xyxy.astype(np.float32),
                rng.uniform(0.3, 0.95, n_objects),
                np.zeros(n_objects, np.int64),
            )
        )
    return out


def _filter_accuracy() -> list[dict[str, Any]]:
    fps, dur, noise = 25.0, 12.0, 0.3
    t = np.arange(int(fps * dur)) / fps
    v0, a = np.array([12.0, 4.0]), np.array([-1.2, 0.8])
    pos = v0 * t[:, None] + 0.5 * a * t[:, None] ** 2
    vel = v0 + a * t[:, None]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    heading = np.arctan2(vel[:, 1], vel[:, 0])
    accel = (vel @ a) / speed
    k = t >= 2.0
    rows = []
    for name in ("kalman-cv", "kalman-ca", "kalman-imm", "seed003"):
        errs, us = [], []
        for seed in range(5):
            z = pos + np.random.default_rng(seed).normal(0, noise, pos.shape)
            f = create_motion_filter(name)
            t0 = time.perf_counter()
            st = [f.update(ti, zi, noise) for ti, zi in zip(t, z, strict=True)]
            us.append((time.perf_counter() - t0) / len(t) * 1e6)
            sp = np.array([s.speed_mps for s in st])
            hd = np.array([s.heading_rad for s in st])
            ac = np.array([s.accel_mps2 for s in st])
            xy = np.array([[s.x, s.y] for s in st])
            dh = np.abs((hd - heading + np.pi) % (2 * np.pi) - np.pi)
            errs.append(
                [
                    np.mean(np.abs(sp - speed)[k]),
                    math.degrees(np.mean(dh[k])),
                    np.mean(np.abs(ac - accel)[k]),
                    math.sqrt(np.mean(np.sum((xy - pos) ** 2, axis=1)[k])),
                ]
            )
        e = np.mean(errs, axis=0)
        rows.append(
            {
                "filter": name,
                "speed_mae_mps": float(e[0]),
                "speed_mae_kmh": float(e[0] * 3.6),
                "heading_mae_deg": float(e[1]),
                "accel_mae_mps2": float(e[2]),
                "pos_rmse_m": float(e[3]),
                "us_per_update": float(statistics.median(us)),
            }
        )
    # the seed's own offline form: centred window over the whole track
    errs = []
    for seed in range(5):
        z = pos + np.random.default_rng(seed).normal(0, noise, pos.shape)
        r = refine_trajectory(t, z)
        m = r.t >= 2.0
        dh = np.abs((r.heading - np.interp(r.t, t, heading) + np.pi) % (2 * np.pi) - np.pi)
        truth_xy = np.column_stack([np.interp(r.t, t, pos[:, i]) for i in range(2)])
        errs.append(
            [
                np.mean(np.abs(r.speed - np.interp(r.t, t, speed))[m]),
                math.degrees(np.mean(dh[m])),
                np.mean(np.abs(r.accel - np.interp(r.t, t, accel))[m]),
                math.sqrt(np.mean(np.sum((r.xy - truth_xy) ** 2, axis=1)[m])),
            ]
        )
    e = np.mean(errs, axis=0)
    rows.append(
        {
            "filter": "seed003-offline",
            "speed_mae_mps": float(e[0]),
            "speed_mae_kmh": float(e[0] * 3.6),
            "heading_mae_deg": float(e[1]),
            "accel_mae_mps2": float(e[2]),
            "pos_rmse_m": float(e[3]),
            "us_per_update": None,
        }
    )
    return rows


def measure(data: Path, repeats: int, threads: int | None) -> dict[str, Any]:
    """Run every measurement; a JSON-able dict of rows."""
    model = data / "models" / "FastestDet.onnx"
    clip = data / "clips" / "video03.avi"
    small = _frames(clip, max(repeats, 60) + 40)
    big = [cv2.resize(f, (1280, 720), interpolation=cv2.INTER_LINEAR) for f in small]
    det = FastestDetDetector(model, threads=threads)
    rows: list[dict[str, Any]] = []

    def row(stage: str, size: str, ms: tuple[float, float]) -> None:
        med, best = ms
        rows.append(
            {"stage": stage, "frame": size, "ms_median": med, "ms_min": best, "fps": 1e3 / med}
        )

    row("fastestdet", "320x240", _time(det.detect, small[:repeats]))
    row("fastestdet", "1280x720", _time(det.detect, big[:repeats]))
    for frames, size in ((small, "320x240"), (big, "1280x720")):
        m = MotionDetector(warmup_frames=0)
        for f in frames[:40]:  # learn the background first
            m.detect(f)
        row("motion", size, _time(m.detect, frames[40 : 40 + repeats], warmup=0))
    from rsu.detect.base import MotionGated

    gated = MotionGated(det, MotionDetector())
    for f in small[:40]:
        gated.detect(f)
    row("fastestdet+motion_gate", "320x240", _time(gated.detect, small[40 : 40 + repeats], 0))
    enh = ContrastEnhancer("on")
    row("clahe", "320x240", _time(enh.apply, small[:repeats]))
    row("clahe", "1280x720", _time(enh.apply, big[:repeats]))
    for frames, size in ((small, "320x240"), (big, "1280x720")):
        st = Stabilizer(frames[0])
        row("stabilise(gftt)", size, _time(st.register, frames[1 : repeats + 1], warmup=0))
    trk_frames = _tracker_frames(30, repeats + 50)
    tracker = ByteTracker()
    for d in trk_frames[:50]:  # let all 30 tracks confirm
        tracker.update(d)
    row("bytetrack(30 objects)", "-", _time(tracker.update, trk_frames[50:], warmup=0))
    return {
        "timing": rows,
        "ground_filters": _filter_accuracy(),
        "threads": threads,
        "cpu_count": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--data",
        type=Path,
        default=_default_data(),
        help="the shared data folder (models/, clips/)",
    )
    p.add_argument("--repeats", type=int, default=50, help="timed frames per measurement")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    args = p.parse_args(argv)
    result = measure(args.data, args.repeats, args.threads)
    table = format_table(result["timing"]) + "\n\n" + format_table(result["ground_filters"])
    emit(result, table, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
