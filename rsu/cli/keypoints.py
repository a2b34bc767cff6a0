"""``rsu keypoints predict|train|eval``: the 12-keypoint model from the command line.

- ``predict --image IMG --box x1 y1 x2 y2 [--box ...] [--json]`` prints
  ``[{"box", "class", "keypoints": [[u, v, score] x12]}]`` in full-image pixels (contract);
- ``train --data SPEC ... --out DIR`` trains (torch needed) and exports the ONNX model;
- ``eval DATA`` prints PCK at alpha 0.05/0.1/0.15 split by the number of not-visible
  keypoints and writes the PCK curve as a PNG.

DATA / SPEC: ``sim:N[:SEED]``, a folder written by ``rsu simulate crops``, or
``coco:FILE.json[:LAYOUT[:IMAGE_ROOT]]`` (LAYOUT: rsu, pascal3d, carfusion).
"""

from __future__ import annotations

import argparse
import functools
import logging
from collections.abc import Callable
from pathlib import Path

from rsu.errors import InputError, ModelError

log = logging.getLogger(__name__)


def _map_errors(func: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Turn the keypoint package's own errors into the rsu errors the CLI reports."""

    @functools.wraps(func)
    def wrapper(args: argparse.Namespace) -> int:
        from keypoints import errors

        try:
            return func(args)
        except errors.ModelError as exc:
            raise ModelError(str(exc)) from exc
        except errors.KeypointError as exc:
            raise InputError(str(exc)) from exc

    return wrapper


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("keypoints", help="12-keypoint model: predict, train, eval")
    kp_sub = parser.add_subparsers(dest="keypoints", metavar="ACTION")
    kp_sub.required = True

    p = kp_sub.add_parser("predict", help="keypoints of the vehicles in the given boxes")
    p.add_argument("--image", required=True, type=Path, help="image file (any OpenCV format)")
    p.add_argument(
        "--box",
        nargs=4,
        type=float,
        action="append",
        required=True,
        metavar=("X1", "Y1", "X2", "Y2"),
        help="vehicle box in pixels (repeatable)",
    )
    p.add_argument("--model", type=Path, default=None, help="ONNX model (default: shipped)")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.set_defaults(func=_map_errors(cmd_predict))

    t = kp_sub.add_parser("train", help="train hourglass + graph network (needs torch)")
    t.add_argument("--data", action="append", default=None, help="training data (repeatable)")
    t.add_argument("--val-data", action="append", default=None, help="validation data")
    t.add_argument("--out", type=Path, default=Path("runs/keypoints"), help="run folder")
    t.add_argument("--epochs", type=int, default=8)
    t.add_argument("--gnn-epochs", type=int, default=40)
    t.add_argument("--batch", type=int, default=32)
    t.add_argument("--lr", type=float, default=2e-3)
    t.add_argument("--input-size", type=int, choices=(64, 96), default=64)
    t.add_argument("--stacks", type=int, choices=(1, 2), default=1)
    t.add_argument("--channels", type=int, default=64)
    t.add_argument("--order", type=int, default=3, help="hourglass depth (max-pool steps)")
    t.add_argument("--stem-stride", type=int, choices=(2, 4), default=4, help="input/heat-map")
    t.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    t.add_argument("--max-minutes", type=float, default=None, help="stage-1 time budget")
    t.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    t.add_argument("--init", type=Path, default=None, metavar="MODEL",
                   help="fine-tune: start both networks from a model.pt or an exported "
                   ".onnx keypoint model (e.g. the shipped one) instead of random weights")
    t.add_argument("--gnn-lr", type=float, default=1e-3,
                   help="peak learning rate of the graph network (lower for a fine-tune)")
    t.add_argument(
        "--export", type=Path, default=None, help="ONNX path (default OUT/keypoints.onnx)"
    )
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=_map_errors(cmd_train))

    x = kp_sub.add_parser("export", help="ONNX from a trained OUT/model.pt (needs torch)")
    x.add_argument("checkpoint", type=Path, help="model.pt written by train")
    x.add_argument("--out", type=Path, required=True, help="ONNX file to write")
    x.add_argument("--flip-test", action="store_true",
                   help="build horizontal-flip test-time augmentation into the graph")
    x.add_argument("--parity", type=int, default=64, metavar="N",
                   help="check torch/onnxruntime parity on N validation-like crops (0: skip)")
    x.set_defaults(func=_map_errors(cmd_export))

    e = kp_sub.add_parser("eval", help="PCK of the model on labelled crops")
    e.add_argument("data", help="sim:N[:SEED], a crops folder or coco:FILE.json[:LAYOUT]")
    e.add_argument("--model", type=Path, default=None, help="ONNX model (default: shipped)")
    e.add_argument("--plot", type=Path, default=Path("pck_curve.png"), help="curve PNG")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_map_errors(cmd_eval))

    o = kp_sub.add_parser("overlay", help="draw predicted keypoints on video frames (PNG)")
    o.add_argument("video", type=Path, help="video file")
    o.add_argument("--frames", type=int, nargs="+", default=[0, 100, 200, 300])
    o.add_argument("--detector", default="fastestdet", help="detector KIND[:MODEL] for boxes")
    o.add_argument("--min-box", type=float, default=16.0, help="skip smaller boxes, px")
    o.add_argument("--scale", type=int, default=4, help="upscale factor of the drawing")
    o.add_argument("--model", type=Path, default=None, help="ONNX model (default: shipped)")
    o.add_argument("--out", type=Path, default=Path("keypoints_overlay.png"))
    o.set_defaults(func=_map_errors(cmd_overlay))


