"""``rsu detector frames|train|eval``: the shipped CenterNet road-user detector.

- ``frames --clips N --seed S --out FILE.npz`` renders randomised simulator clips into a
  frame set (:mod:`rsu.detect.simframes`);
- ``train --frames FILE.npz [...] --out DIR`` trains (torch needed) and exports
  ``DIR/detector.onnx`` (:mod:`rsu.detect.centernet_train`);
- ``eval --frames FILE.npz [--model PATH]`` prints recall, precision and AP@0.5 per class.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from rsu.errors import InputError

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("detector", help="learned road-user detector: frames, train, eval")
    d_sub = parser.add_subparsers(dest="detector_action", metavar="ACTION")
    d_sub.required = True

    p = d_sub.add_parser("frames", help="render randomised simulator frames with true boxes")
    p.add_argument("--clips", type=int, required=True, help="number of clips")
    p.add_argument("--first-clip", type=int, default=0, help="index of the first clip")
    p.add_argument("--frames-per-clip", type=int, default=24)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, required=True, help="frame-set .npz to write")
    p.add_argument("--canonical", action="store_true",
                   help="the built-in scenarios unchanged (traffic seed = clip // 9): test set")
    p.set_defaults(func=_frames)

    p = d_sub.add_parser("train", help="train the CenterNet and export ONNX (needs torch)")
    p.add_argument("--frames", type=Path, action="append", required=True,
                   help="frame-set .npz (repeatable)")
    p.add_argument("--val", type=Path, default=None, help="validation frame set")
    p.add_argument("--out", type=Path, required=True, help="run folder (resumable)")
    p.add_argument("--steps", type=int, default=2400)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--crop", type=int, nargs=2, default=(320, 320), metavar=("W", "H"),
                   help="training crop of the 576x320 frames (default 320 320)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--max-minutes", type=float, default=None)
    p.add_argument("--giou-weight", type=float, default=0.0,
                   help="weight of the dense GIoU box loss (0: L1 at the centre only)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_train)

    p = d_sub.add_parser("eval", help="recall / precision / AP@0.5 on a frame set")
    p.add_argument("--frames", type=Path, required=True)
    p.add_argument("--model", type=Path, default=None, help="ONNX (default: shipped)")
    p.add_argument("--score", type=float, default=0.3,
                   help="score threshold for recall/precision (AP uses every box above it)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_eval)


def _load(paths: list[Path]):  # -> FrameSet
    from rsu.detect.simframes import FrameSet

    sets = []
    for p in paths:
        if not p.is_file():
            raise InputError(f"frame set {p} not found")
        sets.append(FrameSet.load(p))
    return FrameSet([j for s in sets for j in s.jpeg], [t for s in sets for t in s.targets],
                    [n for s in sets for n in s.scenario])


def _frames(args: argparse.Namespace) -> int:
    from rsu.detect.simframes import generate_frames

    fs = generate_frames(args.clips, args.seed, first_clip=args.first_clip,
                         frames_per_clip=args.frames_per_clip, progress=True,
                         randomise=not args.canonical)
    fs.save(args.out)
    log.info("wrote %d frames to %s", len(fs), args.out)
    return 0


def _table(val: dict) -> str:
    from rsu.bench.report import format_table

    rows = [{"class": k, **v} for k, v in val.items()]
    return format_table(rows, ["class", "targets", "recall", "precision", "ap50"])


def _train(args: argparse.Namespace) -> int:
    try:
        from rsu.detect.centernet_train import DetTrainConfig, train_detector
    except ImportError as exc:
        raise InputError(f"training needs torch (pip install -e '.[train]'): {exc}") from exc
    from rsu.bench.report import emit

    cfg = DetTrainConfig(steps=args.steps, batch=args.batch, lr=args.lr, threads=args.threads,
                         max_minutes=args.max_minutes, crop=tuple(args.crop),
                         giou_weight=args.giou_weight)
    val = _load([args.val]) if args.val else None
    summary = train_detector(_load(args.frames), args.out, cfg, val=val)
    emit(summary, _table(summary["val"]) if "val" in summary else "trained", args.json)
    return 0


def _eval(args: argparse.Namespace) -> int:
    from rsu.bench.report import emit
    from rsu.detect.centernet import CenterNetDetector, score_frames

    res = score_frames(CenterNetDetector(args.model, score_threshold=args.score),
                       _load([args.frames]))
    emit(res, _table(res), args.json)
    return 0
