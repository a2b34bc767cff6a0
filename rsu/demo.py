"""``rsu demo``: the whole stack on the built-in simulated intersection.

A back-office server (:class:`server.service.BackOffice`) starts in-process on loopback
ports; the edge service runs on ``sim:<scenario>`` in real time (frames it cannot keep up
with are skipped, as with a live camera), self-calibrates from zero, publishes on Zenoh
(the server subscribes) and back-hauls over HTTP; at the end the figures are scored
against the simulator's truth and the server is asked what it received.
"""

from __future__ import annotations

import json
import logging
import socket
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

from rsu.config import RsuConfig, fixed_calibration, validate_config
from rsu.evaluate import Scorer
from rsu.service import EdgeService
from rsu.sim_source import SimSource

log = logging.getLogger(__name__)

DEMO_TOKEN = "demo-write-token"


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=10) as resp:
        return json.loads(resp.read())


def run_demo(
    duration_s: float = 60.0,
    *,
    scenario: str = "intersection",
    seed: int = 0,
    workdir: str | Path | None = None,
    realtime: bool = True,
    keypoints: Any = None,
    detector: str | None = None,
    score_after_s: float = 0.0,
    true_camera: bool = False,
    report_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Run the demo and return its summary (see the module docstring).

    ``detector``: a ``KIND[:MODEL]`` spec, default ``motion``. The shipped simulator-trained
    ``centernet`` finds far more road users (stopped ones too) and more conflicts, but its
    looser boxes leave the self-calibration at f +1 to +4.4 % after 60 s (within 1 % after
    90 s), against −3 to +1 % with motion boxes (README), so it is not the default yet.

    ``score_after_s``: positions, speeds, identities and conflicts are scored from this
    simulated time on (the acceptance figures are "after 60 s of traffic"); the calibration
    error is the final camera's either way.

    ``true_camera``: the simulator's camera as a fixed calibration instead of the
    self-calibration (summary ``camera``: ``"true"``, else ``"self"``). The calibration
    errors are then zero by construction, and the remaining position, speed and conflict
    errors are the detector's, the tracker's, the keypoints' and the safety stage's alone:
    the run beside a self-calibrated one splits the error between the camera and the rest.

    ``report_dir``: also write the scorer's evidence there (:meth:`rsu.evaluate.Scorer.
    write_report`: every target conflict with why it was missed, every pair warning with
    its verdict, every matched object-frame against the truth); summary ``report_files``.
    """
    if detector is None:
        detector = "motion"
    from server.config import ServerConfig
    from server.service import BackOffice

    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="rsu-demo-")
        workdir = tmp.name
    work = Path(workdir)
    zport = _free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    server_cfg = ServerConfig.model_validate({
        "archive": {"path": str(work / "archive")},
        "udp": {"host": "127.0.0.1", "port": 0},
        "http": {"host": "127.0.0.1", "port": 0},
        "zenoh": {"enabled": True, "mode": "peer", "listen": [endpoint]},
        "auth": {"write_tokens": [DEMO_TOKEN]},
    })
    t_start = time.monotonic()
    # The truth's keypoint visibility tells the scorer which road users the camera could
    # see (a car wholly behind a bus is in the frame but not in sight): 2-6 ms a frame.
    source = SimSource(scenario, seed=seed, duration_s=duration_s, realtime=realtime,
                       truth_keypoints=True)
    with BackOffice(server_cfg) as office:
        http_port = office.start_http()
        base = f"http://127.0.0.1:{http_port}"
        cfg: RsuConfig = validate_config({
            "rsu_id": "demo-rsu",
            "source": {"uri": f"sim:{scenario}", "sim_seed": seed},
            "geo": {"lat": source.sim.scenario.camera.lat,
                    "lon": source.sim.scenario.camera.lon,
                    "azimuth_deg": source.sim.scenario.camera.azimuth_deg},
            "zenoh": {"enabled": True, "mode": "peer", "connect": [endpoint]},
            "storage": {"path": str(work / "edge.db")},
            "backhaul": {"url": base, "token": DEMO_TOKEN},
            "calibration": (fixed_calibration(source.sim.camera) if true_camera
                            else {"refine_every_s": 2.0}),
            "detector": {"spec": detector},
        }, "demo")
        scorer = Scorer(source.sim.camera, conflicts=list(source.sim.conflicts),
                        score_from_s=float(score_after_s), keep_rows=report_dir is not None)
        sent = {"objects": 0, "warnings": 0}

        def on_result(result: Any) -> None:
            scorer.add(result)
            sent["objects"] += len(result.objects.objects)
            if result.warnings is not None:
                sent["warnings"] += len(result.warnings.warnings)

        with EdgeService(cfg, source=source, keypoints=keypoints,
                         on_result=on_result) as svc:
            frames = svc.run()
            svc.queue.flush(5.0)
            if svc.backhaul is not None:
                svc.backhaul.flush(15.0)
            camera = svc.pipeline.camera.get()[0] if svc.pipeline else None
            version = svc.pipeline.camera.version if svc.pipeline else 0
            n_veh = (svc.pipeline.selfcal.calibrator.n_vehicles
                     if svc.pipeline and svc.pipeline.selfcal else 0)
            latency = svc.latency_p99_ms()
            stage_ms = dict(svc.pipeline.stage_ms) if svc.pipeline else {}
        span = (source.start_ts - 60.0, time.time() + 60.0)
        received = {
            "objects_sent": sent["objects"],
            "warnings_sent": sent["warnings"],
            "objects_received": count_records(base, "objects", "demo-rsu", span[0], span[1]),
            "warnings_received": count_records(base, "warnings", "demo-rsu", span[0], span[1]),
        }
        archive = _get(f"{base}/api/v1/archive?rsu_id=demo-rsu")
    summary = {
        "scenario": scenario,
        "detector": detector,
        "duration_s": duration_s,
        "score_after_s": float(score_after_s),
        "realtime": realtime,
        "camera": "true" if true_camera else "self",
        "wall_s": time.monotonic() - t_start,
        "frames_processed": frames,
        "frames_skipped": source.skipped,
        "calibrated": camera is not None,
        "calib_version": version,
        "calibration_vehicles": n_veh,
        **scorer.summary(camera),
        "latency_p99_ms": latency,
        "stage_ms": stage_ms,
        **received,
        "archive_files": _archive_files(archive),
        "archive_dir": str(work / "archive") if tmp is None else None,
    }
    if report_dir is not None:
        summary["report_files"] = [str(p) for p in scorer.write_report(report_dir)]
    if tmp is not None:
        tmp.cleanup()
    return summary


def count_records(base: str, table: str, rsu_id: str, start: float, end: float) -> int:
    """Rows of ``table`` (objects|warnings) the server holds for ``rsu_id``, paging the
    REST API (``X-Count`` / ``X-Next-Cursor``)."""
    total = 0
    cursor = None
    for _ in range(10_000):
        url = (f"{base}/api/v1/{table}?rsu_id={rsu_id}&start={start:.3f}&end={end:.3f}"
               "&limit=10000&format=csv")
        if cursor:
            url += f"&cursor={urllib.parse.quote(cursor)}"
        with urllib.request.urlopen(url, timeout=30) as resp:
            total += int(resp.headers.get("X-Count", "0"))
            cursor = resp.headers.get("X-Next-Cursor")
            resp.read()
        if not cursor:
            break
    return total


def _archive_files(archive: Any) -> list[str]:
    files = archive.get("files", archive) if isinstance(archive, dict) else archive
    out = []
    for f in files or []:
        out.append(f.get("path", f.get("name")) if isinstance(f, dict) else str(f))
    return out
