"""Full simulator frames with true boxes, for training and scoring the learned detector.

Each clip is one built-in scenario with its camera, lighting, sensor and traffic density
randomised (focal length ×0.8-1.25, height ×0.75-1.3, tilt ±4°, roll σ 1.5°, sun, noise,
JPEG, fog, traffic ×0.8-2); a few frames spread over the clip are rendered at the
scenario's resolution and stored downscaled to the detector's input resolution. Per
frame the targets are the true boxes of the road users, each with a class (0 vehicle,
1 pedestrian) and an *ignore* flag for the ones a detector cannot be asked to find:
hidden behind others (visible pixels under ``min_visible`` of the box) or tiny.

Frames are deterministic given ``(seed, clip)``. Images are kept JPEG-encoded (quality 95)
in one byte array, so 4000 frames fit in ~150 MB of memory or of ``.npz``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from rsu.errors import InputError

log = logging.getLogger(__name__)

#: Detector classes, in output-channel order; the keypoint network names vehicle kinds.
DET_CLASSES: tuple[str, ...] = ("vehicle", "pedestrian")
#: Stored frame size (W, H): the detector's input, 16:9 and a multiple of 32.
FRAME_SIZE: tuple[int, int] = (576, 320)
#: Output stride of the detector's heat map and regression (input pixels per cell).
STRIDE = 4
#: The built-in scenarios used for training clips.
TRAIN_SCENARIOS: tuple[str, ...] = (
    "intersection", "highway", "curve", "hard_brake", "highway_night_rain", "pedestrian_turn",
    "red_light", "stopped_vehicle", "wrong_way",
)
#: A clip's frames: t = start + step k + U(0, step), s.
CLIP_START_S, CLIP_STEP_S = 8.0, 1.2


@dataclass(frozen=True)
class FrameTargets:
    """True boxes of one stored frame.

    Attributes:
        boxes: (M, 4) float32 x1, y1, x2, y2 in stored-frame pixels.
        cls: (M,) int64 index into :data:`DET_CLASSES`.
        ignore: (M,) bool, True where the user is too hidden or too small to be a target.
    """

    boxes: NDArray[np.float32]
    cls: NDArray[np.int64]
    ignore: NDArray[np.bool_]


@dataclass
class FrameSet:
    """Frames as JPEG bytes plus their targets (see :func:`generate_frames`)."""

    jpeg: list[bytes]
    targets: list[FrameTargets]
    scenario: list[str]

    def __len__(self) -> int:
        return len(self.jpeg)

    def image(self, i: int) -> NDArray[np.uint8]:
        """Frame ``i`` decoded, (H, W, 3) BGR uint8."""
        img = cv2.imdecode(np.frombuffer(self.jpeg[i], np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"frame {i}: corrupt JPEG in the frame set")
        return img

    def save(self, path: str | Path) -> None:
        lengths = np.array([len(b) for b in self.jpeg], np.int64)
        counts = np.array([len(t.cls) for t in self.targets], np.int64)
        np.savez(
            path,
            jpeg=np.frombuffer(b"".join(self.jpeg), np.uint8),
            lengths=lengths,
            counts=counts,
            boxes=np.concatenate([t.boxes for t in self.targets]).reshape(-1, 4),
            cls=np.concatenate([t.cls for t in self.targets]),
            ignore=np.concatenate([t.ignore for t in self.targets]),
            scenario=np.array(self.scenario),
        )

    @classmethod
    def load(cls, path: str | Path) -> FrameSet:
        try:
            z = np.load(path)
            data, lengths, counts = z["jpeg"], z["lengths"], z["counts"]
            boxes, klass, ignore, scen = z["boxes"], z["cls"], z["ignore"], z["scenario"]
        except (OSError, KeyError, ValueError) as exc:
            raise InputError(f"{path}: not a frame set ({exc})") from exc
        if lengths.sum() != len(data) or counts.sum() != len(klass):
            raise InputError(f"{path}: frame set sizes do not add up (truncated file?)")
        off = np.concatenate([[0], np.cumsum(lengths)])
        coff = np.concatenate([[0], np.cumsum(counts)])
        jpeg = [data[off[i] : off[i + 1]].tobytes() for i in range(len(lengths))]
        targets = [
            FrameTargets(boxes[coff[i] : coff[i + 1]].astype(np.float32),
                         klass[coff[i] : coff[i + 1]].astype(np.int64),
                         ignore[coff[i] : coff[i + 1]].astype(bool))
            for i in range(len(counts))
        ]
        return cls(jpeg, targets, [str(s) for s in scen])


def randomised_scenario(name: str, rng: np.random.Generator, duration: float) -> object:
    """Built-in scenario ``name`` with camera, render and traffic randomised (module doc)."""
    from rsu.sim.scenario import load_scenario

    sc = load_scenario(name)
    cam = sc.camera
    cam = cam.model_copy(update={
        "f": cam.f * float(rng.uniform(0.8, 1.25)),
        "height": float(np.clip(cam.height * rng.uniform(0.75, 1.3), 3.0, 30.0)),
        "tilt_deg": float(np.clip(cam.tilt_deg + rng.uniform(-4, 4), 3.0, 60.0)),
        "roll_deg": float(np.clip(rng.normal(0, 1.5), -5, 5)),
    })
    r = sc.render
    render = r.model_copy(update={
        "noise": float(rng.uniform(0.5, 6.0)),
        "jpeg_quality": int(rng.choice([0, 0, 60, 80])),
        "fog": float(r.fog if r.fog else (rng.uniform(0, 0.01) if rng.uniform() < 0.2 else 0)),
        "sun_elevation_deg": float(rng.uniform(15, 80)),
        "sun_azimuth_deg": float(rng.uniform(0, 360)),
        "motion_blur_px": float(rng.uniform(0, 3) if rng.uniform() < 0.3 else 0.0),
    })
    factor = float(rng.uniform(0.8, 2.0))
    flows = [f.model_copy(update={"rate_vph": f.rate_vph * factor}) for f in sc.traffic.flows]
    traffic = sc.traffic.model_copy(update={"flows": flows})
    # Designed conflicts are solved for the scenario's own timing; frames do not need them.
    return sc.model_copy(update={"camera": cam, "render": render, "traffic": traffic,
                                 "design": [], "expect": [],
                                 "duration": min(sc.duration, duration)})


def frame_targets(truth: object, depth: object, scale: float | tuple[float, float], *,
                  min_visible: float = 0.2, min_vehicle_px: float = 6.0,
                  min_pedestrian_px: float = 10.0) -> FrameTargets:
    """Targets of one rendered frame; sizes in full-frame pixels, boxes scaled by ``scale``
    (one factor, or (x, y) factors for a frame resized to another aspect ratio)."""
    sx, sy = (scale, scale) if np.isscalar(scale) else scale  # type: ignore[misc]
    factor = np.array([sx, sy, sx, sy], float)
    owners = depth.owner_map()  # type: ignore[attr-defined]
    ids = owners[owners >= 0]
    counts = np.bincount(ids.ravel(), minlength=1) if ids.size else np.zeros(1, np.int64)
    boxes, klass, ignore = [], [], []
    for u in truth.users:  # type: ignore[attr-defined]
        if u.box is None:
            continue
        b = np.asarray(u.box, float)
        w, h = b[2] - b[0], b[3] - b[1]
        area = max(w * h, 1.0)
        vis = (counts[u.id] if u.id < len(counts) else 0) / area
        ped = u.cls == "pedestrian"
        small = (h < min_pedestrian_px) if ped else (min(w, h) < min_vehicle_px)
        boxes.append(b * factor)
        klass.append(1 if ped else 0)
        ignore.append(bool(vis < (0.5 * min_visible if ped else min_visible) or small))
    return FrameTargets(np.array(boxes, np.float32).reshape(-1, 4),
                        np.array(klass, np.int64), np.array(ignore, bool))


def randomised_clip(seed: int, clip: int, frames_per_clip: int,
                    scenarios: Sequence[str] = TRAIN_SCENARIOS) -> tuple[Any, list[float], str]:
    """Clip ``clip`` of ``seed`` with camera, render and traffic randomised: its
    :class:`~rsu.sim.simulation.Simulation`, its frame times (s) and its scenario name."""
    from rsu.sim.simulation import Simulation

    rng = np.random.default_rng((seed, clip))
    name = scenarios[clip % len(scenarios)]
    sc = randomised_scenario(name, rng, CLIP_START_S + CLIP_STEP_S * frames_per_clip + 1.0)
    sim = Simulation(sc, seed=int(rng.integers(1 << 30)), with_conflicts=False)
    times = [CLIP_START_S + CLIP_STEP_S * k + float(rng.uniform(0, CLIP_STEP_S))
             for k in range(frames_per_clip)]
    return sim, times, name


def iter_clip_frames(seed: int, clip: int, *, frames_per_clip: int = 24,
                     scenarios: Sequence[str] = TRAIN_SCENARIOS,
                     size: tuple[int, int] = FRAME_SIZE, randomise: bool = True,
                     ) -> Iterator[tuple[NDArray[np.uint8], FrameTargets, str]]:
    """Frames of clip ``clip``: (stored image, targets, scenario name).

    ``randomise=False`` renders the built-in scenario unchanged (its own camera and
    lighting) with traffic seed ``clip // len(scenarios)``: the demo's view, for testing.
    """
    if randomise:
        sim, times, name = randomised_clip(seed, clip, frames_per_clip, scenarios)
    else:  # the scenario exactly as built in, traffic seed = clip
        from rsu.sim.scenario import load_scenario
        from rsu.sim.simulation import Simulation

        rng = np.random.default_rng((seed, clip))
        name = scenarios[clip % len(scenarios)]
        # Full duration: designed conflicts are solved over the scenario's own timing.
        sim = Simulation(load_scenario(name), seed=clip // len(scenarios),
                         with_conflicts=False)
        step = max((sim.scenario.duration - CLIP_START_S - 2.0) / frames_per_clip, 0.1)
        times = [CLIP_START_S + step * k + float(rng.uniform(0, step))
                 for k in range(frames_per_clip)]
    w, h = sim.size
    # Per axis: 1280×720 frames stored at 576×320 shrink by 0.45 in x and 0.444 in y. (The
    # shipped detector was trained on targets scaled by the x factor in both axes, see
    # DETECTOR_CARD.md "Box y scale".)
    scale = (size[0] / w, size[1] / h)
    for t in times:
        img, truth, depth = sim.render_layers(t)
        small = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        yield small, frame_targets(truth, depth, scale), name


def generate_frames(n_clips: int, seed: int, *, first_clip: int = 0, frames_per_clip: int = 24,
                    scenarios: Sequence[str] = TRAIN_SCENARIOS, progress: bool = False,
                    randomise: bool = True) -> FrameSet:
    """Clips ``first_clip`` … ``first_clip + n_clips - 1`` of ``seed``, ``frames_per_clip``
    frames each (clips cycle through ``scenarios``)."""
    from tqdm import tqdm

    if n_clips < 1 or frames_per_clip < 1:
        raise InputError("generate_frames: n_clips and frames_per_clip must be ≥ 1")
    out = FrameSet([], [], [])
    for clip in tqdm(range(first_clip, first_clip + n_clips), desc="clips", disable=not progress):
        for img, tg, name in iter_clip_frames(seed, clip, frames_per_clip=frames_per_clip,
                                              scenarios=scenarios, randomise=randomise):
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
            if not ok:  # pragma: no cover - OpenCV always encodes a uint8 BGR image
                raise InputError("JPEG encoding failed")
            out.jpeg.append(buf.tobytes())
            out.targets.append(tg)
            out.scenario.append(name)
    return out
