"""The edge service end to end on a small synthetic clip: outputs, persistence, metrics."""

from __future__ import annotations

import json
import math
import time
import urllib.request

import cv2
import numpy as np
import pytest

from calibration.camera import Camera
from rsu.config import validate_config
from rsu.service import EdgeService, read_key
from rsu.sources import FileSource

CAM = Camera.from_pose(400.0, 8.0, math.radians(20), cx=160, cy=120, image_size=(320, 240))


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """Two grey boxes driving down a textured road, 3 s at 20 fps."""
    path = tmp_path_factory.mktemp("clip") / "clip.avi"
    rng = np.random.default_rng(0)
    road = rng.integers(80, 120, (240, 320, 3), dtype=np.uint8)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (320, 240))
    for i in range(60):
        img = road.copy()
        for lane, speed in ((90, 2.0), (200, -1.5)):
            y = int(60 + speed * i) % 200
            cv2.rectangle(img, (lane, y), (lane + 30, y + 22), (230, 230, 230), -1)
        w.write(img)
    w.release()
    return path


def config(tmp_path, **extra):
    pose = CAM.pose()
    doc = {
        "zenoh": {"enabled": False},
        "keypoints": {"enabled": False},
        "storage": {"path": str(tmp_path / "edge.db"), "snapshot_every_s": 1.0},
        "calibration": {"mode": "fixed", "fixed": {
            "f_px": CAM.f, "height_m": pose.height, "tilt_deg": math.degrees(pose.tilt)}},
        "metrics": {"port": 0},
    }
    doc.update(extra)
    return validate_config(doc, "test")


def test_run_writes_outputs_and_serves_metrics(tmp_path, clip) -> None:
    out = tmp_path / "out"
    with EdgeService(config(tmp_path), source=FileSource(clip, start_ts=1.8e9), out=out) as svc:
        n = svc.run()
        port = svc.metrics_server.port
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
            metrics = r.read().decode()
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
            health = json.loads(r.read())
        pending = svc.store.pending_count()
        snaps = svc.store.snapshots_between(0, 2e9)
    assert n == 60
    assert "rsu_frames_total 60" in metrics and 'rsu_stage_ms{stage="detect"}' in metrics
    assert health["ok"] is True and health["calibrated"] is True
    lines = (out / "objects.jsonl").read_text().splitlines()
    assert len(lines) == 60
    located = [o for ln in lines for o in json.loads(ln)["objects"] if "x_m" in o]
    assert located, "the fixed camera should place the moving boxes on the ground"
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["f_px"] == pytest.approx(400.0) and cal["source"] == "fixed"
    # every published message is in the store for the back-haul (no server configured)
    assert pending >= 60 + 1
    assert len(snaps) == 3  # one per second of video


def test_restart_resumes_the_persisted_camera(tmp_path, clip) -> None:
    from rsu.store import EdgeStore

    with EdgeStore(tmp_path / "edge.db") as st:
        st.set_value("calibration", json.dumps({
            "camera": CAM.to_dict(), "calib_version": 4, "info": {"n_vehicles": 60}}).encode())
    cfg = config(tmp_path, calibration={"mode": "self"})
    with EdgeService(cfg, source=FileSource(clip, start_ts=1.8e9)) as svc:
        svc.run(max_frames=5)
        cam, version = svc.pipeline.camera.get()
        first = svc._latest_objects
    assert version == 4 and svc.pipeline.camera.source == "persisted"
    np.testing.assert_allclose(cam.R, CAM.R)
    assert first.calibrated is True and first.calib_version == 4


def test_a_persisted_camera_for_another_frame_size_is_not_resumed(tmp_path, clip,
                                                                  caplog) -> None:
    from rsu.store import EdgeStore

    other = Camera.from_pose(900.0, 12.0, math.radians(20.0), cx=640, cy=360,
                             image_size=(1280, 720))
    with EdgeStore(tmp_path / "edge.db") as st:
        st.set_value("calibration", json.dumps({
            "camera": other.to_dict(), "calib_version": 4, "info": {"n_vehicles": 60}}).encode())
    cfg = config(tmp_path, calibration={"mode": "self"})
    with caplog.at_level("WARNING", logger="rsu.pipeline"), \
            EdgeService(cfg, source=FileSource(clip, start_ts=1.8e9)) as svc:
        svc.run(max_frames=5)
        cam, version = svc.pipeline.camera.get()
        first = svc._latest_objects
    # the clip is 320x240: the 1280x720 camera is another camera's, so not calibrated...
    assert cam is None and first.calibrated is False
    assert "1280x720" in caplog.text and "320x240" in caplog.text
    # ...and the versions the new camera gets continue past the old one's
    assert version == 4


