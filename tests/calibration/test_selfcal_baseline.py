"""The seed's per-vehicle baseline: a Tsai camera per vehicle, averaged."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.selfcal.baseline import (
    average_cameras,
    baseline_cameras,
    per_vehicle_camera,
)
from calibration.selfcal.synth import SynthConfig, generate_scene, synth_camera
from calibration.templates import TEMPLATES


def test_per_vehicle_tsai_is_exact_on_noise_free_vehicles() -> None:
    f, h, tilt, roll = 900.0, 8.0, 20.0, 1.5
    cam = synth_camera(f, h, tilt, roll, (1280, 720))
    cfg = SynthConfig(
        n_vehicles=12, noise_px=0.0, outlier_rate=0.0, size_spread=0.0, d_max=30.0, min_visible=8
    )
    scene = generate_scene(cam, cfg, seed=2)
    cams = baseline_cameras(scene.observations, (1280, 720))
    assert len(cams) >= 8
    for c in cams:
        assert c.rmse_px < 1e-3
        assert abs(c.f / f - 1) < 1e-3
        assert abs(c.height / h - 1) < 1e-3
        assert abs(math.degrees(c.tilt) - tilt) < 0.05
        assert abs(math.degrees(c.roll) - roll) < 0.05
    avg = average_cameras(cams)
    assert avg["n_vehicles"] == len(cams)
    assert abs(avg["f_px"] / f - 1) < 1e-3


def test_per_vehicle_needs_seven_keypoints() -> None:
    kp = np.zeros((12, 3))
    kp[:6] = [[100.0 + 10 * i, 200.0, 1.0] for i in range(6)]
    from calibration.selfcal import VehicleObservation

    with pytest.raises(CalibrationError, match="< 7"):
        per_vehicle_camera(VehicleObservation(0.0, 3, "car", kp), TEMPLATES["car"], (640, 480))


def test_average_of_nothing_is_nan() -> None:
    avg = average_cameras([])
    assert avg["n_vehicles"] == 0 and math.isnan(avg["f_px"])
