"""``rsu bench pipeline``: per-stage time and frame rate of the edge pipeline.

A simulated scene (default ``highway``, 1280×720) is first rendered to an MP4 file so that
both runs below decode real video: (1) decode + detector alone, (2) the whole pipeline
(preprocess, detector, tracker, keypoints, localisation, filters, safety, message
encoding and publishing to a local UDP socket) on the same file. Reported: fps of both,
their ratio (the issue's goal: pipeline within 1.5× of decode + detector), per-stage
milliseconds, vehicles in view, the frame→publish latency beyond inference (p99), and the
process's peak resident memory. A third run replays the clip at its frame rate, as a live
camera delivers it, for the latency a unit on the pole sees.

The pipeline runs with a fixed camera (the simulator's) so that every stage works from
the first frame, as it does on a calibrated unit.
"""

from __future__ import annotations

import argparse
import logging
import math
import resource
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from rsu.bench.report import emit, format_table

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pipeline", help="per-stage ms and fps of the edge pipeline")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.add_argument("--scenario", default="highway", help="simulated scene (default highway)")
    p.add_argument("--seconds", type=float, default=10.0, help="clip length, s (default 10)")
    p.add_argument("--detector", default="fastestdet", help="detector spec (default fastestdet)")
    p.add_argument("--video", help="use this video file instead of rendering one")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value of the pipeline run (YAML value), e.g. "
                   "--set detector.ahead=false; repeatable")
    p.set_defaults(func=cmd_bench)


def render_clip(scenario: str, seconds: float, out: Path, start: float = 20.0) -> tuple[Any, int]:
    """Render ``seconds`` of ``scenario`` (from ``start`` s, when traffic has filled the
    scene) to an MP4; returns the simulator's camera and the mean vehicles in view."""
    import cv2

    from rsu.sim.scenario import load_scenario
    from rsu.sim.simulation import Simulation

    sc = load_scenario(scenario)
    sc = sc.model_copy(update={"duration": min(sc.duration, start + seconds)})
    sim = Simulation(sc, seed=0)
    writer = cv2.VideoWriter(str(out), cv2.VideoWriter_fourcc(*"mp4v"), sim.fps, sim.size)
    in_view = []
    for _, img, truth in sim.frames(seconds, start=min(start, sc.duration - seconds)):
        writer.write(img)
        in_view.append(sum(1 for u in truth.users if u.box is not None))
    writer.release()
    return sim.camera, round(float(np.mean(in_view))) if in_view else 0


def _decode_detect(path: Path, spec: str) -> dict[str, float]:
    import cv2

    from rsu.detect import create_detector

    det = create_detector(spec)
    cap = cv2.VideoCapture(str(path))
    n, t_dec, t_det = 0, 0.0, 0.0
    done: list[float] = []
    while True:
        a = time.perf_counter()
        ok, img = cap.read()
        b = time.perf_counter()
        if not ok:
            break
        det.detect(img)
        t_dec += b - a
        t_det += time.perf_counter() - b
        n += 1
        done.append(time.perf_counter())
    return {"frames": n, "fps": _steady_fps(done), "decode_ms": 1e3 * t_dec / n,
            "detect_ms": 1e3 * t_det / n}


def _steady_fps(done: list[float]) -> float:
    """Frames per second between the first and the last frame's completion: the steady
    rate, without model loading and the first inference's warm-up (both runs alike)."""
    if len(done) < 2 or done[-1] <= done[0]:
        return math.nan
    return (len(done) - 1) / (done[-1] - done[0])


