"""The source report's per-vehicle method, kept as the benchmark's baseline.

Seed 001 (Section 5.4) solves a full Tsai camera from the keypoints of each passing vehicle
against the mean 3-D vehicle shape, with the world origin on the ground between the back
wheels, and averages the cameras of successive vehicles ("100 runs"). Here: one Tsai
calibration (:func:`calibration.tsai.calibrate_points`, the 7-unknown non-coplanar solve
plus nonlinear refinement) per vehicle from its best-seen observation, in the vehicle's
frame — whose z = 0 plane is the ground, so the camera height, tilt and roll can be read
off directly — then the mean over vehicles.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calibration.camera import pose_angles_from_rotation
from calibration.errors import CalibrationError
from calibration.selfcal.observation import VehicleObservation
from calibration.templates import TEMPLATES, VehicleTemplate

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Tsai's non-coplanar solve needs seven points.
MIN_POINTS = 7


@dataclass(frozen=True)
class PerVehicleCamera:
    """One vehicle's camera: f px, height m, tilt and roll rad, reprojection RMSE px."""

    track_id: int
    f: float
    height: float
    tilt: float
    roll: float
    rmse_px: float


def per_vehicle_camera(
    obs: VehicleObservation,
    template: VehicleTemplate,
    image_size: tuple[int, int],
    principal_point: tuple[float, float] | None = None,
) -> PerVehicleCamera:
    """Full Tsai camera from one observation's visible keypoints (≥ 7).

    Raises CalibrationError when too few keypoints are visible or Tsai refuses them.
    """
    from calibration.tsai import calibrate_points

    vis = obs.visible
    if int(vis.sum()) < MIN_POINTS:
        raise CalibrationError(f"track {obs.track_id}: {int(vis.sum())} visible keypoints < 7")
    res = calibrate_points(template.keypoints[vis], obs.uv[vis], image_size, principal_point)
    cam = res.camera
    tilt, roll, _ = pose_angles_from_rotation(cam.R)
    return PerVehicleCamera(
        obs.track_id, float(cam.f), float(cam.center[2]), tilt, roll, float(res.rmse_px)
    )


def baseline_cameras(
    observations: list[VehicleObservation],
    image_size: tuple[int, int],
    principal_point: tuple[float, float] | None = None,
    templates: dict[str, VehicleTemplate] | None = None,
) -> list[PerVehicleCamera]:
    """One camera per track (from its observation with the most visible keypoints), in
    the order tracks first appear; tracks Tsai cannot solve are skipped."""
    tmpl = templates or TEMPLATES
    best: dict[int, VehicleObservation] = {}
    for o in observations:
        cur = best.get(o.track_id)
        if cur is None or o.visible.sum() > cur.visible.sum():
            best[o.track_id] = o
    out: list[PerVehicleCamera] = []
    for o in best.values():
        if o.cls not in tmpl:
            continue
        try:
            out.append(per_vehicle_camera(o, tmpl[o.cls], image_size, principal_point))
        except (CalibrationError, np.linalg.LinAlgError, ValueError) as exc:
            log.debug("baseline: track %d skipped: %s", o.track_id, exc)
    return out


def average_cameras(cams: list[PerVehicleCamera]) -> dict[str, float]:
    """The seed's estimate: the mean of the per-vehicle cameras (f px, height m, tilt
    and roll deg), plus ``n_vehicles``; NaN when there are none."""
    if not cams:
        return {
            "f_px": math.nan,
            "camera_height_m": math.nan,
            "tilt_deg": math.nan,
            "roll_deg": math.nan,
            "n_vehicles": 0,
        }
    a = np.array([[c.f, c.height, c.tilt, c.roll] for c in cams])
    m = a.mean(axis=0)
    return {
        "f_px": float(m[0]),
        "camera_height_m": float(m[1]),
        "tilt_deg": math.degrees(float(m[2])),
        "roll_deg": math.degrees(float(m[3])),
        "n_vehicles": len(cams),
    }
