"""Scenario files (YAML): camera, layout, traffic demand, designed road users, rendering.

Built-in scenarios live in ``rsu/sim/scenarios/*.yaml``; :func:`load_scenario` accepts a
built-in name or a path. Validation is pydantic with ``extra="forbid"``, so a misspelt key
is reported by name.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from calibration.camera import Camera
from calibration.templates import SHAPES, VEHICLE_CLASSES
from rsu.errors import ConfigError


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CameraSpec(_Model):
    f: float = Field(1000.0, gt=0, description="focal length, px")
    height: float = Field(10.0, gt=0, le=100, description="camera height above ground, m")
    tilt_deg: float = Field(15.0, gt=0, lt=90, description="optical axis below horizon, deg")
    roll_deg: float = Field(0.0, ge=-30, le=30, description="roll about the optical axis, deg")
    k1: float = Field(0.0, ge=-1e-5, le=1e-5, description="Tsai radial distortion, 1/px^2")
    image_size: tuple[int, int] = Field((1280, 720), description="(W, H) px")
    lat: float = Field(48.137, ge=-90, le=90, description="pole latitude, deg")
    lon: float = Field(11.575, ge=-180, le=180, description="pole longitude, deg")
    azimuth_deg: float = Field(0.0, description="compass bearing of the optical axis, deg")

    def camera(self) -> Camera:
        w, h = self.image_size
        return Camera.from_pose(
            f=self.f, height=self.height, tilt=np.radians(self.tilt_deg),
            roll=np.radians(self.roll_deg), cx=w / 2, cy=h / 2, k1=self.k1,
            image_size=(w, h),
        )


class LayoutSpec(_Model):
    kind: Literal["straight", "curve", "intersection"] = Field(description="road layout")
    params: dict[str, Any] = Field(default_factory=dict, description="builder parameters")
    origin: tuple[float, float] = Field((0.0, 0.0), description="layout origin in scene, m")
    rotation_deg: float = Field(0.0, description="layout rotation, deg counter-clockwise")


class FlowSpec(_Model):
    lanes: list[str] = Field(description="entry lane ids")
    rate_vph: float = Field(600.0, ge=0, le=3000, description="vehicles per hour per lane")
    speed: tuple[float, float] = Field((12.0, 16.0), description="desired speed range, m/s")
    turning: dict[str, float] = Field(
        default_factory=lambda: {"left": 0.2, "through": 0.6, "right": 0.2},
        description="movement weights at intersections",
    )


class EventSpec(_Model):
    kind: Literal["hard_brake", "lane_change", "stop"]
    t: float = Field(ge=0, description="start time, s")
    value: float = Field(0.0, ge=0, le=12, description="deceleration, m/s^2")
    duration: float = Field(0.0, ge=0, description="s")
    to: str | None = Field(None, description="target lane (lane_change)")


class VehicleSpec(_Model):
    id: int = Field(ge=1, description="unique id (>= 1)")
    cls: str = Field("car", alias="class", description="vehicle class")
    route: list[str] = Field(description="lane ids in order ('~X' drives lane X backwards)")
    t: float = Field(0.0, ge=0, description="spawn time, s")
    s: float = Field(0.0, description="spawn arc length on the first lane, m")
    speed: float = Field(12.0, ge=0, le=60, description="initial speed, m/s")
    desired_speed: float | None = Field(None, gt=0, description="m/s (default: speed)")
    reaction: float = Field(0.4, ge=0, le=3, description="reaction time, s")
    headway: float = Field(1.3, gt=0, le=5, description="IDM time headway, s")
    scripted: bool = Field(False, description="keep the initial speed regardless")
    ignore_signals: bool = False
    ignore_pedestrians: bool = False
    paint: tuple[float, float, float] | None = Field(None, description="BGR body colour")
    events: list[EventSpec] = Field(default_factory=list)


class PedestrianSpec(_Model):
    id: int = Field(ge=1)
    crosswalk: int = Field(ge=0, description="crosswalk index")
    t: float = Field(0.0, ge=0, description="spawn time, s")
    speed: float = Field(1.4, gt=0, le=4, description="walking speed, m/s")
    reverse: bool = Field(False, description="walk from b to a")


class PedestrianFlowSpec(_Model):
    crosswalks: list[int]
    rate_ph: float = Field(60.0, ge=0, le=2000, description="pedestrians per hour per crosswalk")


class DesignSpec(_Model):
    """A conflict whose value is designed: the second road user's timing is solved for."""

    kind: Literal["pet", "ttc"]
    a: int = Field(description="the road user that passes first / keeps going")
    b: int = Field(description="the user whose spawn time (pet) or lane change (ttc) is solved")
    target: float = Field(gt=0, lt=10, description="designed PET / minimum TTC, s")


