"""The edge pipeline end to end on a real clip (issue 5: tracks, a plausible self-found
camera, plausible speeds), with the FastestDet model from ../shared/data.

There is no ground truth for the clip, so the figures are checked against plausibility
bounds around what this code measured (two runs: f 453 / 475 px, height 8.02 / 8.37 m,
tilt 20.4 / 19.8°, median speed under the last camera 60 km/h): a camera a few metres
high looking down a two-lane road, and road-traffic speeds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rsu.config import validate_config
from rsu.pipeline import EdgePipeline
from rsu.sources import FileSource

pytestmark = pytest.mark.slow


def test_video03_self_calibrates_and_gives_road_speeds(shared_data) -> None:
    model = shared_data / "models" / "FastestDet.onnx"
    clip = shared_data / "clips" / "video03.avi"
    if not model.is_file() or not clip.is_file():
        pytest.skip(f"FastestDet model or video03.avi not found under {shared_data}")
    cfg = validate_config({"zenoh": {"enabled": False},
                           "detector": {"spec": f"fastestdet:{model}"}}, "test")
    source = FileSource(clip, start_ts=1767225600.0)
    # replay=True as `rsu run` sets it for a file: the self-calibration refines inline at
    # frame time, so the cameras do not depend on how busy the test machine is
    pipe = EdgePipeline(cfg, image_size=(320, 240), replay=True)
    ids: set[int] = set()
    speeds: list[tuple[int, float]] = []  # (camera version, km/h)
    try:
        for frame in source:
            res = pipe.process(frame)
            ids.update(int(o.id) for o in res.objects.objects)
            _, version = pipe.camera.get()
            speeds += [(version, 3.6 * o.speed_mps) for o in res.objects.objects
                       if o.speed_mps is not None]
        assert pipe.selfcal is not None
        pipe.selfcal.drain()
        camera, version = pipe.camera.get()
    finally:
        pipe.close()
    assert len(ids) >= 20  # measured 41 tracks in 28 s
    assert camera is not None and version >= 1
    pose = camera.pose()
    assert 380 <= camera.f <= 580, camera.f  # horizontal field of view 31-46 degrees
    assert 6.5 <= pose.height <= 10.5, pose.height
    assert 15.0 <= math.degrees(pose.tilt) <= 25.0, math.degrees(pose.tilt)
    assert abs(math.degrees(pose.roll)) <= 6.0
    # speeds under the newest camera that measured a good number of them (measured: 1,987
    # samples under version 3, median 60 km/h; under the wrong-branch versions 1-2, 130)
    counts = {ver: sum(1 for v2, _ in speeds if v2 == ver) for ver, _ in speeds}
    settled = max((ver for ver, n in counts.items() if ver is not None and n >= 200),
                  default=None)
    assert settled is not None, counts
    last = np.array([v for ver, v in speeds if ver == settled])
    assert 40.0 <= float(np.median(last)) <= 85.0, (settled, np.percentile(last, [10, 50, 90]))
