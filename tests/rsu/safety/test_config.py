"""SafetyConfig: defaults from the issue, bounds and cross-field checks name the field."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from rsu.safety.config import SafetyConfig, ZoneConfig


def test_defaults() -> None:
    c = SafetyConfig()
    assert (c.ttc_warning_s, c.ttc_critical_s, c.pet_warning_s, c.pedestrian_ttc_s) == (
        3.0,
        1.5,
        1.5,
        3.0,
    )
    assert (c.rear_end_max_deg, c.crossing_min_deg) == (30.0, 85.0)
    # noise robustness (measured on the simulator with truth inputs, see the engine docs)
    assert c.motion_model == "cv"
    assert (c.confirm_frames, c.min_track_age_s, c.pet_horizon_s) == (3, 0.5, 3.0)
    assert (c.heading_hold_speed_mps, c.rest_speed_mps, c.ttc_velocity_margin_mps) == (
        2.0,
        0.5,
        0.3,
    )


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"ttc_warning_s": -1}, "ttc_warning_s"),
        ({"ttc_critical_s": 4.0}, "ttc_critical_s must not exceed ttc_warning_s"),
        ({"horizon_s": 2.0}, "horizon_s"),
        ({"bogus": 1}, "bogus"),
        ({"stopped_resume_speed_mps": 0.1}, "stopped_resume_speed_mps"),
        ({"confirm_frames": 0}, "confirm_frames"),
        ({"ttc_velocity_margin_mps": -0.1}, "ttc_velocity_margin_mps"),
        ({"pet_horizon_s": 6.0}, "pet_horizon_s"),
        ({"zones": [{"name": "a", "polygon": [[0, 0], [1, 0]]}]}, "polygon"),
        ({"zones": [{"name": "a", "polygon": [[0, 0], [1, 0], [0, 1]], "speed": 3}]}, "speed"),
    ],
)
def test_bad_values_name_the_field(changes: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        SafetyConfig(**changes)


def test_zone_config_units() -> None:
    z = ZoneConfig(
        name="north",
        polygon=[(0, 0), (3.5, 0), (3.5, 100), (0, 100)],
        speed_limit_kmh=36,
        direction_deg=90,
        live_lane=True,
    ).to_zone()
    assert z.speed_limit_mps == pytest.approx(10.0)
    assert z.direction_rad == pytest.approx(math.pi / 2)
    assert z.contains([[1.0, 50.0]]).tolist() == [True]
