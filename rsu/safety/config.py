"""Configuration of the safety stage (pydantic v2, ``extra="forbid"``).

Defaults follow the issue: TTC ≤ 3 s warning, ≤ 1.5 s critical; PET ≤ 1.5 s; pedestrian TTC
≤ 3.0 s (seed 004); SSAM conflict angles 30° / 85°. TTC is constant-velocity by default, as
the simulator's ground truth defines it; CA (seed 000) is a configuration option. The
track-age, heading-hold, at-rest and confirmation settings make the warnings robust to a
ground filter's noise. Zones are given in metres with speed limits in km/h (as signed) and
directions in degrees counter-clockwise from +x.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from rsu.safety.pedestrian import PEDESTRIAN_TTC_S
from rsu.safety.zones import Zone


class ZoneConfig(BaseModel):
    """One zone: a polygon on the ground plane and the rules of the lane it covers."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, description="Unique zone label, reported in warnings.")
    polygon: list[tuple[float, float]] = Field(
        min_length=3, description="Vertices (x, y) in metres on the ground plane."
    )
    priority: int = Field(0, description="Where zones overlap the highest priority wins.")
    speed_limit_kmh: float | None = Field(
        None, gt=0, le=300, description="Speed limit in km/h; None disables speeding."
    )
    direction_deg: float | None = Field(
        None,
        ge=-360,
        le=360,
        description="Lane direction of travel, degrees counter-clockwise from +x; None "
        "disables wrong-way.",
    )
    live_lane: bool = Field(
        False, description="True where a stopped vehicle obstructs traffic (not a shoulder)."
    )

    def to_zone(self) -> Zone:
        return Zone(
            name=self.name,
            polygon=self.polygon,  # type: ignore[arg-type]
            priority=self.priority,
            speed_limit_mps=None if self.speed_limit_kmh is None else self.speed_limit_kmh / 3.6,
            direction_rad=None if self.direction_deg is None else math.radians(self.direction_deg),
            live_lane=self.live_lane,
        )


