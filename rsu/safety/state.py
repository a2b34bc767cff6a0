"""Road users at one instant on the ground plane: the safety stage's input.

One validated dataclass of parallel numpy arrays (supervision style): every field has N rows,
shapes are checked in ``__post_init__`` with expected-vs-actual messages, and the object is
indexable by a boolean mask, an integer index array or a slice.

Frames and conventions (all SI):

- positions ``xy`` in metres on the ground plane z = 0 of the scene frame (DESIGN.md);
- velocities ``v`` in m/s and accelerations ``a`` in m/s², same axes;
- ``heading`` in radians, the direction of the body's forward axis measured counter-clockwise
  from the +x axis, so the forward unit vector is ``(cos h, sin h)``. It describes the
  *body*, not the velocity: a crabbing or reversing road user has a heading that differs from
  its direction of travel. Extents are oriented boxes ``length`` along that axis and ``width``
  across it, centred on ``xy``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from functools import cached_property
from typing import Any

import numpy as np
import numpy.typing as npt

from rsu.errors import InputError

#: Motor vehicles (the calibration templates' classes plus two-wheelers).
VEHICLE_CLASSES: tuple[str, ...] = (
    "car",
    "suv",
    "van",
    "pickup",
    "bus",
    "truck",
    "motorcycle",
    "bicycle",
)
#: Vulnerable road users on foot; pairs with a vehicle give ``pedestrian`` warnings.
PEDESTRIAN_CLASSES: tuple[str, ...] = ("pedestrian",)
ROAD_USER_CLASSES: tuple[str, ...] = VEHICLE_CLASSES + PEDESTRIAN_CLASSES


def stop_times(v: npt.NDArray[np.float64], a: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(N,) s, when a braking road user comes to rest: ``−(v·a)/|a|²`` if ``v·a < 0``, else inf.

    That is the instant the speed under constant acceleration stops falling — exactly zero
    when ``a`` is antiparallel to ``v`` (straight braking); the safety stage holds the user
    there instead of letting it reverse.

    Args:
        v: (N, 2) m/s; a: (N, 2) m/s².
    """
    va = np.einsum("nd,nd->n", v, a)
    aa = np.einsum("nd,nd->n", a, a)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where((va < 0.0) & (aa > 0.0), -va / aa, np.inf)


