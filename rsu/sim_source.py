"""``sim:<scenario>`` sources: the built-in simulator as a camera.

Frames carry the simulator's ground truth (:class:`rsu.sim.truth.FrameTruth`) in
``Frame.truth`` so that the demo and the benchmarks can score the pipeline against it.
In ``realtime`` mode the source behaves like a live camera: simulation time follows the
wall clock and frames the consumer was too slow to take are skipped (counted in
``skipped``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator

from rsu.errors import SourceError
from rsu.sources import EventCallback, Frame, VideoSource

log = logging.getLogger(__name__)


class SimSource(VideoSource):
    """Render a built-in (or YAML) scenario frame by frame.

    Args:
        scenario: built-in name (``rsu simulate --list``) or a YAML path.
        seed: simulation seed.
        duration_s: simulated seconds to deliver (default: the scenario's duration).
        start_ts: UTC epoch of the first frame (default: now).
        realtime: follow the wall clock, skipping frames when the consumer is slow.
        start_s: simulated time of the first frame (traffic has filled the road by then).
        truth_keypoints: give the vehicles' true keypoints in each frame's truth (a few
            ms a frame; the demo's conflict scoring reads their visibility).
    """

    def __init__(
        self,
        scenario: str,
        *,
        seed: int = 0,
        duration_s: float | None = None,
        start_ts: float | None = None,
        on_event: EventCallback | None = None,
        realtime: bool = False,
        start_s: float = 0.0,
        truth_keypoints: bool = False,
    ) -> None:
        super().__init__(on_event)
        from rsu.sim.scenario import load_scenario
        from rsu.sim.simulation import Simulation

        try:
            sc = load_scenario(scenario)
        except Exception as exc:  # the simulator's own errors name the scenario
            raise SourceError(f"sim:{scenario}: {exc}") from exc
        if duration_s is not None:
            if duration_s <= 0:
                raise SourceError(f"sim duration must be positive, got {duration_s}")
            sc = sc.model_copy(
                update={"duration": min(float(start_s) + float(duration_s), sc.duration)}
            )
        self.name = f"sim:{scenario}"
        self.sim = Simulation(sc, seed)
        self.fps = float(self.sim.fps)
        self.image_size = tuple(self.sim.size)
        self.start_s = float(start_s)
        self.duration = float(sc.duration) - self.start_s
        if self.duration <= 0:
            raise SourceError(f"sim:{scenario}: start_s {start_s} is past its end")
        self.start_ts = time.time() if start_ts is None else float(start_ts)
        self.realtime = realtime
        self.truth_keypoints = bool(truth_keypoints)
        self.skipped = 0

    def __iter__(self) -> Iterator[Frame]:
        times = self.sim.frame_times(self.duration, start=self.start_s)
        wall0 = time.monotonic()
        i = 0
        index = 0
        while i < len(times) and not self._stop.is_set():
            if self.realtime:
                # frames whose time has passed; never count past the end of the clip
                behind = min(int((time.monotonic() - wall0) * self.fps), len(times))
                if behind > i:
                    self.skipped += behind - i
                    i = behind
                    if i >= len(times):
                        break
                else:
                    time.sleep(max(0.0, times[i] - times[0] - (time.monotonic() - wall0)))
            t = float(times[i])
            img, truth = self.sim.render_at(t, keypoints=self.truth_keypoints)
            self.stats.frames += 1
            yield Frame(img, self.start_ts + t - self.start_s, index, truth)
            index += 1
            i += 1