def cmd_predict(args: argparse.Namespace) -> int:
    import cv2

    from keypoints.infer import KeypointPredictor
    from rsu.cli.main import emit_json

    image = cv2.imread(str(args.image), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"cannot read image {args.image}")
    kps = KeypointPredictor(args.model).predict(image, args.box)
    doc = kps.to_json()
    if args.json:
        emit_json(doc)
    else:
        from keypoints.schema import KEYPOINT_NAMES

        for i, v in enumerate(doc):
            print(f"vehicle {i}: {v['class']} ({v['class_score']:.2f}) box {v['box']}")
            for name, (u, w, s) in zip(KEYPOINT_NAMES, v["keypoints"], strict=True):
                print(f"  {name:>24} {u:8.1f} {w:8.1f}  score {s:.2f}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    try:
        from keypoints.export import export_onnx, parity
        from keypoints.train import load_trained
    except ImportError as exc:
        raise InputError(f"export needs torch and onnx ({exc})") from exc
    if not args.checkpoint.is_file():
        raise InputError(f"checkpoint {args.checkpoint} not found")
    hg, graph, _ = load_trained(args.checkpoint)
    path = export_onnx(hg, graph, args.out, flip_test=args.flip_test)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB, flip test "
          f"{'on' if args.flip_test else 'off'})")
    if args.parity > 0:
        import numpy as np

        from rsu.sim.crops import iter_crops

        size = hg.config.input_size
        import cv2

        imgs = np.stack([cv2.resize(c.image, (size, size), interpolation=cv2.INTER_AREA)
                         for c in iter_crops(args.parity, seed=1000003, size=96)])
        diff = parity(hg, graph, path, imgs, flip_test=args.flip_test)
        print("max |torch - onnxruntime|: " + ", ".join(f"{k} {v:.2e}"
                                                        for k, v in diff.items()))
    return 0


def _init_checkpoint(model: Path, out: Path, size: int) -> Path:
    """``model`` as a model.pt: an exported .onnx is rebuilt into OUT/init.pt first."""
    if not model.is_file():
        raise InputError(f"--init: {model} not found")
    if model.suffix != ".onnx":
        return model
    import cv2
    import numpy as np

    from keypoints.export import parity
    from keypoints.onnx_import import import_onnx, save_checkpoint
    from rsu.sim.crops import iter_crops

    # batch-norm statistics and the parity check on validation-like crops (seed 1000003)
    imgs = np.stack([cv2.resize(c.image, (size, size), interpolation=cv2.INTER_AREA)
                     for c in iter_crops(256, seed=1000003, size=96)])
    hg, graph, flip = import_onnx(model, imgs)
    diff = parity(hg, graph, model, imgs[:64], flip_test=flip)
    if diff["xy"] > 1e-2:
        raise InputError(f"--init: {model} imported with keypoints {diff['xy']:.3g} px off "
                         "onnxruntime's; refusing to fine-tune from it")
    print(f"imported {model} (keypoints within {diff['xy']:.1e} px of onnxruntime)")
    return save_checkpoint(hg, graph, out / "init.pt", str(model))


