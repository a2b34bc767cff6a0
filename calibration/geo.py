"""Geo-referencing: the scene frame (metres) ↔ WGS84 latitude/longitude.

The scene frame of DESIGN.md is a local flat frame (x right of the optical axis' horizontal
projection, y along it, z up, ground at z = 0). It is tied to the Earth through a *local
tangent plane*: the topocentric East-North-Up (ENU) frame of PROJ (``+proj=topocentric``) at
an origin ``(lat0, lon0, h0)``. A 2-D similarity places the scene in that plane::

    (E, N) = scale · A(azimuth) · (x, y) + (e0, n0),
    A(az) = [[cos az, sin az], [-sin az, cos az]]

so the scene's +y axis has the compass bearing ``azimuth`` (clockwise from north) and +x the
bearing ``azimuth + 90°``. The topocentric frame is exact on the ellipsoid at every point of
the Earth (no projection zones, no scale distortion beyond the plane's own curvature), so it
behaves the same at a UTM zone edge, across the antimeridian, and at high latitude.

Two ways to build a :class:`GeoReference`:

* :meth:`GeoReference.from_camera_position` — the camera's latitude/longitude and the bearing
  of its optical axis: the scene origin (on the ground below the camera) *is* the tangent
  point, no offset, unit scale;
* :meth:`GeoReference.from_control_points` — ≥ 2 ground points known both in the scene and
  in latitude/longitude: a least-squares 2-D rigid fit (rotation + translation) in the tangent
  plane at their centroid, optionally with scale; the fitted scale and the residuals are
  reported either way.

Heights: 2-column inputs are ground points. A scene point (x, y) maps to the ENU point
(E, N, U = 0) — a point of the tangent plane, which lies above the ellipsoid by about
d²/(2R) (8 cm at 1 km). Going back, a latitude/longitude without height is taken as the
point of the tangent plane on that ellipsoid normal, so the two directions are exact inverses.
3-column inputs carry the scene z / the ellipsoidal height explicitly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import Geod, Transformer

from calibration.errors import CalibrationError

FloatArray = NDArray[np.float64]

#: WGS84 semi-major axis (m) and flattening — the ellipsoid of GPS/J3224 positions.
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

_GEOD = Geod(ellps="WGS84")
#: Fixed-point steps that put a height-less lat/lon onto the tangent plane (U = 0). Each
#: step shrinks the error by ~ the plane's tilt against the local normal (d/R), so two reach
#: sub-micrometre at 10 km.
_PLANE_STEPS = 3
#: Distance below which two control points count as coincident (m).
_MIN_SPREAD_M = 1e-3


def _as_points(a: ArrayLike, name: str, dims: tuple[int, ...] = (2, 3)) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] in dims:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] not in dims:
        want = " or ".join(f"(N, {d})" for d in dims)
        raise CalibrationError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{name}: contains NaN or infinite values")
    return arr


def _check_latlon(latlon: FloatArray, name: str) -> None:
    if np.any(np.abs(latlon[:, 0]) > 90.0):
        raise CalibrationError(f"{name}: latitude outside [-90, 90] degrees")


def _bearing_matrix(azimuth_deg: float) -> FloatArray:
    """(2, 2) scene (x, y) → (E, N) rotation for a scene +y axis at ``azimuth_deg``."""
    a = math.radians(azimuth_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, s], [-s, c]])


def meridian_radius(lat_deg: float) -> float:
    """WGS84 meridian radius of curvature M(φ) = a(1−e²)/(1−e² sin²φ)^{3/2}, metres."""
    s = math.sin(math.radians(lat_deg))
    return WGS84_A * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s * s) ** 1.5


def mean_position(latlon: ArrayLike) -> tuple[float, float]:
    """Mean (lat, lon) in degrees of (N, 2) positions, safe across the antimeridian.

    Averages unit vectors on the sphere rather than raw longitudes (which would put the mean
    of 179.9° and -179.9° at 0°). Good enough for choosing a tangent point.
    """
    ll = _as_points(latlon, "latlon", dims=(2,))
    _check_latlon(ll, "latlon")
    lat_r, lon_r = np.radians(ll[:, 0]), np.radians(ll[:, 1])
    v = np.column_stack(
        [np.cos(lat_r) * np.cos(lon_r), np.cos(lat_r) * np.sin(lon_r), np.sin(lat_r)]
    ).mean(axis=0)
    lat0 = math.degrees(math.atan2(v[2], math.hypot(v[0], v[1])))
    lon0 = math.degrees(math.atan2(v[1], v[0]))
    return lat0, lon0


@dataclass(frozen=True)
class GeoReference:
    """Scene frame ↔ WGS84 through the tangent plane at ``(lat0, lon0, h0)``.

    Attributes:
        lat0, lon0: tangent-plane origin, degrees (WGS84).
        h0: ellipsoidal height of the origin, metres (the ground's, not the camera's).
        azimuth_deg: compass bearing of the scene +y axis, degrees clockwise from north.
        scale: scene metres → tangent-plane metres (1 unless a scaled fit was asked for).
        offset_en: (2,) tangent-plane position (E, N) of the scene origin, metres.
        rmse_m: RMS residual of the control-point fit, metres (None when not fitted).
        fitted_scale: the least-squares scale of the control points, reported even when the
            applied ``scale`` is held at 1 — far from 1 means wrong scene units or bad points.
    """

    lat0: float
    lon0: float
    h0: float = 0.0
    azimuth_deg: float = 0.0
    scale: float = 1.0
    offset_en: tuple[float, float] = (0.0, 0.0)
    rmse_m: float | None = None
    fitted_scale: float | None = None

    def __post_init__(self) -> None:
        values = {
            "lat0": self.lat0,
            "lon0": self.lon0,
            "h0": self.h0,
            "azimuth_deg": self.azimuth_deg,
            "scale": self.scale,
        }
        for name, value in values.items():
            if not math.isfinite(float(value)):
                raise CalibrationError(f"{name}: must be finite, got {value}")
        if abs(self.lat0) > 90.0:
            raise CalibrationError(f"lat0: must be within [-90, 90] degrees, got {self.lat0}")
        if self.scale <= 0:
            raise CalibrationError(f"scale: must be positive, got {self.scale}")
        off = tuple(np.asarray(self.offset_en, dtype=np.float64).reshape(-1).tolist())
        if len(off) != 2 or not all(math.isfinite(v) for v in off):
            raise CalibrationError(f"offset_en: expected two finite numbers, got {self.offset_en}")
        object.__setattr__(self, "offset_en", off)
        # Keep longitudes in [-180, 180] and azimuths in [0, 360) (only wrapped when outside,
        # so values already in range survive bit-exactly).
        lon = float(self.lon0)
        if not -180.0 <= lon <= 180.0:
            lon = (lon + 180.0) % 360.0 - 180.0
        object.__setattr__(self, "lon0", lon)
        az = float(self.azimuth_deg)
        if not 0.0 <= az < 360.0:
            az %= 360.0
        object.__setattr__(self, "azimuth_deg", az)

    # --- construction -------------------------------------------------------------------
    @classmethod
    def from_camera_position(
        cls, lat: float, lon: float, azimuth_deg: float, alt: float = 0.0
    ) -> GeoReference:
        """Reference from the camera's position and the bearing of its optical axis.

        Args:
            lat, lon: the camera's (= the scene origin's) WGS84 position, degrees.
            azimuth_deg: compass bearing of the optical axis' horizontal projection (the
                scene +y axis), degrees clockwise from north.
            alt: ellipsoidal height of the *ground* below the camera, metres.
        """
        return cls(lat0=lat, lon0=lon, h0=alt, azimuth_deg=azimuth_deg)

    @classmethod
    def from_control_points(
        cls,
        scene_xy: ArrayLike,
        latlon: ArrayLike,
        *,
        estimate_scale: bool = False,
        alt: float = 0.0,
    ) -> GeoReference:
        """Least-squares similarity from ≥ 2 ground points known in both frames.

        Args:
            scene_xy: (N, 2) ground points in the scene frame, metres.
            latlon: (N, 2) the same points' latitude, longitude, degrees (WGS84).
            estimate_scale: also fit a scale (otherwise held at 1; the fitted value is still
                reported as ``fitted_scale``).
            alt: ellipsoidal height of the ground, metres.

        The tangent-plane origin is the control points' mean position; rotation and
        translation (and scale) minimise the sum of squared plane distances (the closed form
        of Umeyama 1991 in 2-D).

        Raises:
            CalibrationError: fewer than 2 points, shape mismatch, NaN, coincident points.
        """
        xy = _as_points(scene_xy, "scene_xy", dims=(2,))
        ll = _as_points(latlon, "latlon", dims=(2,))
        _check_latlon(ll, "latlon")
        if len(xy) != len(ll):
            raise CalibrationError(
                f"scene_xy and latlon: need the same number of points, got {len(xy)} and {len(ll)}"
            )
        if len(xy) < 2:
            raise CalibrationError(f"control points: need at least 2, got {len(xy)}")
        lat0, lon0 = mean_position(ll)
        plane = cls(lat0=lat0, lon0=lon0, h0=alt)
        en = plane.to_scene(ll)  # identity similarity: scene coordinates = (E, N)

        mx, me = xy.mean(axis=0), en.mean(axis=0)
        dx, de = xy - mx, en - me
        spread_x = float(np.sum(dx**2))
        if math.sqrt(spread_x / len(xy)) < _MIN_SPREAD_M:
            raise CalibrationError("scene_xy: control points coincide; need two distinct points")
        if math.sqrt(float(np.sum(de**2)) / len(ll)) < _MIN_SPREAD_M:
            raise CalibrationError("latlon: control points coincide; need two distinct points")
        # Cross-covariance terms: rotation angle θ (counter-clockwise scene → EN) maximises
        # Σ de·Rot(θ)dx, i.e. θ = atan2(Σ dx×de, Σ dx·de).
        dot = float(np.sum(dx[:, 0] * de[:, 0] + dx[:, 1] * de[:, 1]))
        cross = float(np.sum(dx[:, 0] * de[:, 1] - dx[:, 1] * de[:, 0]))
        theta = math.atan2(cross, dot)
        fitted_scale = math.hypot(dot, cross) / spread_x
        scale = fitted_scale if estimate_scale else 1.0
        azimuth = -math.degrees(theta)
        rot = _bearing_matrix(azimuth)
        offset = me - scale * rot @ mx
        resid = en - (scale * xy @ rot.T + offset)
        rmse = float(np.sqrt(np.mean(np.sum(resid**2, axis=1))))
        return cls(
            lat0=lat0,
            lon0=lon0,
            h0=alt,
            azimuth_deg=azimuth,
            scale=scale,
            offset_en=(float(offset[0]), float(offset[1])),
            rmse_m=rmse,
            fitted_scale=fitted_scale,
        )

    # --- the tangent plane --------------------------------------------------------------
    # cached_property writes the instance __dict__ directly, so it works on a frozen
    # dataclass; building a PROJ pipeline costs ~1 ms, so it is done once per reference.
    @cached_property
    def _topo(self) -> Transformer:
        """PROJ pipeline: (lon, lat, h) degrees/metres → topocentric (E, N, U) metres."""
        return Transformer.from_pipeline(
            "+proj=pipeline"
            " +step +proj=unitconvert +xy_in=deg +xy_out=rad"
            " +step +proj=cart +ellps=WGS84"
            f" +step +proj=topocentric +ellps=WGS84 +lat_0={float(self.lat0)!r}"
            f" +lon_0={float(self.lon0)!r} +h_0={float(self.h0)!r}"
        )

    @cached_property
    def _rot(self) -> FloatArray:
        return _bearing_matrix(self.azimuth_deg)

    def scene_to_enu(self, xy: ArrayLike) -> FloatArray:
        """(N, 2) scene points (m) → (N, 2) tangent-plane (E, N) (m)."""
        xy = _as_points(xy, "xy", dims=(2,))
        return self.scale * xy @ self._rot.T + np.asarray(self.offset_en)

    def enu_to_scene(self, en: ArrayLike) -> FloatArray:
        """(N, 2) tangent-plane (E, N) (m) → (N, 2) scene points (m)."""
        en = _as_points(en, "en", dims=(2,))
        return (en - np.asarray(self.offset_en)) @ self._rot / self.scale

    # --- scene ↔ WGS84 ------------------------------------------------------------------
    def to_latlon(self, xy: ArrayLike) -> FloatArray:
        """Scene points → WGS84.

        Args:
            xy: (N, 2) ground points (x, y) or (N, 3) points (x, y, z), scene metres.

        Returns:
            (N, 2) latitude, longitude in degrees, or (N, 3) latitude, longitude, ellipsoidal
            height (m) for (N, 3) input. Longitudes are in [-180, 180].
        """
        pts = _as_points(xy, "xy")
        en = self.scene_to_enu(pts[:, :2])
        up = pts[:, 2] * self.scale if pts.shape[1] == 3 else np.zeros(len(pts))
        lon, lat, h = self._topo.transform(en[:, 0], en[:, 1], up, direction="INVERSE")
        lat, lon, h = np.asarray(lat), np.asarray(lon), np.asarray(h)
        if pts.shape[1] == 3:
            return np.column_stack([lat, lon, h])
        return np.column_stack([lat, lon])

    def to_scene(self, latlon: ArrayLike) -> FloatArray:
        """WGS84 → scene points.

        Args:
            latlon: (N, 2) latitude, longitude in degrees — taken as ground points on the
                scene plane — or (N, 3) latitude, longitude, ellipsoidal height (m).

        Returns:
            (N, 2) scene (x, y) metres for (N, 2) input, (N, 3) (x, y, z) for (N, 3) input.
        """
        ll = _as_points(latlon, "latlon")
        _check_latlon(ll, "latlon")
        lat, lon = ll[:, 0], ll[:, 1]
        if ll.shape[1] == 3:
            e, n, u = self._topo.transform(lon, lat, ll[:, 2])
            xy = self.enu_to_scene(np.column_stack([e, n]))
            return np.column_stack([xy, np.asarray(u) / self.scale])
        # Find the height that puts the point on the tangent plane (U = 0): U changes almost
        # one-for-one with the height along the (nearly vertical) ellipsoid normal.
        h = np.full(len(ll), float(self.h0))
        for _ in range(_PLANE_STEPS):
            e, n, u = self._topo.transform(lon, lat, h)
            h = h - np.asarray(u)
        e, n, _ = self._topo.transform(lon, lat, h)
        return self.enu_to_scene(np.column_stack([e, n]))

    # --- directions ---------------------------------------------------------------------
    def heading_to_bearing(self, heading_rad: ArrayLike, xy: ArrayLike | None = None) -> Any:
        """Scene heading → compass bearing.

        Args:
            heading_rad: scalar or (N,) headings in the scene frame, radians counter-clockwise
                from the scene +x axis (the convention of ``rsu.localize``).
            xy: optional (N, 2) scene positions where the headings apply. Without them the
                bearing is relative to north at the tangent point; with them the meridian
                convergence between the origin and each point is accounted for (it is
                ~0.01° per km at 45° latitude).

        Returns:
            bearings in degrees clockwise from true north, in [0, 360); a float for scalar
            input, else an (N,) array.
        """
        hd = np.asarray(heading_rad, dtype=np.float64)
        scalar = hd.ndim == 0
        hd = np.atleast_1d(hd)
        if not np.all(np.isfinite(hd)):
            raise CalibrationError("heading_rad: contains NaN or infinite values")
        d_en = np.column_stack([np.cos(hd), np.sin(hd)]) @ self._rot.T
        if xy is None:
            bearing = np.degrees(np.arctan2(d_en[:, 0], d_en[:, 1]))
        else:
            pts = _as_points(xy, "xy", dims=(2,))
            if len(pts) != len(hd):
                raise CalibrationError(
                    f"xy: expected {len(hd)} positions for {len(hd)} headings, got {len(pts)}"
                )
            # Bearing of the geodesic from the point to a point 1 m along the heading.
            step = 1.0 / self.scale
            ahead = pts + step * np.column_stack([np.cos(hd), np.sin(hd)])
            a = self.to_latlon(pts)
            b = self.to_latlon(ahead)
            bearing, _, _ = _GEOD.inv(a[:, 1], a[:, 0], b[:, 1], b[:, 0])
            bearing = np.asarray(bearing, dtype=np.float64)
        bearing = np.mod(bearing, 360.0)
        bearing = np.where(bearing >= 360.0, 0.0, bearing)
        return float(bearing[0]) if scalar else bearing

    def bearing_to_heading(self, bearing_deg: ArrayLike) -> Any:
        """Inverse of :meth:`heading_to_bearing` at the tangent point: degrees → radians
        counter-clockwise from the scene +x axis, in (-π, π]."""
        b = np.radians(np.asarray(bearing_deg, dtype=np.float64) - self.azimuth_deg)
        # Bearing b relative to the scene +y axis, clockwise → heading π/2 − b.
        h = np.pi / 2.0 - b
        h = np.arctan2(np.sin(h), np.cos(h))
        return float(h) if np.ndim(h) == 0 else h

    # --- serialisation ------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of the reference."""
        return {
            "lat0": float(self.lat0),
            "lon0": float(self.lon0),
            "h0": float(self.h0),
            "azimuth_deg": float(self.azimuth_deg),
            "scale": float(self.scale),
            "offset_en": [float(v) for v in self.offset_en],
            "rmse_m": self.rmse_m,
            "fitted_scale": self.fitted_scale,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GeoReference:
        """Inverse of :meth:`to_dict`; a missing or malformed field raises CalibrationError."""
        try:
            rmse = d.get("rmse_m")
            fitted = d.get("fitted_scale")
            return cls(
                lat0=float(d["lat0"]),
                lon0=float(d["lon0"]),
                h0=float(d.get("h0", 0.0)),
                azimuth_deg=float(d.get("azimuth_deg", 0.0)),
                scale=float(d.get("scale", 1.0)),
                offset_en=tuple(float(v) for v in d.get("offset_en", (0.0, 0.0))),
                rmse_m=None if rmse is None else float(rmse),
                fitted_scale=None if fitted is None else float(fitted),
            )
        except KeyError as exc:
            raise CalibrationError(f"geo reference: missing field {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"geo reference: malformed field: {exc}") from exc