def _overrides(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["detector.ahead=false", ...]`` → ``{"detector": {"ahead": False}}``."""
    import yaml

    from rsu.errors import InputError

    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not sep or not dot or not section or not name:
            raise InputError(f"--set {item!r}: expected SECTION.KEY=VALUE")
        out.setdefault(section, {})[name] = yaml.safe_load(value)
    return out


def _pipeline(path: Path, spec: str, camera: Any,
              overrides: dict[str, dict[str, Any]] | None = None,
              realtime: bool = False) -> dict[str, Any]:
    from rsu.config import fixed_calibration, validate_config
    from rsu.service import EdgeService
    from rsu.sources import FileSource

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    with tempfile.TemporaryDirectory(prefix="rsu-bench-") as tmp:
        doc: dict[str, Any] = {
            "detector": {"spec": spec},
            "calibration": fixed_calibration(camera),
            "zenoh": {"enabled": False},
            "udp": {"targets": [{"host": "127.0.0.1", "port": rx.getsockname()[1]}]},
            "storage": {"path": str(Path(tmp) / "edge.db"), "snapshot_every_s": 0},
        }
        for section, values in (overrides or {}).items():
            doc.setdefault(section, {}).update(values)
        cfg = validate_config(doc, "bench")
        counts = {"objects": 0, "keypoint_vehicles": 0}
        done: list[float] = []

        def count(res: Any) -> None:
            counts["objects"] += len(res.objects.objects)
            counts["keypoint_vehicles"] += 0 if res.keypoints is None else len(res.keypoints)
            done.append(time.perf_counter())

        with EdgeService(cfg, source=FileSource(path, realtime=realtime),
                         on_result=count) as svc:
            n = svc.run()
            stage = dict(svc.pipeline.stage_ms)
            svc.queue.flush(5.0)
            # Per frame: capture → the frame's last message handed to every publisher
            # (the publish queue's wait and the UDP send included), and the same less the
            # frame's detector and keypoint inference.
            lat, beyond = svc.latency_samples()
    rx.close()
    return {
        "frames": n,
        "fps": _steady_fps(done),
        "objects_per_frame": counts["objects"] / max(n, 1),
        "keypoint_vehicles_per_frame": counts["keypoint_vehicles"] / max(n, 1),
        "stage_ms": stage,
        "latency_p99_ms": float(np.percentile(lat, 99)),
        "latency_beyond_inference_p99_ms": float(np.percentile(beyond, 99)),
    }


def run_bench(scenario: str, seconds: float, spec: str, video: str | None,
              overrides: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="rsu-bench-clip-") as tmp:
        if video:
            path = Path(video)
            from rsu.sim.scenario import load_scenario

            camera = load_scenario(scenario).camera.camera()
            vehicles = None
        else:
            path = Path(tmp) / "clip.mp4"
            camera, vehicles = render_clip(scenario, seconds, path)
        base = _decode_detect(path, spec)
        full = _pipeline(path, spec, camera, overrides)
        # Paced at the clip's frame rate, as a live camera delivers frames: the latency a
        # unit on the pole sees (the run above is saturated: each frame also waits for the
        # previous one).
        live = _pipeline(path, spec, camera, overrides, realtime=True)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {
        "scenario": scenario,
        "detector": spec,
        "overrides": overrides or {},
        "image_size": list(camera.image_size or ()),
        "vehicles_in_view_mean": vehicles,
        "decode_detect": base,
        "pipeline": full,
        "paced": {k: live[k] for k in ("frames", "fps", "latency_p99_ms",
                                       "latency_beyond_inference_p99_ms")},
        "ratio_pipeline_to_decode_detect": base["fps"] / full["fps"],
        "peak_rss_mb": rss_mb,
    }


def cmd_bench(args: argparse.Namespace) -> int:
    res = run_bench(args.scenario, args.seconds, args.detector, args.video,
                    _overrides(args.set))
    rows = [{"stage": k, "ms": v} for k, v in res["pipeline"]["stage_ms"].items()]
    table = "\n".join([
        f"scene {res['scenario']} {res['image_size']}, detector {res['detector']}, "
        f"~{res['vehicles_in_view_mean']} vehicles in view, "
        f"{res['pipeline']['objects_per_frame']:.1f} tracked objects and "
        f"{res['pipeline']['keypoint_vehicles_per_frame']:.1f} keypoint crops per frame",
        f"decode+detect: {res['decode_detect']['fps']:.1f} fps; "
        f"pipeline: {res['pipeline']['fps']:.1f} fps; "
        f"ratio {res['ratio_pipeline_to_decode_detect']:.2f}",
        f"latency p99 {res['pipeline']['latency_p99_ms']:.1f} ms "
        f"(beyond inference {res['pipeline']['latency_beyond_inference_p99_ms']:.1f} ms); "
        f"paced at the clip's rate: {res['paced']['latency_p99_ms']:.1f} ms "
        f"({res['paced']['latency_beyond_inference_p99_ms']:.1f} ms); "
        f"peak RSS {res['peak_rss_mb']:.0f} MB",
        format_table(rows, ["stage", "ms"]),
    ])
    emit(res, table, args.json)
    return 0
