"""``rsu simulate``: rendered scenarios with ground truth, previews, and training crops.

- ``rsu simulate --list`` — the built-in scenarios.
- ``rsu simulate SCENARIO --duration 30 --out DIR [--seed S]`` — DIR/video.mp4 (mp4v),
  DIR/truth.jsonl (one frame per line) and DIR/scenario.json (camera, conflicts).
- ``rsu simulate SCENARIO --preview out.png [--at T]`` — one frame with boxes and
  keypoints drawn.
- ``rsu simulate crops --n 50000 --out DIR [--seed S] [--size 96] [--workers W]`` —
  keypoint training crops: DIR/images/%06d.jpg and DIR/labels.jsonl.
- ``rsu simulate scene-crops --clips N --out DIR [--seed S] [--first-clip K]
  [--frames-per-clip F] [--workers W]`` — keypoint training crops cut from full rendered
  scenes on the CenterNet detector's boxes (same files, plus DIR/meta.json).

SCENARIO is a built-in name or a path to a YAML scenario file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rsu.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="render a simulated scenario with ground truth, or keypoint training crops",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenario", nargs="?", help="scenario name or YAML file, or 'crops'")
    p.add_argument("--list", action="store_true", help="list the built-in scenarios")
    p.add_argument("--duration", type=float, default=None, help="seconds to render")
    p.add_argument("--out", type=Path, default=None, help="output directory")
    p.add_argument("--preview", type=Path, default=None, help="write one annotated frame")
    p.add_argument("--at", type=float, default=None, help="preview time, s (default: middle)")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--n", type=int, default=1000, help="crops: number of samples")
    p.add_argument("--size", type=int, default=96, help="crops: side in px")
    p.add_argument("--workers", type=int, default=1,
                   help="crops: parallel processes (output is the same for any number)")
    p.add_argument("--clips", type=int, default=None, help="scene-crops: number of clips")
    p.add_argument("--first-clip", type=int, default=0, help="scene-crops: first clip index")
    p.add_argument("--frames-per-clip", type=int, default=6,
                   help="scene-crops: frames rendered per clip")
    p.add_argument("--json", action="store_true", help="print a JSON summary")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.list:
        return _list(args)
    if args.scenario is None:
        raise InputError("simulate: give a SCENARIO (see --list) or 'crops'")
    if args.scenario == "crops":
        return _crops(args)
    if args.scenario == "scene-crops":
        return _scene_crops(args)
    if args.preview is None and args.out is None:
        raise InputError("simulate: give --out DIR to render, or --preview FILE.png")
    return _scenario(args)


def _list(args: argparse.Namespace) -> int:
    from rsu.cli.main import emit_json
    from rsu.sim.scenario import builtin_scenarios, load_scenario

    rows = []
    for name in builtin_scenarios():
        sc = load_scenario(name)
        rows.append({"name": name, "layout": sc.layout.kind, "duration_s": sc.duration,
                     "description": sc.description})
    if args.json:
        emit_json(rows)
    else:
        for r in rows:
            line = f"{r['name']:<22} {r['layout']:<13} {r['duration_s']:>5.0f} s"
            print(f"{line}  {r['description']}")
    return 0


def _crops(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rsu.cli.main import emit_json
    from rsu.sim.crops import write_crops

    if args.out is None:
        raise InputError("simulate crops: --out DIR is required")
    if args.n < 1:
        raise InputError(f"--n: must be >= 1, got {args.n}")
    with tqdm(total=args.n, unit="crop", file=sys.stderr) as bar:
        labels = write_crops(args.n, args.out, seed=args.seed, size=args.size,
                             progress=bar.update, workers=args.workers)
    if args.json:
        emit_json({"n": args.n, "labels": str(labels), "size": args.size, "seed": args.seed})
    else:
        print(f"wrote {args.n} crops to {args.out} ({labels.name})")
    return 0


def _scene_crops(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from rsu.cli.main import emit_json
    from rsu.sim.scene_crops import write_scene_crops

    if args.out is None:
        raise InputError("simulate scene-crops: --out DIR is required")
    if args.clips is None or args.clips < 1:
        raise InputError(f"--clips: give a number >= 1, got {args.clips}")
    with tqdm(total=args.clips, unit="clip", file=sys.stderr) as bar:
        labels = write_scene_crops(args.clips, args.out, seed=args.seed,
                                   first_clip=args.first_clip,
                                   frames_per_clip=args.frames_per_clip,
                                   workers=args.workers, progress=bar.update)
    meta = json.loads((args.out / "meta.json").read_text())
    counts = meta["counts"]
    if args.json:
        emit_json({"labels": str(labels), **meta})
    else:
        print(f"wrote {counts['crops']} crops from {counts['frames']} frames of {args.clips} "
              f"clips to {args.out} ({counts['detections']} vehicle detections, "
              f"{counts['matched']} matched)")
    return 0


def _scenario(args: argparse.Namespace) -> int:
    import cv2

    from rsu.cli.main import emit_json
    from rsu.sim.scenario import load_scenario
    from rsu.sim.simulation import Simulation, draw_truth

    scenario = load_scenario(args.scenario)
    sim = Simulation(scenario, seed=args.seed)
    summary: dict[str, object] = {"scenario": scenario.name}
    if args.preview is not None:
        t = args.at if args.at is not None else min(scenario.duration, 30.0) / 2
        image, truth = sim.render_at(t)
        args.preview.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.preview), draw_truth(image, truth)):
            raise InputError(f"--preview: cannot write {args.preview}")
        summary["preview"] = str(args.preview)
    if args.out is not None:
        duration = args.duration if args.duration is not None else scenario.duration
        info = sim.write(args.out, duration=duration)
        summary.update(info)
    if args.json:
        emit_json(summary)
    else:
        print(json.dumps(summary, indent=2))
    return 0