@pytest.mark.parametrize("realtime", [False, True])
def test_a_file_run_faster_than_real_time_self_calibrates_inline(tmp_path, clip,
                                                                 realtime) -> None:
    cfg = config(tmp_path, calibration={"mode": "self"})
    with EdgeService(cfg, source=FileSource(clip, start_ts=1.8e9, realtime=realtime)) as svc:
        svc.run(max_frames=2)
        assert svc.pipeline.selfcal.inline is not realtime


def test_a_simulated_source_read_as_fast_as_it_goes_self_calibrates_inline(tmp_path) -> None:
    from rsu.sim_source import SimSource

    cfg = config(tmp_path, calibration={"mode": "self"})
    with EdgeService(cfg, source=SimSource("highway", duration_s=1.0)) as svc:
        svc.run(max_frames=2)
        assert svc.pipeline.selfcal.inline is True


def test_key_file_rules(tmp_path) -> None:
    from rsu.errors import ConfigError

    good = tmp_path / "k.hex"
    good.write_text("00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff\n")
    assert len(read_key(str(good))) == 32
    short = tmp_path / "s.key"
    short.write_bytes(b"abc")
    with pytest.raises(ConfigError, match="at least 16"):
        read_key(str(short))
    with pytest.raises(ConfigError, match="cannot read"):
        read_key(str(tmp_path / "missing"))


def _objects(path):
    return [json.loads(line) for line in (path / "objects.jsonl").read_text().splitlines()]


def test_detect_ahead_gives_the_same_results_as_in_line(tmp_path, clip) -> None:
    runs = {}
    for ahead in (True, False):
        out = tmp_path / f"out-{ahead}"
        cfg = config(tmp_path / str(ahead), detector={"spec": "motion", "ahead": ahead})
        (tmp_path / str(ahead)).mkdir()
        with EdgeService(cfg, source=FileSource(clip, start_ts=1.8e9), out=out) as svc:
            assert svc.run() == 60
        runs[ahead] = [(m["frame"], [(o["id"], o["box_px"], o.get("x_m")) for o in m["objects"]])
                       for m in _objects(out)]
    assert len(runs[True]) == 60
    assert runs[True] == runs[False]
    assert any(objs for _, objs in runs[True])  # the boxes were found


def test_detect_ahead_keeps_order_and_raises_worker_errors() -> None:
    from rsu.service import DetectAhead

    seen = []

    def detect(x):
        if x == 5:
            raise RuntimeError("detector failed on frame 5")
        return x * 10

    ahead = DetectAhead(range(10), detect, depth=2)
    with pytest.raises(RuntimeError, match="frame 5"):
        for y in ahead:
            seen.append(y)
    ahead.close()
    assert seen == [0, 10, 20, 30, 40]


def test_detect_ahead_close_stops_a_worker_blocked_on_a_full_queue() -> None:
    import itertools
    import time

    from rsu.service import DetectAhead

    ahead = DetectAhead(itertools.count(), lambda x: x, depth=1)
    it = iter(ahead)
    assert [next(it) for _ in range(3)] == [0, 1, 2]
    t0 = time.monotonic()
    ahead.close()
    assert time.monotonic() - t0 < 2.0
    assert not ahead._thread.is_alive()


def test_detect_ahead_takes_no_frame_beyond_its_limit() -> None:
    from rsu.service import DetectAhead

    pulled = []

    def frames():
        for i in range(100):
            pulled.append(i)
            yield i

    ahead = DetectAhead(frames(), lambda x: x, depth=2, limit=3)
    assert list(ahead) == [0, 1, 2]
    ahead.close()
    assert pulled == [0, 1, 2]  # a 4th frame from a camera could block forever


def test_latency_counts_until_each_frame_left_through_the_publishers(tmp_path, clip) -> None:
    class Slow:
        """A publisher taking 5 ms per message: part of every frame's latency."""

        def publish(self, m):
            time.sleep(0.005)

        def close(self):
            pass

    with EdgeService(config(tmp_path, metrics={"port": None}),
                     source=FileSource(clip, start_ts=1.8e9),
                     extra_publishers=[Slow()]) as svc:
        n = svc.run()
        assert svc.queue.flush(5.0)
        lat, beyond = svc.latency_samples()
    assert n == 60 and len(lat) == len(beyond) == 60  # one sample per frame
    assert np.all(lat >= 5.0)  # ends when the frame's last message was published
    assert np.all(beyond >= 0.0) and np.all(beyond <= lat)
    assert svc.latency_p99_ms() == pytest.approx(float(np.percentile(lat, 99)))