@dataclass(frozen=True)
class RoadUsers:
    """N road users at one instant.

    The arrays are read-only copies of the inputs. Derived per-user quantities (speed,
    forward axis, braking stop time, pedestrian mask) are computed once per object and cached.

    Attributes:
        id: (N,) int, unique track ids.
        cls: (N,) str, one of :data:`ROAD_USER_CLASSES`.
        xy: (N, 2) m, box centre on the ground plane.
        v: (N, 2) m/s, velocity over ground.
        a: (N, 2) m/s², acceleration over ground.
        heading: (N,) rad, body forward axis, counter-clockwise from +x.
        length: (N,) m, box extent along the heading (> 0).
        width: (N,) m, box extent across the heading (> 0).
        speed_std: (N,) m/s ≥ 0, the σ of each user's speed from its filter (inf: unknown);
            None: zeros (the velocities are taken as exact).
    """

    id: npt.NDArray[np.int64]
    cls: npt.NDArray[np.str_]
    xy: npt.NDArray[np.float64]
    v: npt.NDArray[np.float64]
    a: npt.NDArray[np.float64]
    heading: npt.NDArray[np.float64]
    length: npt.NDArray[np.float64]
    width: npt.NDArray[np.float64]
    speed_std: npt.NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        # Copies, so that a caller mutating its arrays later cannot change this object.
        ids = np.array(self.id)
        if ids.ndim != 1:
            raise InputError(f"RoadUsers.id: expected shape (N,), got {ids.shape}")
        if ids.size and not np.issubdtype(ids.dtype, np.integer):
            raise InputError(f"RoadUsers.id: expected integers, got dtype {ids.dtype}")
        n = ids.shape[0]
        object.__setattr__(self, "id", ids.astype(np.int64))
        cls = np.array(self.cls, dtype=str)
        if n == 0 and cls.size == 0:
            cls = cls.reshape(0)
        if cls.shape != (n,):
            raise InputError(f"RoadUsers.cls: expected shape ({n},), got {cls.shape}")
        unknown = sorted(set(cls.tolist()) - set(ROAD_USER_CLASSES))
        if unknown:
            raise InputError(
                f"RoadUsers.cls: unknown class(es) {unknown}; valid: {list(ROAD_USER_CLASSES)}"
            )
        object.__setattr__(self, "cls", cls)
        for name, shape in (
            ("xy", (n, 2)),
            ("v", (n, 2)),
            ("a", (n, 2)),
            ("heading", (n,)),
            ("length", (n,)),
            ("width", (n,)),
        ):
            arr = np.array(getattr(self, name), dtype=np.float64)
            if n == 0 and arr.size == 0:
                arr = arr.reshape(shape)
            if arr.shape != shape:
                raise InputError(f"RoadUsers.{name}: expected shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise InputError(f"RoadUsers.{name}: contains NaN or infinite values")
            object.__setattr__(self, name, arr)
        sd = np.zeros(n) if self.speed_std is None else np.array(self.speed_std, np.float64)
        if n == 0 and sd.size == 0:
            sd = sd.reshape(0)
        if sd.shape != (n,):
            raise InputError(f"RoadUsers.speed_std: expected shape ({n},), got {sd.shape}")
        if np.any(np.isnan(sd)) or np.any(sd < 0):
            raise InputError("RoadUsers.speed_std: must be >= 0 m/s (inf: unknown), not NaN")
        object.__setattr__(self, "speed_std", sd)
        if n and (np.any(self.length <= 0) or np.any(self.width <= 0)):
            raise InputError("RoadUsers.length/width: extents must be > 0 m")
        if np.unique(ids).size != n:
            raise InputError("RoadUsers.id: ids must be unique")
        # the object is frozen: freeze its (private copies of the) arrays as well
        for f in fields(self):
            getattr(self, f.name).flags.writeable = False

    @classmethod
    def empty(cls) -> RoadUsers:
        """No road users."""
        z = np.zeros(0)
        return cls(
            id=np.zeros(0, dtype=np.int64),
            cls=np.zeros(0, dtype=str),
            xy=np.zeros((0, 2)),
            v=np.zeros((0, 2)),
            a=np.zeros((0, 2)),
            heading=z,
            length=z,
            width=z,
        )

    def __len__(self) -> int:
        return int(self.id.shape[0])

    def __getitem__(self, index: Any) -> RoadUsers:
        """Subset by boolean mask (N,), integer index array or slice; always a RoadUsers."""
        if isinstance(index, (int, np.integer)):
            index = [int(index)]
        if isinstance(index, np.ndarray) and index.dtype == bool and index.shape != (len(self),):
            raise InputError(f"RoadUsers mask: expected shape ({len(self)},), got {index.shape}")
        return RoadUsers(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @cached_property
    def speed(self) -> npt.NDArray[np.float64]:
        """(N,) m/s, speed over ground."""
        return np.hypot(self.v[:, 0], self.v[:, 1])

    @cached_property
    def stop_time(self) -> npt.NDArray[np.float64]:
        """(N,) s, when each user would come to rest braking as now (:func:`stop_times`)."""
        return stop_times(self.v, self.a)

    @cached_property
    def is_pedestrian(self) -> npt.NDArray[np.bool_]:
        """(N,) bool, True for :data:`PEDESTRIAN_CLASSES`."""
        return np.isin(self.cls, PEDESTRIAN_CLASSES)

    @cached_property
    def forward(self) -> npt.NDArray[np.float64]:
        """(N, 2) unit vectors along the body axis."""
        return np.stack([np.cos(self.heading), np.sin(self.heading)], axis=1)

    def travel_direction(self, min_speed: float = 0.5) -> npt.NDArray[np.float64]:
        """(N,) rad, direction of travel; the body heading where speed < ``min_speed`` m/s."""
        moving = self.speed >= min_speed
        return np.where(moving, np.arctan2(self.v[:, 1], self.v[:, 0]), self.heading)

    def corners(self) -> npt.NDArray[np.float64]:
        """(N, 4, 2) m, box corners counter-clockwise: front-right, front-left, rear-left,
        rear-right."""
        f = self.forward
        left = np.stack([-f[:, 1], f[:, 0]], axis=1)
        hl = (0.5 * self.length)[:, None]
        hw = (0.5 * self.width)[:, None]
        signs = np.array([[1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=np.float64)
        return (
            self.xy[:, None, :]
            + signs[None, :, 0:1] * (hl * f)[:, None, :]
            + signs[None, :, 1:2] * (hw * left)[:, None, :]
        )
