"""The edge service's configuration: one YAML file validated by pydantic.

Every section forbids unknown fields and every field carries a description and bounds, so
a typo or an out-of-range value fails at start-up with a message naming the field
(``detector.conf_threshold: Input should be less than or equal to 1``). Only
:func:`load_config` touches the disk. CLI flags override file values through
:func:`apply_overrides`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from rsu.errors import ConfigError
from rsu.messages import RSU_ID_PATTERN
from rsu.safety.config import SafetyConfig

_STRICT = ConfigDict(extra="forbid")


class SourceConfig(BaseModel):
    model_config = _STRICT
    uri: str = Field(
        "sim:intersection",
        min_length=1,
        description="Video file, rtsp://..., usb:N or sim:<scenario>.",
    )
    sim_seed: int = Field(0, ge=0, description="Seed of a sim: source.")
    backoff_initial_s: float = Field(0.5, gt=0, le=60, description="First reconnect delay, s.")
    backoff_max_s: float = Field(30.0, gt=0, le=3600, description="Longest reconnect delay, s.")
    latest_only: bool = Field(
        True,
        description="Live cameras: always process the newest frame, dropping (and counting) "
        "frames the pipeline was too slow for, instead of falling behind.",
    )


class PreprocessConfig(BaseModel):
    model_config = _STRICT
    clahe: Literal["auto", "on", "off"] = Field(
        "auto", description="CLAHE on the L channel: auto = when the scene is dark."
    )
    dark_luminance: float = Field(
        60.0, ge=0, le=255, description="Mean luminance below which the scene counts as dark."
    )
    stabilize: bool = Field(False, description="Register frames to a reference (pole sway).")


class DetectorConfig(BaseModel):
    model_config = _STRICT
    spec: str = Field(
        "motion", min_length=1,
        description="KIND[:MODEL]: motion, centernet[:PATH], fastestdet[:PATH], yolo:PATH.",
    )
    conf_threshold: float | None = Field(
        None, ge=0, le=1, description="Minimum detection confidence (detector default if unset)."
    )
    motion_gate: bool = Field(False, description="Run the detector only where there is motion.")
    threads: int | None = Field(
        None, ge=1, le=64, description="onnxruntime threads of a network detector (None: "
        "half the cores with `ahead`, so it and the rest of the pipeline each have theirs; "
        "else one per core)."
    )
    ahead: bool = Field(
        True, description="Preprocess and detect the next frame in a worker thread while "
        "the current one is tracked, localised and published (one frame of look-ahead: "
        "the detector's time overlaps the rest of the pipeline's)."
    )
    roi_polygon: list[tuple[float, float]] | None = Field(
        None, min_length=3, description="Region of interest in image pixels (x, y)."
    )


class KeypointConfig(BaseModel):
    model_config = _STRICT
    enabled: bool = Field(True, description="Run the keypoint network on vehicle boxes.")
    model: str | None = Field(
        None, description="ONNX model path. Default: the shipped model, or with the shipped "
        "simulator-trained CenterNet detector (`detector.spec: centernet` without a model "
        "path) its companion fine-tuned on the same simulated scenes, keypoints_sim.onnx "
        "(not for real footage: keypoints/models/MODEL_CARD.md)."
    )
    threads: int | None = Field(
        None, ge=1, le=64, description="onnxruntime threads of the keypoint model (None: "
        "half the cores with detector.ahead, else 2)."
    )
    min_box_px: float = Field(
        16.0, ge=4, le=2000, description="Smaller boxes get no keypoints (too few pixels)."
    )
    refine: Literal["off", "calibration", "all"] = Field(
        "calibration", description="Keypoint passes re-cropped on the box the previous "
        "pass's keypoints imply (a loose detector box misframes the vehicle): for the "
        "vehicles due to feed the self-calibration (cheap: 2 per track per s), for all "
        "(1 + refine_passes times the keypoint time), or off."
    )
    refine_passes: int = Field(
        2, ge=1, le=4, description="Re-cropped passes for the vehicles refine selects, each "
        "on the box the previous pass's keypoints imply. One pass leaves part of a loose "
        "detector box's misframing in the keypoints, and the self-calibration biased: "
        "on CenterNet boxes f +2.6 / +6.0 % after 60 s of two traffic seeds with one "
        "pass, +1.2 / +2.8 % with two."
    )
    occluded: Literal["drop_visible", "drop", "keep"] = Field(
        "drop_visible", description="Keypoints that fall inside the box of a nearer road "
        "user (its box bottom lower in the image), where a vehicle queued behind another "
        "gets the nearer one's wheels and lights, or on the image edge the vehicle's box "
        "is cut by: drop_visible drops those the network calls visible, drop drops all of "
        "them, keep keeps them. Fixed true camera, 30 s of the "
        "simulated intersection: position 1.02 → 0.94 m on CenterNet boxes, 0.40 → 0.34 m "
        "on true boxes."
    )
    class_from_fit: bool = Field(
        True, description="Check the keypoint network's class votes against the vehicle's "
        "shape: twice a second per track every class template is fitted to the keypoints "
        "and the fits' likelihoods join the votes (a far bus the class head calls a car "
        "gets the car's template, its size, and so its position and speed, wrong). Fixed "
        "true camera, CenterNet boxes, 30 s of the simulated intersection: class accuracy "
        "0.70 → 0.83 and 0.88 → 0.95 on two traffic draws, speed MAE 2.31 → 1.98 and "
        "1.55 → 1.39 km/h. Every vehicle with keypoints enough for a fit is checked, also "
        "one whose fit with its current class was rejected (a bus fitted as a car)."
    )
    max_per_frame: int | None = Field(
        4, ge=1, le=256, description="Keypoint budget: at most this many vehicles per frame "
        "(those longest without keypoints first); the others coast on their ground filter "
        "for the frame. None: every vehicle, every frame."
    )


class FixedCamera(BaseModel):
    """A surveyed camera that overrides self-calibration."""

    model_config = _STRICT
    f_px: float = Field(gt=0, le=1e5, description="Focal length, px.")
    height_m: float = Field(gt=0, le=500, description="Camera height above the road, m.")
    tilt_deg: float = Field(ge=-5, le=90, description="Optical axis below the horizon, deg.")
    roll_deg: float = Field(0.0, ge=-45, le=45, description="Roll about the optical axis, deg.")
    cx: float | None = Field(None, description="Principal point x, px (image centre if unset).")
    cy: float | None = Field(None, description="Principal point y, px (image centre if unset).")
    k1: float = Field(0.0, ge=-1e-4, le=1e-4, description="Tsai radial distortion, 1/px^2.")


def fixed_calibration(camera: Any) -> dict[str, Any]:
    """The ``calibration`` config section that fixes ``camera`` (a
    :class:`calibration.camera.Camera`, e.g. a simulator's true one)."""
    pose = camera.pose()
    return {"mode": "fixed", "fixed": {
        "f_px": float(camera.f), "height_m": float(pose.height),
        "tilt_deg": math.degrees(pose.tilt), "roll_deg": math.degrees(pose.roll),
        "cx": float(camera.cx), "cy": float(camera.cy), "k1": float(camera.k1)}}


class CalibrationConfig(BaseModel):
    model_config = _STRICT
    mode: Literal["self", "fixed"] = Field(
        "self", description="self: calibrate from passing vehicles; fixed: use `fixed`."
    )
    fixed: FixedCamera | None = Field(None, description="The camera when mode is fixed.")
    template: str | None = Field(None, description="Vehicle template JSON (built-in if unset).")
    min_keypoints: int = Field(
        6, ge=4, le=12, description="Visible keypoints an observation needs to feed the solver."
    )
    observe_every_s: float = Field(
        0.5, ge=0, le=60, description="At most one observation per track per this many s."
    )
    keypoint_noise_fraction: float = Field(
        0.02, ge=0, le=0.2, description="Keypoint noise the solver assumes, as a fraction of "
        "each vehicle's keypoint extent (floor 1.5 px); 0: 1.5 px for every vehicle."
    )
    moved_residual_ratio: float = Field(
        2.5, gt=1, le=20, description="The camera counts as moved when the newest vehicles' "
        "median keypoint residual exceeds this multiple of the earlier vehicles' (network "
        "keypoints vary by vehicle far more than a fixed noise: a false alarm discards "
        "all but the newest vehicles)."
    )
    moved_size_change: float = Field(
        0.3, gt=0, le=1, description="...or their median size factor differs from the "
        "earlier vehicles' by more than this (log; a zoom shows here; a run of vehicles "
        "the keypoint network misclassifies moved it by 0.29 in the demo)."
    )
    moved_confirm: int = Field(
        5, ge=1, le=100, description="...for this many new vehicles in a row."
    )
    min_box_agreement: float = Field(
        0.7, ge=0, le=1, description="IoU an observation's box needs with the box its "
        "keypoints imply (keypoints of a loosely boxed or hidden vehicle mislead the solver)."
    )
    refine_every_s: float = Field(
        2.0, gt=0, le=600, description="Background refinement period, s."
    )
    inline: bool | None = Field(
        None, description="Run the self-calibration on the processing thread and refine "
        "every refine_every_s of frame time, so a file gives the same cameras on every run "
        "(each solve then holds up the frames). Unset: inline for a file or simulated source "
        "that is not paced in real time, in the background for cameras and paced sources."
    )


class GeoConfig(BaseModel):
    model_config = _STRICT
    lat: float | None = Field(None, ge=-90, le=90, description="Camera latitude, deg (WGS84).")
    lon: float | None = Field(None, ge=-180, le=180, description="Camera longitude, deg.")
    azimuth_deg: float = Field(
        0.0, ge=-360, le=360, description="Bearing of the optical axis, deg clockwise from north."
    )
    alt_m: float = Field(0.0, ge=-500, le=9000, description="Ground ellipsoidal height, m.")


class TrackingConfig(BaseModel):
    model_config = _STRICT
    ground_model: Literal["cv", "ca", "imm", "baseline"] = Field(
        "ca", description="Ground filter: constant velocity, constant acceleration, the "
        "two mixed (interacting multiple models: a quiet cruise model and a lively "
        "manoeuvre model), or seed-003. imm gives better speeds (fixed true camera, "
        "CenterNet, 10-40 s of the demo's traffic: 2.31 → 2.06 km/h, within 60 m 1.75 → "
        "1.62) but follows a turn later, which cost conflicts in two of four replays, so "
        "ca stays the default.",
    )
    process_noise: float | None = Field(
        None, gt=0, le=100, description="Process noise spectral density of the ground "
        "filter: white-noise jerk (ca, m²/s⁵) or acceleration (cv, m²/s³); for imm a factor "
        "on its two models' (cv 0.1, ca 3.0); None: the filter's default (ca 1.0, cv 2.0).",
    )
    max_age_s: float = Field(
        1.0, gt=0, le=30, description="Drop a lost track after this, s (by the frames' "
        "times, whatever the frame rate: the image tracker's buffer and the ground filter).")
    high_threshold: float | None = Field(
        None, ge=0, le=1, description="ByteTrack first-stage detection score (None: the "
        "detector's recommendation, else 0.5).",
    )
    low_threshold: float | None = Field(
        None, ge=0, le=1, description="ByteTrack second-stage minimum score (None: the "
        "detector's recommendation, else 0.1).",
    )
    new_track_threshold: float | None = Field(
        None, ge=0, le=1, description="Score a detection needs to start a track (None: the "
        "detector's recommendation, else high_threshold + 0.1).",
    )
    new_track_max_iou: float | None = Field(
        0.3, gt=0, le=1, description="A detection overlapping a box a confirmed track "
        "claimed in the same frame by this IoU or more starts no track: a detector's second "
        "peak on a vehicle already tracked would become a duplicate (None: off).",
    )
    new_track_outscore: float | None = Field(
        1.2, gt=0, le=10, description="A detection that new_track_max_iou would keep from "
        "starting a track still starts one if it scores at least this many times every box "
        "it overlaps: a second peak is weaker than its vehicle's own, while a vehicle in "
        "front of a tracked one, less hidden, often scores higher (None: no exception).",
    )
    lost_max_area_ratio: float | None = Field(
        2.0, gt=1, le=100, description="A lost track is taken up again only by a detection "
        "whose box area is within this factor of its predicted box: a bus's lost track, "
        "left where the bus stood, would otherwise take the car queued behind (None: off).",
    )
    still_px: float | None = Field(
        2.0, ge=0, le=50, description="A track whose box bottom-centre (stabilised image "
        "pixels) stayed within this over still_window_s stands still: its ground filter "
        "gets a zero-velocity update, so position jitter makes no speed (None: off).",
    )
    still_patch: float | None = Field(
        1.5, gt=0, le=10, description="Standing still by appearance as well: the "
        "grey-level patch under the place of a track's box a still window ago, phase-"
        "correlated with the same place now, shows a shift of at most this many image "
        "pixels (a learned detector's box of a stopped vehicle can jump between two "
        "shapes; its pixels do not). Fixed true camera, CenterNet, 60 s of the demo, "
        "seeds 0 / 1 / 2: speed MAE 1.61 / 1.99 / 1.32 → 1.49 / 1.83 / 1.16 km/h. "
        "None: the box test alone.",
    )
    patch_velocity_max_mps: float | None = Field(
        6.0, gt=0, le=100, description="A track slower than this (m/s) also gets the "
        "velocity its picture shows: the image displacement of the texture under its box "
        "over the last 0.4 s (phase correlation at the box's place moved by the box's "
        "own displacement, so the box's jitter is measured out), carried to the ground "
        "through the plane at 0.45 of the vehicle's height and fused into its ground "
        "filter as a velocity measurement (tracks at least 1 s old, boxes up to 160 px "
        "and not cut by the image border). Above a few m/s that plane's height, a "
        "guess, biases the speed more than the fixes' noise costs: on every vehicle, "
        "seed 0's 10-30 m/s samples went 1.76 → 2.21 km/h. None: off.",
    )
    filter_reset_s: float | None = Field(
        0.5, ge=0, le=10, description="A ground filter whose fixes have all lain outside "
        "its innovation gate for this long starts again at the latest fix: a track that "
        "took over another road user (a passing car's track taking a stopped one) would "
        "otherwise only creep towards the fixes, metres off for seconds. Fixed true "
        "camera, 10-40 s of the demo's traffic: position 1.21 → 0.98 m on CenterNet boxes "
        "(None: off).",
    )
    report_speed_max_std_mps: float | None = Field(
        1.5, gt=0, le=100, description="An object whose ground filter gives its speed a σ "
        "above this is sent without speed, heading and acceleration (null: not known yet), "
        "m/s; the same bound as safety.max_speed_std_mps by default. Fixed true camera, "
        "CenterNet, 60 s of the demo, seeds 0 / 1 / 2: speed MAE 1.24 / 1.50 / 1.01 km/h "
        "with every speed sent, 1.15 / 1.49 / 0.98 at 1.5 m/s (seed 0: 6 % of the "
        "object-frames without speed, mostly in a track's first second, which the MAE "
        "skips; 1.09 km/h at 1.0 m/s, 9 %; 0.82 at 0.6, 20 %). None: always sent.",
    )
    report_disputed_speed: bool = Field(
        False, description="Send the speed of an object whose ground filter is gating "
        "its fixes (they disagree with it beyond the 3-σ gate: a track that slid onto "
        "another road user, a manoeuvre, or outliers; until they agree again or the "
        "filter restarts). False: sent without speed, heading and acceleration, as an "
        "unknown speed is. The safety stage uses such a speed either way.",
    )
    still_window_s: float = Field(
        1.0, gt=0, le=10, description="Window of the standing-still test, s.",
    )
    still_max_m: float | None = Field(
        2.0, gt=0, le=100, description="The standing-still tests (still_px, still_patch) "
        "only judge a track where their pixel tolerance spans at most this much ground at "
        "the box's foot, m: far away a pixel is metres along the road (1.8 m at 140 m from "
        "a 12-m pole), and a vehicle closing at 8 m/s moves less than the tolerance. "
        "Fixed true camera, CenterNet, 60 s of the demo, seeds 0-4: speed MAE 0.87 / "
        "1.10 / 0.85 / 0.83 / 0.90 → 0.87 / 1.08 / 0.84 / 0.83 / 0.90 km/h, seed 2's "
        "warned pairs 51 → 48 (three false ones 110 m out), conflicts found unchanged. "
        "None: at every range.",
    )
    hidden_foot: Literal["drop", "box"] = Field(
        "drop", description="A vehicle without a keypoint fit whose box's bottom-centre "
        "lies inside (or on the top edge of) a nearer road user's box: its wheels hidden, "
        "the box's bottom edge is the nearer one's outline. 'drop': no fix from that box "
        "(the track coasts for half a second, its speed not sent, then goes out without a "
        "position); 'box': placed by that edge like any box (a car driving up behind a "
        "stopped truck 130 m out stopped dead at the truck's roof line). Fixed true "
        "camera, CenterNet, 60 s of the demo, seeds 0-4, 'box' → 'drop': speed MAE 0.87 / "
        "1.08 / 0.84 / 0.83 / 0.90 → 0.92 / 0.88 / 0.86 / 0.78 / 0.87 km/h; position RMSE "
        "within 60 m 0.834 / 0.671 / 0.942 / 1.067 / 1.037 → 0.779 / 0.654 / 0.977 / "
        "0.952 / 1.029 m, on 1-5 % fewer samples (those left out were 1.4-2.4 m off); "
        "conflicts found 103 → 99 of 156, warned pairs 266 → 244, precision 0.56 either "
        "way.",
    )
    still_inlier_fraction: float = Field(
        0.8, gt=0, le=1,
        description="Standing still: at least this share of the window's bottom-centres "
        "within still_px / 2 of their median (a box that jumps for a frame or two does not "
        "make a parked vehicle move); 1: all of them within still_px of each other. Fixed "
        "true camera, CenterNet boxes, 30 s of the simulated intersection, 0.8 against 1: "
        "speed MAE 1.98 → 1.74 and 1.39 → 1.34 km/h on two traffic draws.",
    )


class ZenohConfig(BaseModel):
    model_config = _STRICT
    enabled: bool = Field(True, description="Publish on Zenoh.")
    mode: Literal["peer", "client"] = Field("peer", description="Zenoh session mode.")
    connect: list[str] = Field(default_factory=list, description="Endpoints to connect to.")
    listen: list[str] = Field(default_factory=list, description="Endpoints to listen on.")
    multicast_scouting: bool = Field(False, description="Discover peers by multicast.")
    config_file: str | None = Field(None, description="A zenoh JSON5 config to start from.")


class UdpTarget(BaseModel):
    model_config = _STRICT
    host: str = Field(min_length=1, description="Unicast, multicast or broadcast address.")
    port: int = Field(ge=1, le=65535, description="UDP port.")


class UdpConfig(BaseModel):
    model_config = _STRICT
    targets: list[UdpTarget] = Field(default_factory=list, description="Where to send.")
    mtu: int = Field(1400, ge=64, le=65000, description="Largest datagram payload, bytes.")
    multicast_ttl: int = Field(1, ge=0, le=255, description="Multicast hop limit.")


class SecurityConfig(BaseModel):
    model_config = _STRICT
    key_file: str | None = Field(None, description="HMAC-SHA256 key file (raw bytes or hex).")
    key_id: str | None = Field(
        None,
        pattern=RSU_ID_PATTERN,
        description="Key identifier in the signed envelope; the server looks the key up by it "
        "and expects it to equal rsu_id (default: rsu_id).",
    )


class StorageConfig(BaseModel):
    model_config = _STRICT
    path: str = Field("rsu-data/edge.db", description="Edge ring-buffer database.")
    retention_h: float = Field(6.0, gt=0, le=24 * 90, description="Keep results this long, h.")
    max_mb: float = Field(2048.0, gt=0, le=1e7, description="Bound on stored data, MB.")
    snapshot_every_s: float = Field(
        10.0, ge=0, le=3600, description="JPEG snapshot period, s (0 = none)."
    )


class BackhaulConfig(BaseModel):
    model_config = _STRICT
    url: str | None = Field(
        None, description="Back-office base URL (http://host:port); unset = no back-haul."
    )
    token: str | None = Field(None, description="Bearer token for the server's ingest.")
    batch: int = Field(500, ge=1, le=10000, description="Messages per ingest request.")
    retry_s: float = Field(2.0, gt=0, le=600, description="Wait after a failed send, s.")


class MetricsConfig(BaseModel):
    model_config = _STRICT
    port: int | None = Field(
        None, ge=0, le=65535, description="HTTP port for /metrics and /healthz (unset = off)."
    )
    host: str = Field("127.0.0.1", description="Address the metrics server binds.")


class RsuConfig(BaseModel):
    """The whole edge configuration (``rsu run --config FILE.yaml``)."""

    model_config = _STRICT
    rsu_id: str = Field("rsu-1", pattern=RSU_ID_PATTERN, description="This unit's id.")
    message_format: Literal["json", "cbor"] = Field("json", description="Wire encoding.")
    source: SourceConfig = Field(default_factory=SourceConfig)
    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig)
    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    keypoints: KeypointConfig = Field(default_factory=KeypointConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    geo: GeoConfig = Field(default_factory=GeoConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    udp: UdpConfig = Field(default_factory=UdpConfig)
    security: SecurityConfig = Field(default_factory=SecurityConfig)
    storage: StorageConfig = Field(default_factory=StorageConfig)
    backhaul: BackhaulConfig = Field(default_factory=BackhaulConfig)
    metrics: MetricsConfig = Field(default_factory=MetricsConfig)


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        parts.append(f"{loc}: {err['msg']}")
    return "; ".join(parts)


def validate_config(doc: Any, origin: str = "config") -> RsuConfig:
    """Validate a parsed document; ConfigError names every bad field."""
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{origin}: expected a mapping at the top level")
    try:
        cfg = RsuConfig.model_validate(doc)
    except ValidationError as exc:
        raise ConfigError(f"{origin}: {_describe(exc)}") from None
    if cfg.calibration.mode == "fixed" and cfg.calibration.fixed is None:
        raise ConfigError(f"{origin}: calibration.fixed: required when calibration.mode is fixed")
    return cfg


def load_config(path: str | Path | None) -> RsuConfig:
    """Read and validate a YAML config file (None → all defaults)."""
    if path is None:
        return RsuConfig()
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"config file {p}: invalid YAML: {exc}") from None
    return validate_config(doc, str(p))


def apply_overrides(cfg: RsuConfig, overrides: dict[str, Any]) -> RsuConfig:
    """A new config with dotted-path overrides (``{"source.uri": "..."}``), re-validated."""
    doc = cfg.model_dump(mode="python")
    for dotted, value in overrides.items():
        if value is None:
            continue
        node = doc
        *parents, leaf = dotted.split(".")
        for key in parents:
            node = node.setdefault(key, {})
        node[leaf] = value
    return validate_config(doc, "command line")
