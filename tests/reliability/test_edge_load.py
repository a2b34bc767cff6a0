"""Load: the edge with 30+ vehicles in view, camera in real time.

A dense simulated highway is played as a live camera (simulated time follows the wall
clock; frames the pipeline is too slow for are skipped and counted). The detector and
keypoint network are stand-ins fed with the simulator's truth, so every vehicle in view
really goes through tracking, localisation, the ground filters, the pairwise safety stage
and the messages. The publisher is blocked for the whole run: publishing must never
stall the pipeline — the queue drops its oldest messages and counts them.
"""

from __future__ import annotations

import threading
import time

import pytest

from rsu.config import validate_config
from rsu.service import EdgeService
from rsu.sim_source import SimSource
from tests.rsu.test_pipeline import TruthDetector, TruthKeypoints, fixed_camera

pytestmark = pytest.mark.slow

DENSE = """
name: dense
description: six-lane highway at capacity, for the load test
duration: 40
camera: {f: 1000, height: 10, tilt_deg: 12, image_size: [1280, 720], lat: 48.137, lon: 11.575}
layout:
  kind: straight
  params: {lanes_per_direction: 3, length: 320, start: -30}
  origin: [5.0, 0.0]
traffic:
  flows:
    - {lanes: [N1, N2, N3], rate_vph: 3000, speed: [18, 26]}
    - {lanes: [S1, S2, S3], rate_vph: 3000, speed: [18, 26]}
render: {noise: 1.0}
"""


class FeedingSource:
    """Passes the simulator's frames on, handing each frame's truth to the stand-ins."""

    def __init__(self, source: SimSource, det: TruthDetector) -> None:
        self.src, self.det = source, det
        self.stats, self.name, self.fps = source.stats, source.name, source.fps
        self._on_event = None

    def __iter__(self):
        for frame in self.src:
            self.det.truth = frame.truth
            yield frame

    def close(self) -> None:
        self.src.close()


class BlockedPublisher:
    """A network that never returns until released."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.sent = 0

    def publish(self, message) -> None:
        self.gate.wait()
        self.sent += 1

    def close(self) -> None:
        self.gate.set()


def test_thirty_vehicles_in_view_real_time_with_a_blocked_publisher(tmp_path) -> None:
    scenario = tmp_path / "dense.yaml"
    scenario.write_text(DENSE)
    seconds = 8.0
    # the truth keypoints feed TruthKeypoints
    sim = SimSource(str(scenario), duration_s=seconds, start_s=25.0, realtime=True,
                    truth_keypoints=True)
    det = TruthDetector()
    cfg = validate_config({
        "zenoh": {"enabled": False},
        "storage": {"path": str(tmp_path / "edge.db"), "snapshot_every_s": 0},
        **fixed_camera(sim.sim.camera),
    }, "test")
    blocked = BlockedPublisher()
    in_view: list[int] = []
    objects: list[int] = []

    def on_result(res) -> None:
        in_view.append(sum(1 for u in res.frame.truth.users if u.box is not None))
        objects.append(len(res.objects.objects))

    t0 = time.monotonic()
    with EdgeService(cfg, source=FeedingSource(sim, det), detector=det,
                     keypoints=TruthKeypoints(det, 1.0), extra_publishers=[blocked],
                     on_result=on_result) as svc:
        processed = svc.run()
        wall = time.monotonic() - t0
        depth = svc.queue.depth
        sent_while_blocked = blocked.sent
        dropped = svc.queue.stats.dropped
        messages = svc.store.pending_count()  # every message also went to the store
        stage = dict(svc.pipeline.stage_ms)
        blocked.gate.set()
    total = int(seconds * sim.fps)
    fig = {"frames": total, "processed": processed, "skipped": sim.skipped,
           "fps": processed / wall, "vehicles_in_view": sum(in_view) / len(in_view),
           "objects_per_frame": sum(objects) / len(objects), "wall_s": wall,
           "queue_depth": depth, "queue_dropped": dropped,
           "stage_ms": {k: round(v, 2) for k, v in stage.items()}}
    print(f"\nedge under load: {fig}")
    assert fig["vehicles_in_view"] >= 30, fig
    assert fig["objects_per_frame"] >= 20, fig
    # Real time: the run lasts about as long as the camera did, whatever the pipeline's
    # speed, and every frame is either processed or counted as skipped.
    assert wall < seconds + 15.0, fig  # slack for start-up (simulator set-up is excluded)
    assert processed + sim.skipped == total, fig
    # The network was blocked the whole run and never held the pipeline up: messages
    # waited in the bounded queue (oldest shed and counted once it is full).
    assert sent_while_blocked <= 1, fig
    assert depth + dropped >= processed, fig
    assert depth <= 256, fig
    assert messages >= processed  # the store still has everything for the back-haul