class SafetyConfig(BaseModel):
    """Thresholds and models of :class:`rsu.safety.engine.SafetyEngine`."""

    model_config = ConfigDict(extra="forbid")

    horizon_s: float = Field(5.0, gt=0, le=30, description="Prediction horizon, s.")
    motion_model: Literal["cv", "ca", "both"] = Field(
        "cv",
        description="Extrapolation for TTC/PET: constant velocity (the classic TTC, "
        "as rsu.sim.truth scores it), "
        "constant acceleration (seed 000; the filter's noisy accelerations make spurious "
        "contacts and hide real ones behind a predicted stop), or both taking the earlier "
        "contact.",
    )
    stop_at_rest: bool = Field(
        True, description="Under CA a braking road user stops instead of reversing."
    )
    ttc_warning_s: float = Field(3.0, gt=0, le=30, description="TTC at or below: warning, s.")
    ttc_critical_s: float = Field(1.5, gt=0, le=30, description="TTC at or below: critical, s.")
    ttc_info_s: float | None = Field(
        None, gt=0, le=30, description="TTC at or below: info, s (None: no info level)."
    )
    pet_warning_s: float = Field(1.5, gt=0, le=30, description="PET at or below: warning, s.")
    pet_critical_s: float | None = Field(
        None, gt=0, le=30, description="PET at or below: critical, s (None: never critical)."
    )
    pedestrian_ttc_s: float = Field(
        PEDESTRIAN_TTC_S,
        gt=0,
        le=30,
        description="Vehicle–pedestrian TTC at or below: warning (seed 004).",
    )
    pedestrian_critical_s: float = Field(
        1.5, gt=0, le=30, description="Vehicle–pedestrian TTC at or below: critical, s."
    )
    ttc_velocity_margin_mps: float = Field(
        0.3,
        ge=0,
        le=5,
        description="A TTC warning needs a contact that is certain, within horizon_s, for "
        "any error up to this in the pair's relative velocity, m/s (about the ground "
        "filter's relative-velocity noise: a side-swipe of neighbours in adjacent lanes from "
        "sideways noise is not one); the reported TTC is the plain one. 0: no check.",
    )
    min_relative_speed_mps: float = Field(
        0.5,
        ge=0,
        le=10,
        description="Pairs moving relative to each other slower than this raise no TTC "
        "warning (queued vehicles whose boxes touch through localisation noise).",
    )
    rear_end_max_deg: float = Field(
        30.0, ge=0, le=180, description="SSAM: travel directions closer than this: rear-end."
    )
    crossing_min_deg: float = Field(
        85.0, ge=0, le=180, description="SSAM: travel directions further than this: crossing."
    )
    pet_horizon_s: float = Field(
        3.0,
        gt=0,
        le=30,
        description="A predicted PET counts only when the second road user reaches the "
        "conflict area within this, s (straight constant-speed paths further out miss the "
        "turns and braking of an intersection); at most horizon_s.",
    )
    pet_min_angle_deg: float = Field(
        10.0, ge=0, lt=90, description="Paths closer to parallel than this get no PET."
    )
    moving_speed_mps: float = Field(
        0.5, ge=0, le=10, description="Below this a road user has no direction of travel."
    )
    confirm_frames: int = Field(
        3,
        ge=1,
        le=30,
        description="A pair's TTC / PET warning is raised only once its condition has held "
        "on this many consecutive frames (1: at once). Filters single-frame velocity spikes "
        "of the ground filter.",
    )
    warn_on_overlap: bool = Field(
        False,
        description="Raise TTC warnings (TTC 0) for pairs whose boxes overlap now. Off: a "
        "warning is for a contact still ahead; an overlap now is a collision no warning can "
        "prevent or, far more often, queued neighbours whose boxes touch through a far "
        "vehicle's depth error.",
    )
    min_apart_frames: int = Field(
        1,
        ge=0,
        le=30,
        description="A pair raises TTC / PET warnings only once its boxes have been seen "
        "apart (not overlapping) on this many frames: two tracks whose boxes have "
        "overlapped ever since both appeared are one road user detected twice (a long "
        "truck split in two), not a collision. 0: no check.",
    )
    min_track_age_s: float = Field(
        0.5,
        ge=0,
        le=10,
        description="Road users seen for less than this take no part in TTC / PET warnings: "
        "a new track's velocity has not settled, s.",
    )
    max_speed_std_mps: float = Field(
        1.5,
        gt=0,
        le=100,
        description="Road users whose filter gives their speed a σ above this take no part "
        "in TTC / PET, speeding or wrong-way warnings, nor is their heading remembered, "
        "m/s: a filter just "
        "restarted on a jumped fix (or a track just taken up) has a velocity metres a "
        "second off. Measured on the simulated intersection: 5 % of the vehicle samples, "
        "their velocity error 4.4-4.9 m/s at the median against 0.1 elsewhere.",
    )
    heading_hold_speed_mps: float = Field(
        2.0,
        ge=0,
        le=20,
        description="Below this speed a road user's box keeps the heading it last had at or "
        "above it (a velocity direction at walking pace and below is noise), m/s; 0: never.",
    )
    rest_speed_mps: float = Field(
        0.5,
        ge=0,
        le=10,
        description="Slower than this a road user is predicted at rest for TTC / PET "
        "(velocity and acceleration zero: what is left is filter noise), m/s; 0: never.",
    )
    validity_s: float = Field(
        1.0, gt=0, le=60, description="A warning is valid this long (valid_until = t + this)."
    )
    speeding_tolerance_kmh: float = Field(
        5.0, ge=0, le=100, description="Speeding above the zone limit plus this, km/h."
    )
    speeding_critical_ratio: float = Field(
        1.3, ge=1, le=5, description="Speeding at or above limit × this is critical."
    )
    wrong_way_min_deg: float = Field(
        120.0, ge=90, le=180, description="Travel this far from the lane direction: wrong way."
    )
    wrong_way_min_speed_mps: float = Field(
        2.0, ge=0, le=50, description="Wrong way needs at least this speed, m/s."
    )
    stopped_speed_mps: float = Field(
        0.5, ge=0, le=10, description="Slower than this counts as stopped, m/s."
    )
    stopped_resume_speed_mps: float = Field(
        1.0, ge=0, le=20, description="A stopped user moves again above this (hysteresis)."
    )
    stopped_after_s: float = Field(
        10.0,
        ge=0,
        le=3600,
        description="Stopped this long in a live lane: warning, s. Queues at a stop line are "
        "normal: cover them with a higher-priority zone that is not a live lane.",
    )
    zones: list[ZoneConfig] = Field(default_factory=list, description="Zones in metres.")

    @model_validator(mode="after")
    def _consistent(self) -> SafetyConfig:
        if self.ttc_critical_s > self.ttc_warning_s:
            raise ValueError("ttc_critical_s must not exceed ttc_warning_s")
        if self.ttc_info_s is not None and self.ttc_info_s < self.ttc_warning_s:
            raise ValueError("ttc_info_s must not be below ttc_warning_s")
        if self.pet_critical_s is not None and self.pet_critical_s > self.pet_warning_s:
            raise ValueError("pet_critical_s must not exceed pet_warning_s")
        if self.pedestrian_critical_s > self.pedestrian_ttc_s:
            raise ValueError("pedestrian_critical_s must not exceed pedestrian_ttc_s")
        if self.rear_end_max_deg > self.crossing_min_deg:
            raise ValueError("rear_end_max_deg must not exceed crossing_min_deg")
        if self.stopped_resume_speed_mps < self.stopped_speed_mps:
            raise ValueError("stopped_resume_speed_mps must be >= stopped_speed_mps")
        if self.pet_horizon_s > self.horizon_s:
            raise ValueError(
                f"pet_horizon_s ({self.pet_horizon_s}) must not exceed horizon_s ({self.horizon_s})"
            )
        longest = max(self.ttc_warning_s, self.ttc_info_s or 0.0, self.pedestrian_ttc_s)
        if self.horizon_s < longest:
            raise ValueError(f"horizon_s ({self.horizon_s}) is shorter than a TTC threshold")
        names = [z.name for z in self.zones]
        if len(set(names)) != len(names):
            raise ValueError(f"zones: duplicate names in {names}")
        return self
