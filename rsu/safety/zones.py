"""Zones: polygons on the ground plane with priorities and lane rules.

Seed 002 splits the road ahead of a vehicle into an emergency region and left/right regions,
the emergency one taking priority. A roadside unit sees a fixed scene, so the regions become
arbitrary polygons in metres with an integer priority (the highest wins where zones overlap),
and each may carry the rules of the lane it covers: a speed limit, a direction of travel and
whether it is a live lane (where a stopped vehicle is a hazard, unlike a shoulder or a bay).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from rsu.errors import ConfigError, InputError

FloatArray = npt.NDArray[np.float64]


def _ray_crossings(pts: FloatArray, a: FloatArray, b: FloatArray) -> npt.NDArray[np.bool_]:
    """(N, E) bool: the ray from each point towards +x crosses edge a→b (E edges)."""
    px, py = pts[:, 0:1], pts[:, 1:2]
    # only edges straddling the horizontal line through the point can cross it
    straddle = (a[None, :, 1] > py) != (b[None, :, 1] > py)
    with np.errstate(invalid="ignore", divide="ignore"):
        x_cross = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
            b[None, :, 1] - a[None, :, 1]
        )
    return straddle & (px < x_cross)


def points_in_polygon(xy: npt.ArrayLike, polygon: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """(N,) bool, even-odd test of points (N, 2) m against a polygon (K, 2) m.

    Vectorised over points and edges (N × K); points exactly on an edge may go either way.
    """
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=np.float64)
    hits = _ray_crossings(pts, poly, np.roll(poly, -1, axis=0))
    return (np.count_nonzero(hits, axis=1) % 2) == 1


@dataclass(frozen=True)
class Zone:
    """One zone.

    Attributes:
        name: unique label, reported in warnings.
        polygon: (K, 2) m, vertices on the ground plane (K ≥ 3, either winding).
        priority: where zones overlap the highest priority wins (ties: first listed).
        speed_limit_mps: m/s, or None for no speeding rule.
        direction_rad: rad, lane direction of travel counter-clockwise from +x, or None for
            no wrong-way rule.
        live_lane: True where a stopped vehicle obstructs traffic.
    """

    name: str
    polygon: FloatArray
    priority: int = 0
    speed_limit_mps: float | None = None
    direction_rad: float | None = None
    live_lane: bool = False
    _bbox: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        poly = np.array(self.polygon, dtype=np.float64)
        if poly.ndim != 2 or poly.shape[1] != 2 or poly.shape[0] < 3:
            raise InputError(f"zone {self.name!r}: polygon must be (K>=3, 2), got {poly.shape}")
        if not np.all(np.isfinite(poly)):
            raise InputError(f"zone {self.name!r}: polygon has NaN or infinite vertices")
        x, y = poly[:, 0], poly[:, 1]
        area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        if area <= 1e-9:
            raise InputError(f"zone {self.name!r}: polygon has zero area")
        if self.speed_limit_mps is not None and not self.speed_limit_mps > 0:
            raise InputError(f"zone {self.name!r}: speed_limit_mps must be > 0")
        object.__setattr__(self, "polygon", poly)
        object.__setattr__(self, "_bbox", np.concatenate([poly.min(axis=0), poly.max(axis=0)]))

    @classmethod
    def rectangle(
        cls,
        name: str,
        center: Sequence[float],
        length: float,
        width: float,
        direction_rad: float = 0.0,
        **rules: object,
    ) -> Zone:
        """A rectangular lane piece ``length`` m along ``direction_rad``, ``width`` m across.

        The lane direction of travel is the rectangle's axis; ``rules`` are the remaining
        :class:`Zone` fields (priority, speed_limit_mps, live_lane).
        """
        c = np.asarray(center, dtype=np.float64)
        f = np.array([np.cos(direction_rad), np.sin(direction_rad)])
        n = np.array([-f[1], f[0]])
        hl, hw = 0.5 * length, 0.5 * width
        poly = np.stack(
            [c + hl * f - hw * n, c + hl * f + hw * n, c - hl * f + hw * n, c - hl * f - hw * n]
        )
        return cls(name=name, polygon=poly, direction_rad=direction_rad, **rules)  # type: ignore[arg-type]

    def contains(self, xy: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """(N,) bool for points (N, 2) m."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        lo, hi = self._bbox[:2], self._bbox[2:]
        inside_box = np.all((pts >= lo) & (pts <= hi), axis=1)
        out = np.zeros(pts.shape[0], dtype=bool)
        if np.any(inside_box):
            out[inside_box] = points_in_polygon(pts[inside_box], self.polygon)
        return out


class ZoneMap:
    """An ordered set of zones; assigns each point to its highest-priority zone."""

    def __init__(self, zones: Sequence[Zone] = ()) -> None:
        names = [z.name for z in zones]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"zones: duplicate zone names {dup}")
        self._zones: tuple[Zone, ...] = tuple(zones)
        # all edges of all zones in one array, so that one pass tests every zone
        if self._zones:
            a = np.concatenate([z.polygon for z in self._zones])
            b = np.concatenate([np.roll(z.polygon, -1, axis=0) for z in self._zones])
            self._edge_a, self._edge_b = a, b
            sizes = [len(z.polygon) for z in self._zones]
            self._edge_start = np.cumsum([0, *sizes[:-1]])
            self._priority = np.array([z.priority for z in self._zones], dtype=np.float64)

    @property
    def zones(self) -> tuple[Zone, ...]:
        return self._zones

    def __len__(self) -> int:
        return len(self._zones)

    def assign(self, xy: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """(N,) int, index of the highest-priority zone containing each point (N, 2) m;
        −1 outside every zone."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if not self._zones or pts.shape[0] == 0:
            return np.full(pts.shape[0], -1, dtype=np.int64)
        hits = _ray_crossings(pts, self._edge_a, self._edge_b).astype(np.int64)
        inside = (np.add.reduceat(hits, self._edge_start, axis=1) % 2) == 1  # (N, Z)
        # highest priority; ties go to the first listed (argmax returns the first maximum)
        score = np.where(inside, self._priority[None, :], -np.inf)
        best = np.argmax(score, axis=1)
        return np.where(inside.any(axis=1), best, -1).astype(np.int64)
