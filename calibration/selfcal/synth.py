"""Synthetic vehicle observations for testing and benchmarking the self-calibrator.

Vehicles of the template classes drive on the ground plane of the scene frame (DESIGN.md)
in lanes of a straight road beside the camera pole (plus a fraction turning at random
headings), 5-60 m from the camera. Each vehicle's body is its class shape
(:data:`calibration.templates.SHAPES`) scaled by a per-vehicle factor (the size spread), its
keypoints are re-derived from the scaled shape, projected with the true camera, and then
spoilt the way a keypoint detector spoils them: Gaussian noise, a fraction of outliers
(large random offsets), self-occlusion (a keypoint is visible only when one of the body
faces it lies on faces the camera) and clipping at the image border.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from calibration.camera import Camera
from calibration.errors import CalibrationError
from calibration.selfcal.observation import VehicleObservation, make_observation
from calibration.templates import SHAPES, VehicleShape

FloatArray = NDArray[np.float64]

#: Class frequencies of a typical urban arterial (share of passing vehicles).
DEFAULT_CLASS_MIX: dict[str, float] = {
    "car": 0.45,
    "suv": 0.25,
    "van": 0.08,
    "pickup": 0.12,
    "bus": 0.05,
    "truck": 0.05,
}

#: Outward face normals (vehicle frame) adjacent to each keypoint, contract order. A
#: keypoint is visible when any of its faces points towards the camera.
_L, _R, _F, _B, _TOP = (-1, 0, 0), (1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1)
_WIND, _REARW = (0, 0.6, 0.8), (0, -0.6, 0.8)
_FACES: tuple[tuple[tuple[float, float, float], ...], ...] = (
    (_L,),
    (_R,),
    (_L,),
    (_R,),
    (_F, _L),
    (_F, _R),
    (_B, _L),
    (_B, _R),
    (_TOP, _WIND, _L),
    (_TOP, _WIND, _R),
    (_TOP, _REARW, _L),
    (_TOP, _REARW, _R),
)


@dataclass(frozen=True)
class SynthConfig:
    """How the synthetic traffic looks and how the keypoints are spoilt.

    Attributes:
        n_vehicles: number of vehicles (tracks).
        frames_per_track: observations per vehicle (consecutive frames ``frame_dt`` apart).
        frame_dt: s between the frames of a track.
        noise_px: std of the Gaussian keypoint noise, px (each coordinate).
        outlier_rate: fraction of visible keypoints replaced by a large random offset.
        outlier_px: (min, max) magnitude of an outlier's offset, px.
        size_spread: relative std of the per-vehicle size factor (applied to the shape).
        anisotropic_spread: extra relative std per axis (width, length, height), on top of
            the common factor; 0 scales each body uniformly.
        d_min, d_max: horizontal distance of vehicles from the camera foot, m.
        road_offset_m: (min, max) lateral offset of the road centre from the pole, m.
        road_angle_deg: (min, max) angle of the road to the optical axis, deg.
        lane_width_m: lane width, m (four lanes, two each way).
        turning_fraction: share of vehicles at a random position and heading.
        speed_mps: (min, max) vehicle speed, m/s.
        min_visible: observations with fewer visible keypoints are discarded.
        class_mix: class → relative frequency.
    """

    n_vehicles: int = 100
    frames_per_track: int = 1
    frame_dt: float = 0.5
    noise_px: float = 1.5
    outlier_rate: float = 0.03
    outlier_px: tuple[float, float] = (15.0, 80.0)
    size_spread: float = 0.04
    anisotropic_spread: float = 0.0
    d_min: float = 5.0
    d_max: float = 60.0
    road_offset_m: tuple[float, float] = (2.0, 10.0)
    road_angle_deg: tuple[float, float] = (-25.0, 25.0)
    lane_width_m: float = 3.5
    turning_fraction: float = 0.15
    speed_mps: tuple[float, float] = (6.0, 18.0)
    min_visible: int = 6
    class_mix: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_CLASS_MIX))


@dataclass(frozen=True)
class VehicleTruth:
    """Ground truth of one synthetic observation (scene frame).

    Attributes:
        x, y: m, position of the vehicle-frame origin on the ground.
        yaw: rad, rotation of the vehicle frame about z (counter-clockwise from the scene
            axes; the vehicle's forward direction is ``(-sin yaw, cos yaw)``).
        scale: (3,) size factors (width, length, height) applied to the class shape.
        keypoints_w: (12, 3) true keypoints in the scene frame, m.
    """

    x: float
    y: float
    yaw: float
    scale: FloatArray
    keypoints_w: FloatArray


@dataclass(frozen=True)
class SynthScene:
    """Observations from one synthetic camera, with the truth behind them."""

    camera: Camera
    observations: list[VehicleObservation]
    truths: list[VehicleTruth]


def synth_camera(
    f: float,
    height: float,
    tilt_deg: float,
    roll_deg: float = 0.0,
    image_size: tuple[int, int] = (640, 480),
    k1: float = 0.0,
) -> Camera:
    """A scene-frame camera (yaw 0, at (0, 0, height)) with the principal point centred."""
    w, h = image_size
    return Camera.from_pose(
        f,
        height,
        math.radians(tilt_deg),
        math.radians(roll_deg),
        cx=w / 2.0,
        cy=h / 2.0,
        k1=k1,
        image_size=(w, h),
    )


def vehicle_to_world(points_v: FloatArray, x: float, y: float, yaw: float) -> FloatArray:
    """(N, 3) vehicle-frame points → scene frame for a vehicle at (x, y) with ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.empty_like(points_v)
    out[:, 0] = c * points_v[:, 0] - s * points_v[:, 1] + x
    out[:, 1] = s * points_v[:, 0] + c * points_v[:, 1] + y
    out[:, 2] = points_v[:, 2]
    return out


def visible_faces(keypoints_v: FloatArray, camera_v: FloatArray) -> NDArray[np.bool_]:
    """(12,) self-occlusion visibility: a keypoint is visible when one of its faces looks
    at the camera (``camera_v`` (3,) is the camera centre in the vehicle frame)."""
    vis = np.zeros(len(keypoints_v), dtype=bool)
    for i, faces in enumerate(_FACES):
        to_cam = camera_v - keypoints_v[i]
        vis[i] = any(float(np.dot(to_cam, n)) > 0 for n in faces)
    return vis


def _scaled_shape(shape: VehicleShape, scale: FloatArray) -> VehicleShape:
    return shape.scaled(scale)


def generate_scene(
    camera: Camera, config: SynthConfig | None = None, seed: int | None = 0
) -> SynthScene:
    """Synthetic observations of ``config.n_vehicles`` vehicles seen by ``camera``.

    ``camera`` must be in the scene frame (yaw 0, centre above the origin) and carry its
    ``image_size``. Tracks are numbered 0..n-1 in the order vehicles pass; observation
    times increase. Raises CalibrationError when the camera sees too little ground for
    the requested traffic.
    """
    cfg = config or SynthConfig()
    if camera.image_size is None:
        raise CalibrationError("camera: image_size is required to synthesise observations")
    rng = np.random.default_rng(seed)
    w_img, h_img = camera.image_size
    classes = [c for c in cfg.class_mix if c in SHAPES]
    if not classes:
        raise CalibrationError("class_mix: no known vehicle class")
    probs = np.array([cfg.class_mix[c] for c in classes], dtype=np.float64)
    probs /= probs.sum()
    road_offset = rng.uniform(*cfg.road_offset_m) * rng.choice([-1.0, 1.0])
    road_angle = math.radians(rng.uniform(*cfg.road_angle_deg))
    road_dir = np.array([math.sin(road_angle), math.cos(road_angle)])  # along the road
    road_norm = np.array([math.cos(road_angle), -math.sin(road_angle)])  # to its right
    lanes = np.array([-1.5, -0.5, 0.5, 1.5]) * cfg.lane_width_m

    observations: list[VehicleObservation] = []
    truths: list[VehicleTruth] = []
    track = 0
    attempts = 0
    t0 = 0.0
    while track < cfg.n_vehicles:
        attempts += 1
        if attempts > 200 * cfg.n_vehicles + 1000:
            raise CalibrationError(
                f"camera sees too little road: placed {track} of {cfg.n_vehicles} vehicles"
            )
        cls = str(rng.choice(classes, p=probs))
        common = 1.0 + cfg.size_spread * rng.standard_normal()
        scale = common * (1.0 + cfg.anisotropic_spread * rng.standard_normal(3))
        if np.any(scale <= 0.5):
            continue
        kp_v = _scaled_shape(SHAPES[cls], scale).keypoints()
        if rng.uniform() < cfg.turning_fraction:
            dist = rng.uniform(cfg.d_min, cfg.d_max)
            bearing = rng.uniform(-math.pi / 2, math.pi / 2)
            start = np.array([dist * math.sin(bearing), dist * math.cos(bearing)])
            yaw = rng.uniform(-math.pi, math.pi)
        else:
            lane = float(rng.choice(lanes))
            along = rng.uniform(0.0, cfg.d_max)
            start = road_norm * (road_offset + lane) + road_dir * along
            heading = road_angle if lane > 0 else road_angle + math.pi
            # yaw rotates +y (forward) onto the heading direction (sin h, cos h)
            yaw = -heading + rng.normal(0.0, math.radians(2.0))
        forward = np.array([-math.sin(yaw), math.cos(yaw)])
        speed = rng.uniform(*cfg.speed_mps)
        track_obs: list[tuple[VehicleObservation, VehicleTruth]] = []
        for k in range(cfg.frames_per_track):
            pos = start + forward * speed * cfg.frame_dt * k
            item = _observe(
                camera,
                cfg,
                rng,
                cls,
                kp_v,
                pos,
                yaw,
                scale,
                track,
                t0 + cfg.frame_dt * k,
                w_img,
                h_img,
            )
            if item is not None:
                track_obs.append(item)
        if not track_obs:
            continue
        for obs, truth in track_obs:
            observations.append(obs)
            truths.append(truth)
        track += 1
        t0 += cfg.frame_dt * cfg.frames_per_track + rng.uniform(0.2, 2.0)
    return SynthScene(camera, observations, truths)


def _observe(
    camera: Camera,
    cfg: SynthConfig,
    rng: np.random.Generator,
    cls: str,
    kp_v: FloatArray,
    pos: FloatArray,
    yaw: float,
    scale: FloatArray,
    track: int,
    t: float,
    w_img: int,
    h_img: int,
) -> tuple[VehicleObservation, VehicleTruth] | None:
    dist = float(np.hypot(*pos))
    if not cfg.d_min <= dist <= cfg.d_max:
        return None
    kp_w = vehicle_to_world(kp_v, float(pos[0]), float(pos[1]), yaw)
    depth = camera.world_to_camera(kp_w)[:, 2]
    if np.any(depth < 1.0):
        return None
    uv = camera.project(kp_w)
    cam_v = camera.center.copy()
    cam_v[:2] -= pos
    c, s = math.cos(yaw), math.sin(yaw)
    cam_v[:2] = [c * cam_v[0] + s * cam_v[1], -s * cam_v[0] + c * cam_v[1]]
    vis = visible_faces(kp_v, cam_v)
    noisy = uv + cfg.noise_px * rng.standard_normal(uv.shape)
    outlier = vis & (rng.uniform(size=len(uv)) < cfg.outlier_rate)
    n_out = int(outlier.sum())
    if n_out:
        mag = rng.uniform(*cfg.outlier_px, size=n_out)
        ang = rng.uniform(0, 2 * math.pi, size=n_out)
        noisy[outlier] += np.column_stack([mag * np.cos(ang), mag * np.sin(ang)])
    inside = (
        (noisy[:, 0] >= 0)
        & (noisy[:, 0] < w_img)
        & (noisy[:, 1] >= 0)
        & (noisy[:, 1] < h_img)
        & (uv[:, 0] >= 0)
        & (uv[:, 0] < w_img)
        & (uv[:, 1] >= 0)
        & (uv[:, 1] < h_img)
    )
    vis &= inside
    if int(vis.sum()) < cfg.min_visible:
        return None
    score = np.where(vis, rng.uniform(0.5, 1.0, size=len(uv)), 0.0)
    obs = make_observation(t, track, cls, noisy, score)
    truth = VehicleTruth(float(pos[0]), float(pos[1]), yaw, np.asarray(scale, float), kp_w)
    return obs, truth