class ExpectSpec(_Model):
    kind: Literal["pet", "ttc"]
    ids: tuple[int, int]
    below: float = Field(gt=0, description="the conflict's value must be below this, s")


class TrafficSpec(_Model):
    flows: list[FlowSpec] = Field(default_factory=list)
    classes: dict[str, float] = Field(
        default_factory=lambda: {"car": 0.5, "suv": 0.2, "van": 0.1, "pickup": 0.08,
                                 "bus": 0.05, "truck": 0.07}
    )
    pedestrian_flows: list[PedestrianFlowSpec] = Field(default_factory=list)
    auto_lane_change: bool = True


class RenderSpec(_Model):
    night: bool = False
    fog: float = Field(0.0, ge=0, le=0.1, description="fog density, 1/m")
    rain: bool = False
    motion_blur_px: float = Field(0.0, ge=0, le=30)
    jpeg_quality: int = Field(0, ge=0, le=100, description="0 = off")
    noise: float = Field(2.0, ge=0, le=30, description="sensor noise sigma, grey levels")
    sway_deg: float = Field(0.0, ge=0, le=2, description="camera sway amplitude, deg")
    sun_elevation_deg: float = Field(45.0, ge=5, le=90)
    sun_azimuth_deg: float = Field(135.0)


class Scenario(_Model):
    name: str
    description: str = ""
    duration: float = Field(30.0, gt=0, le=3600, description="s")
    fps: float = Field(30.0, gt=0, le=120, description="frames per second")
    camera: CameraSpec = Field(default_factory=CameraSpec)
    layout: LayoutSpec
    traffic: TrafficSpec = Field(default_factory=TrafficSpec)
    vehicles: list[VehicleSpec] = Field(default_factory=list)
    pedestrians: list[PedestrianSpec] = Field(default_factory=list)
    design: list[DesignSpec] = Field(default_factory=list)
    expect: list[ExpectSpec] = Field(default_factory=list)
    render: RenderSpec = Field(default_factory=RenderSpec)

    def model_post_init(self, __context: Any) -> None:
        for v in self.vehicles:
            if v.cls not in SHAPES:
                raise ConfigError(f"vehicles[{v.id}].class: unknown {v.cls!r}; valid: "
                                  f"{', '.join(VEHICLE_CLASSES)}")
        for c in self.traffic.classes:
            if c not in SHAPES:
                raise ConfigError(f"traffic.classes: unknown {c!r}; valid: "
                                  f"{', '.join(VEHICLE_CLASSES)}")
        ids = [v.id for v in self.vehicles] + [p.id for p in self.pedestrians]
        if len(ids) != len(set(ids)):
            raise ConfigError("vehicles/pedestrians: ids must be unique")


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped in ``rsu/sim/scenarios``."""
    root = resources.files("rsu.sim") / "scenarios"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name, or a YAML file by path."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise ConfigError(f"scenario file not found: {p}")
        text = p.read_text()
    else:
        names = builtin_scenarios()
        if str(name_or_path) not in names:
            raise ConfigError(f"unknown scenario {name_or_path!r}; built-in: {', '.join(names)}")
        text = (resources.files("rsu.sim") / "scenarios" / f"{name_or_path}.yaml").read_text()
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"scenario {name_or_path}: invalid YAML: {exc}") from exc
    return parse_scenario(doc, str(name_or_path))


def parse_scenario(doc: Any, source: str = "scenario") -> Scenario:
    """Validate a scenario document; errors name the field."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level")
    try:
        return Scenario.model_validate(doc)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        raise ConfigError(f"{source}: {loc}: {err['msg']}") from exc
