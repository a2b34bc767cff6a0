"""Mean 3-D vehicle shapes: the 12 keypoints of each vehicle class in the vehicle frame.

Vehicle frame (DESIGN.md, contract): metres, origin on the ground midway between the two
back wheels' contact points, x to the vehicle's right, y forward, z up. "Left" is the
vehicle's own left, so left keypoints have x < 0.

Each class is a parametric low-poly body (:class:`VehicleShape`) from which the keypoints
are *derived*; the simulator builds its meshes from the same shape, so rendered wheels,
lights and roof corners coincide with the template keypoints exactly. Dimensions come from
manufacturers' published specifications of a representative model per class (cited at each
entry); light heights, glass lines and roof insets are typical values measured off the same
models' side-view drawings.

The template file format (contract):
``{"classes": {"car": {"keypoints": [[x, y, z] ×12], "std": [[sx, sy, sz] ×12]}, ...}}``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.errors import CalibrationError

FloatArray = NDArray[np.float64]

#: The 12-keypoint order (contract). Planes: wheels 0-3, lights 4-7, roof 8-11.
KEYPOINT_NAMES: tuple[str, ...] = (
    "left_front_wheel",
    "right_front_wheel",
    "left_back_wheel",
    "right_back_wheel",
    "left_front_light",
    "right_front_light",
    "left_back_light",
    "right_back_light",
    "upper_left_windshield",
    "upper_right_windshield",
    "upper_left_rearwindow",
    "upper_right_rearwindow",
)
NUM_KEYPOINTS = len(KEYPOINT_NAMES)
VEHICLE_CLASSES: tuple[str, ...] = ("car", "suv", "van", "pickup", "bus", "truck")

#: Relative spread of body dimensions within a class (models of one class differ by about
#: this much in length, width and height), used for the per-keypoint template std.
_CLASS_SPREAD = 0.04
#: Floor of the per-coordinate std, m: keypoint definitions are ambiguous by a few cm.
_STD_FLOOR_M = 0.02


@dataclass(frozen=True)
class VehicleShape:
    """A parametric vehicle body, metres, in the vehicle frame.

    The body is a box-like hull from ``y = -rear_overhang`` to ``y = wheelbase +
    front_overhang`` whose greenhouse (glass and roof) starts at ``belt_height``. Wheels are
    discs of ``wheel_radius`` whose outer faces lie at ``x = ±hub_half_track``; the wheel
    keypoint is the centre of that face (the visible hub).

    Attributes:
        style: body style for the mesh builder: "sedan", "hatch", "box", "pickup", "cab".
        length, width, height: overall extents.
        wheelbase: distance between axles; rear axle at y = 0.
        rear_overhang: from the rear axle to the rear face.
        wheel_radius: tyre radius; hubs at z = wheel_radius.
        hub_half_track: x of the outer wheel faces (hub keypoints).
        light_height_front, light_height_rear: z of the light keypoints.
        light_inset: lateral inset of the light keypoints from the body side.
        belt_height: z where the glass begins (top of bonnet / deck).
        roof_inset: lateral inset of the roof corners from the body side.
        windshield_top_y: y of the upper windshield corners (at z = height).
        windshield_base_y: y where the windshield meets the bonnet (at belt_height).
        rearwindow_top_y: y of the upper rear-window corners.
        rearwindow_top_z: z of the upper rear-window corners (below ``height`` for a
            pickup's cab back or a notchback).
        rearwindow_base_y: y where the rear window meets the deck (at belt_height).
    """

    style: str
    length: float
    width: float
    height: float
    wheelbase: float
    rear_overhang: float
    wheel_radius: float
    hub_half_track: float
    light_height_front: float
    light_height_rear: float
    light_inset: float
    belt_height: float
    roof_inset: float
    windshield_top_y: float
    windshield_base_y: float
    rearwindow_top_y: float
    rearwindow_top_z: float
    rearwindow_base_y: float

    @property
    def front_overhang(self) -> float:
        return self.length - self.wheelbase - self.rear_overhang

    @property
    def y_front(self) -> float:
        """y of the front face."""
        return self.wheelbase + self.front_overhang

    @property
    def y_rear(self) -> float:
        """y of the rear face."""
        return -self.rear_overhang

    def keypoints(self) -> FloatArray:
        """(12, 3) keypoints in the vehicle frame, contract order."""
        hx = self.hub_half_track
        lx = self.width / 2 - self.light_inset
        rx = self.width / 2 - self.roof_inset
        r = self.wheel_radius
        return np.array(
            [
                [-hx, self.wheelbase, r],
                [hx, self.wheelbase, r],
                [-hx, 0.0, r],
                [hx, 0.0, r],
                [-lx, self.y_front, self.light_height_front],
                [lx, self.y_front, self.light_height_front],
                [-lx, self.y_rear, self.light_height_rear],
                [lx, self.y_rear, self.light_height_rear],
                [-rx, self.windshield_top_y, self.height],
                [rx, self.windshield_top_y, self.height],
                [-rx, self.rearwindow_top_y, self.rearwindow_top_z],
                [rx, self.rearwindow_top_y, self.rearwindow_top_z],
            ]
        )

    def scaled(self, scale: float | ArrayLike) -> VehicleShape:
        """The shape scaled by ``scale``: a scalar, or (s_width, s_length, s_height).

        Lateral fields scale with width, longitudinal with length, vertical with height,
        so the origin (rear axle on the ground) stays put.
        """
        s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,))
        if np.any(~np.isfinite(s)) or np.any(s <= 0):
            raise CalibrationError(f"scale: must be positive and finite, got {s.tolist()}")
        sw, sl, sh = (float(v) for v in s)
        lateral = ("width", "hub_half_track", "light_inset", "roof_inset")
        longitudinal = (
            "length", "wheelbase", "rear_overhang", "windshield_top_y", "windshield_base_y",
            "rearwindow_top_y", "rearwindow_base_y",
        )
        vertical = (
            "height", "light_height_front", "light_height_rear", "belt_height",
            "rearwindow_top_z",
        )
        changes: dict[str, float] = {}
        for name in lateral:
            changes[name] = getattr(self, name) * sw
        for name in longitudinal:
            changes[name] = getattr(self, name) * sl
        for name in vertical:
            changes[name] = getattr(self, name) * sh
        # Wheels are round: scale them with the mean of length and height.
        changes["wheel_radius"] = self.wheel_radius * (sl + sh) / 2
        return dataclasses.replace(self, **changes)


# Representative models and their published dimensions (manufacturer spec sheets):
SHAPES: dict[str, VehicleShape] = {
    # Toyota Camry XV70 (2018-2024): L 4.885, W 1.840, H 1.445, wheelbase 2.825 m;
    # 215/55R17 tyres (radius 0.34 m); track 1.58 m.
    "car": VehicleShape(
        style="sedan", length=4.885, width=1.840, height=1.445, wheelbase=2.825,
        rear_overhang=1.05, wheel_radius=0.34, hub_half_track=0.88,
        light_height_front=0.72, light_height_rear=0.95, light_inset=0.17, belt_height=0.98,
        roof_inset=0.22, windshield_top_y=1.70, windshield_base_y=2.55,
        rearwindow_top_y=0.30, rearwindow_top_z=1.445, rearwindow_base_y=-0.45,
    ),
    # Toyota RAV4 XA50 (2019-): L 4.600, W 1.855, H 1.685, wheelbase 2.690 m;
    # 225/65R17 tyres (radius 0.36 m).
    "suv": VehicleShape(
        style="hatch", length=4.600, width=1.855, height=1.685, wheelbase=2.690,
        rear_overhang=0.95, wheel_radius=0.36, hub_half_track=0.89,
        light_height_front=0.85, light_height_rear=1.05, light_inset=0.15, belt_height=1.08,
        roof_inset=0.17, windshield_top_y=1.85, windshield_base_y=2.55,
        rearwindow_top_y=-0.70, rearwindow_top_z=1.685, rearwindow_base_y=-0.88,
    ),
    # Ford Transit van, 130" wheelbase, low roof (2020-): L 5.531, W 2.070 (body),
    # H 2.085, wheelbase 3.300 m; 235/65R16C tyres (radius 0.36 m).
    "van": VehicleShape(
        style="box", length=5.531, width=2.070, height=2.085, wheelbase=3.300,
        rear_overhang=1.20, wheel_radius=0.36, hub_half_track=0.95,
        light_height_front=0.95, light_height_rear=1.10, light_inset=0.12, belt_height=1.20,
        roof_inset=0.08, windshield_top_y=3.45, windshield_base_y=4.15,
        rearwindow_top_y=-1.20, rearwindow_top_z=2.085, rearwindow_base_y=-1.20,
    ),
    # Ford F-150 SuperCrew, 5.5 ft box (2021-): L 5.885, W 2.029, H 1.961, wheelbase
    # 3.683 m; 275/65R18 tyres (radius 0.41 m). The rear window is the cab's back window.
    "pickup": VehicleShape(
        style="pickup", length=5.885, width=2.029, height=1.961, wheelbase=3.683,
        rear_overhang=1.20, wheel_radius=0.41, hub_half_track=0.97,
        light_height_front=1.10, light_height_rear=1.05, light_inset=0.08, belt_height=1.35,
        roof_inset=0.20, windshield_top_y=2.60, windshield_base_y=3.30,
        rearwindow_top_y=1.05, rearwindow_top_z=1.961, rearwindow_base_y=0.98,
    ),
    # New Flyer Xcelsior XD40 transit bus: L 12.50, W 2.59, H 3.25 (roof equipment
    # excluded: 3.05 body), wheelbase 7.2 m; 305/70R22.5 tyres (radius 0.50 m).
    "bus": VehicleShape(
        style="box", length=12.50, width=2.59, height=3.05, wheelbase=7.20,
        rear_overhang=3.05, wheel_radius=0.50, hub_half_track=1.18,
        light_height_front=0.75, light_height_rear=0.95, light_inset=0.18, belt_height=1.15,
        roof_inset=0.10, windshield_top_y=9.35, windshield_base_y=9.45,
        rearwindow_top_y=-3.05, rearwindow_top_z=3.05, rearwindow_base_y=-3.05,
    ),
    # Isuzu FTR class-6 box truck with a 20 ft body: L 8.95, W 2.49 (body), H 3.60,
    # wheelbase 5.00 m; 275/70R22.5 tyres (radius 0.48 m). Roof corners: front top of the
    # box (above the cab) and rear top of the box.
    "truck": VehicleShape(
        style="cab", length=8.95, width=2.49, height=3.60, wheelbase=5.00,
        rear_overhang=2.35, wheel_radius=0.48, hub_half_track=1.10,
        light_height_front=0.85, light_height_rear=0.95, light_inset=0.15, belt_height=1.45,
        roof_inset=0.05, windshield_top_y=5.60, windshield_base_y=6.55,
        rearwindow_top_y=-2.35, rearwindow_top_z=3.60, rearwindow_base_y=-2.35,
    ),
}


@dataclass(frozen=True)
class VehicleTemplate:
    """Mean 3-D keypoints of one class, with per-keypoint standard deviations.

    Attributes:
        cls: class name.
        keypoints: (12, 3) mean keypoints in the vehicle frame, m.
        std: (12, 3) per-coordinate standard deviations, m.
        length_m, width_m, height_m: mean body extents, m.
    """

    cls: str
    keypoints: FloatArray
    std: FloatArray
    length_m: float
    width_m: float
    height_m: float

    def __post_init__(self) -> None:
        kp = np.array(self.keypoints, dtype=np.float64)
        sd = np.array(self.std, dtype=np.float64)
        for name, arr in (("keypoints", kp), ("std", sd)):
            if arr.shape != (NUM_KEYPOINTS, 3):
                raise CalibrationError(
                    f"template {self.cls!r}: {name} expected shape (12, 3), got {arr.shape}"
                )
            if not np.all(np.isfinite(arr)):
                raise CalibrationError(f"template {self.cls!r}: {name} must be finite")
        if np.any(sd < 0):
            raise CalibrationError(f"template {self.cls!r}: std must be non-negative")
        kp.setflags(write=False)
        sd.setflags(write=False)
        object.__setattr__(self, "keypoints", kp)
        object.__setattr__(self, "std", sd)

    @classmethod
    def from_shape(cls, name: str, shape: VehicleShape) -> VehicleTemplate:
        kp = shape.keypoints()
        # Keypoints scale with the body, so their spread grows with distance from the origin.
        std = _CLASS_SPREAD * np.abs(kp) + _STD_FLOOR_M
        return cls(name, kp, std, shape.length, shape.width, shape.height)


TEMPLATES: dict[str, VehicleTemplate] = {
    name: VehicleTemplate.from_shape(name, shape) for name, shape in SHAPES.items()
}


def templates_to_json(templates: dict[str, VehicleTemplate]) -> dict[str, Any]:
    """Templates → the contract's JSON document (extents added as optional fields)."""
    return {
        "classes": {
            name: {
                "keypoints": t.keypoints.tolist(),
                "std": t.std.tolist(),
                "length_m": t.length_m,
                "width_m": t.width_m,
                "height_m": t.height_m,
            }
            for name, t in templates.items()
        }
    }


def templates_from_json(doc: Any) -> dict[str, VehicleTemplate]:
    """Parse the contract's template document; errors name the class and field at fault.

    ``std`` is optional (defaults to the built-in spread model); the extents default to
    the keypoints' bounding box.
    """
    if not isinstance(doc, dict) or not isinstance(doc.get("classes"), dict):
        raise CalibrationError('template file: expected an object {"classes": {...}}')
    out: dict[str, VehicleTemplate] = {}
    for name, entry in doc["classes"].items():
        if not isinstance(entry, dict) or "keypoints" not in entry:
            raise CalibrationError(f"template {name!r}: missing 'keypoints'")
        try:
            kp = np.asarray(entry["keypoints"], dtype=np.float64)
            std = (
                np.asarray(entry["std"], dtype=np.float64)
                if "std" in entry
                else _CLASS_SPREAD * np.abs(kp) + _STD_FLOOR_M
            )
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"template {name!r}: not numeric: {exc}") from exc
        if kp.shape != (NUM_KEYPOINTS, 3):
            raise CalibrationError(
                f"template {name!r}: keypoints expected shape (12, 3), got {kp.shape}"
            )
        extent = kp.max(axis=0) - kp.min(axis=0)
        out[name] = VehicleTemplate(
            cls=name,
            keypoints=kp,
            std=std,
            length_m=float(entry.get("length_m", extent[1])),
            width_m=float(entry.get("width_m", extent[0])),
            height_m=float(entry.get("height_m", kp[:, 2].max())),
        )
    if not out:
        raise CalibrationError("template file: 'classes' is empty")
    return out


def load_templates(path: str | Path) -> dict[str, VehicleTemplate]:
    """Read a template file (contract format)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError as exc:
        raise CalibrationError(f"template file not found: {p}") from exc
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"template file {p}: invalid JSON: {exc}") from exc
    return templates_from_json(doc)


def save_templates(templates: dict[str, VehicleTemplate], path: str | Path) -> None:
    """Write templates in the contract's JSON format."""
    Path(path).write_text(json.dumps(templates_to_json(templates), indent=2))