def cmd_train(args: argparse.Namespace) -> int:
    try:
        from keypoints.export import export_onnx
        from keypoints.hourglass import HourglassConfig
        from keypoints.train import TrainConfig, load_trained, train
    except ImportError as exc:
        raise InputError(
            f"training needs torch ({exc}); install it with "
            "`pip install -c constraints.txt torch==2.13.0 onnx`"
        ) from exc
    from rsu.cli.main import emit_json

    cfg = TrainConfig(
        out=str(args.out),
        epochs=args.epochs,
        gnn_epochs=args.gnn_epochs,
        batch=args.batch,
        lr=args.lr,
        threads=args.threads,
        max_minutes=args.max_minutes,
        gnn_lr=args.gnn_lr,
        init=str(_init_checkpoint(args.init, args.out, args.input_size)) if args.init else None,
        hourglass=HourglassConfig(
            input_size=args.input_size,
            channels=args.channels,
            stacks=args.stacks,
            order=args.order,
            stem_stride=args.stem_stride,
        ),
    )
    if args.data:
        cfg.data = list(args.data)
    if args.val_data:
        cfg.val_data = list(args.val_data)
    summary = train(cfg, resume=args.resume, progress=not args.json)
    hg, graph, _ = load_trained(args.out / "model.pt")
    onnx_path = export_onnx(hg, graph, args.export or args.out / "keypoints.onnx")
    result = {
        "model": str(onnx_path),
        "val_hourglass_pck@0.1": {
            k: summary["val_hourglass"][k]["0.1"] for k in ("visible", "occluded")
        },
        "val_graph_pck@0.1": {k: summary["val_graph"][k]["0.1"] for k in ("visible", "occluded")},
        "class_accuracy": summary["val_hourglass"]["class_accuracy"],
        "minutes": summary["minutes"],
    }
    if args.json:
        emit_json(result)
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from keypoints.data import load_source
    from keypoints.eval import evaluate, format_report, plot_curve
    from keypoints.infer import KeypointPredictor
    from rsu.cli.main import emit_json

    predictor = KeypointPredictor(args.model)
    crops = load_source(args.data)
    res = evaluate(predictor, crops)
    plot_curve(res["curve"], args.plot, title=f"PCK vs alpha, {args.data}")
    if args.json:
        res = dict(res, curve={k: [float(x) for x in v] for k, v in res["curve"].items()})
        res["plot"] = str(args.plot)
        emit_json(_nan_to_none(res))
        return 0
    print(f"{len(crops)} vehicles from {args.data}; model {predictor.path}")
    print("\ngraph network (final keypoints)")
    print(format_report(res["graph"]))
    print("\nhourglass only")
    print(format_report(res["hourglass"]))
    print(
        f"\nclass accuracy {res['class_accuracy']:.3f}, "
        f"visibility accuracy {res['visibility_accuracy']:.3f}; curve -> {args.plot}"
    )
    return 0


def cmd_overlay(args: argparse.Namespace) -> int:
    """Detector boxes -> keypoints on chosen frames, tiled into one PNG (no labels needed)."""
    import cv2
    import numpy as np

    from keypoints.infer import KeypointPredictor
    from rsu.detect.base import create_detector

    predictor = KeypointPredictor(args.model)
    detector = create_detector(args.detector)
    cap = cv2.VideoCapture(str(args.video))
    if not cap.isOpened():
        raise InputError(f"cannot open video {args.video}")
    tiles, wanted, index, n_vehicles = [], set(args.frames), 0, 0
    try:
        while wanted:
            ok, frame = cap.read()
            if not ok:
                break
            if index in wanted:
                wanted.discard(index)
                det = detector.detect(frame)
                boxes = np.asarray(det.xyxy, np.float32)
                big = (boxes[:, 2] - boxes[:, 0] >= args.min_box) | (
                    boxes[:, 3] - boxes[:, 1] >= args.min_box
                )
                kps = predictor.predict(frame, boxes[big])
                n_vehicles += len(kps)
                tiles += _vehicle_tiles(frame, kps, index, args.scale)
            index += 1
    finally:
        cap.release()
    if not tiles:
        raise InputError(f"no vehicles found on frames {args.frames} of {args.video}")
    cols = min(4, len(tiles))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i : i + cols]) for i in range(0, len(tiles), cols)]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), np.vstack(rows))
    print(f"{n_vehicles} vehicles on {len(args.frames)} frames -> {args.out}")
    return 0


def _vehicle_tiles(frame, kps, index: int, scale: int, side: int = 200) -> list:
    """One zoomed tile per vehicle: the frame drawn at ``scale`` around the box."""
    import cv2
    import numpy as np

    from keypoints.draw import draw_keypoints

    drawn = draw_keypoints(frame, kps, scale=scale)
    h, w = drawn.shape[:2]
    tiles = []
    for n in range(len(kps)):
        b = kps.box[n] * scale
        c = (b[:2] + b[2:]) / 2
        half = 0.7 * max(b[2] - b[0], b[3] - b[1])
        x1, y1 = (int(max(0, v)) for v in c - half)
        x2, y2 = int(min(w, c[0] + half)), int(min(h, c[1] + half))
        tile = cv2.resize(drawn[y1:y2, x1:x2], (side, side), interpolation=cv2.INTER_AREA)
        cv2.putText(
            tile,
            f"frame {index}",
            (4, side - 6),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
        tiles.append(np.ascontiguousarray(tile))
    return tiles


def _nan_to_none(doc: object) -> object:
    if isinstance(doc, float):
        return None if doc != doc else doc
    if isinstance(doc, dict):
        return {k: _nan_to_none(v) for k, v in doc.items()}
    if isinstance(doc, list):
        return [_nan_to_none(v) for v in doc]
    return doc
