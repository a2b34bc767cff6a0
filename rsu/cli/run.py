"""``rsu run``: the edge service (DESIGN.md CLI contract)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the edge service on a camera, file or simulation")
    p.add_argument("--config", metavar="FILE.yaml", help="configuration file")
    p.add_argument("--source", metavar="URI",
                   help="video file, rtsp://..., usb:N or sim:<scenario> (overrides config)")
    p.add_argument("--detector", metavar="KIND[:MODEL]",
                   help="motion (default), fastestdet[:PATH] or yolo:PATH")
    p.add_argument("--out", metavar="DIR",
                   help="also write objects.jsonl, warnings.jsonl and calibration.json here")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    p.add_argument("--annotate", metavar="OUT.mp4", help="write an annotated video")
    p.add_argument("--rsu-id", help="this unit's id (overrides config)")
    p.add_argument("--no-zenoh", action="store_true", help="do not publish on Zenoh")
    p.add_argument("--no-keypoints", action="store_true", help="skip the keypoint network")
    p.add_argument("--json", action="store_true", help="print a JSON summary at the end")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rsu.cli.main import CliError, emit_json
    from rsu.config import apply_overrides, load_config
    from rsu.service import EdgeService

    if args.max_frames is not None and args.max_frames <= 0:
        raise CliError(f"--max-frames must be positive, got {args.max_frames}")
    cfg = apply_overrides(load_config(args.config), {
        "source.uri": args.source,
        "detector.spec": args.detector,
        "rsu_id": args.rsu_id,
        "zenoh.enabled": False if args.no_zenoh else None,
        "keypoints.enabled": False if args.no_keypoints else None,
    })
    with EdgeService(cfg, out=args.out, annotate=args.annotate) as svc:
        signal.signal(signal.SIGTERM, lambda *_: svc.stop())
        try:
            frames = svc.run(args.max_frames)
        except KeyboardInterrupt:
            svc.stop()
            frames = svc.frames
        p = svc.pipeline
        summary = {
            "frames": frames,
            "source": svc.source.name,
            "calibrated": bool(p and p.camera.calibrated),
            "calib_version": p.camera.version if p else 0,
            "camera": dict(p.camera.info) if p and p.camera.calibrated else None,
            "stage_ms": dict(p.stage_ms) if p else {},
            "latency_p99_ms": svc.latency_p99_ms(),
            "published": svc.queue.stats.published,
            "publish_dropped": svc.queue.stats.dropped,
        }
    if args.json:
        emit_json(json.loads(json.dumps(summary, default=float).replace("NaN", "null")))
    else:
        cam = summary["camera"]
        sys.stdout.write(
            f"{frames} frames from {summary['source']}; "
            + (f"camera v{summary['calib_version']}: f={cam.get('f_px', 0):.1f} px, "
               f"height={cam.get('camera_height_m', 0):.2f} m, "
               f"tilt={cam.get('tilt_deg', 0):.2f} deg\n" if cam else "not calibrated yet\n")
        )
    return 0
