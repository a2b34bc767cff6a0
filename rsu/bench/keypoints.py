"""``rsu bench keypoints``: milliseconds per vehicle (batched) and model size.

Times :meth:`keypoints.infer.KeypointPredictor.predict` end to end (crop extraction,
onnxruntime, mapping back to the frame) on a synthetic 640x480 frame with N vehicle boxes,
for several N, with the given number of onnxruntime threads.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from rsu.bench.report import emit, format_table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keypoints", help="keypoint model: ms per vehicle batched, model size")
    p.add_argument("--model", type=Path, default=None, help="ONNX model (default: shipped)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8, 16, 32], help="vehicles")
    p.add_argument("--repeats", type=int, default=20, help="timed calls per batch size")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from keypoints import errors
    from keypoints.infer import KeypointPredictor
    from rsu.errors import ModelError

    try:
        pred = KeypointPredictor(args.model, threads=args.threads)
    except errors.ModelError as exc:
        raise ModelError(str(exc)) from exc
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    rows = []
    for n in args.batches:
        x1 = rng.uniform(0, 560, n)
        y1 = rng.uniform(0, 400, n)
        w = rng.uniform(24, 80, n)
        boxes = np.stack([x1, y1, x1 + w, y1 + w * rng.uniform(0.5, 1.0, n)], 1)
        pred.predict(frame, boxes)  # warm-up
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            pred.predict(frame, boxes)
            times.append(time.perf_counter() - t0)
        ms = 1000 * float(np.median(times))
        rows.append({"vehicles": n, "ms_per_frame": ms, "ms_per_vehicle": ms / n})
    size_mb = pred.path.stat().st_size / 1e6
    result = {
        "model": str(pred.path),
        "model_mb": size_mb,
        "input_size": pred.input_size,
        "threads": args.threads,
        "rows": rows,
        "ms_per_vehicle_batched": min(r["ms_per_vehicle"] for r in rows),
    }
    table = format_table(rows, ["vehicles", "ms_per_frame", "ms_per_vehicle"])
    table += f"\nmodel {pred.path.name}: {size_mb:.2f} MB, input {pred.input_size} px, "
    table += f"{args.threads} threads"
    emit(result, table, args.json)
    return 0
