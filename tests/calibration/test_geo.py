"""Scene frame ↔ WGS84: round trips, known answers against the WGS84 ellipsoid and against
pyproj's independent geodesic solver (Karney), and the control-point similarity fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pyproj import Geod

from calibration.errors import CalibrationError
from calibration.geo import GeoReference, mean_position, meridian_radius

GEOD = Geod(ellps="WGS84")
# WGS84 defining constants, restated here so the known answers do not lean on the module.
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def meridian_radius_m(lat_deg: float) -> float:
    s = math.sin(math.radians(lat_deg))
    return WGS84_A * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s * s) ** 1.5


# (lat, lon): equator, mid-latitudes both hemispheres, just west of the UTM 31/32 zone edge
# at 6° E, the antimeridian, high Arctic (Svalbard), and near the South Pole.
SITES = [
    (0.0, 10.0),
    (45.0, -93.0),
    (-33.9, 151.2),
    (48.0, 5.9995),
    (-16.0, 179.9995),
    (78.2, 15.6),
    (-89.0, 30.0),
]


def ring(radius: float, n: int = 16) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return radius * np.column_stack([np.cos(a), np.sin(a)])


@pytest.mark.parametrize(("lat", "lon"), SITES)
@pytest.mark.parametrize("azimuth", [0.0, 71.0, 250.0])
def test_round_trip_within_1cm_at_1km(lat: float, lon: float, azimuth: float) -> None:
    ref = GeoReference.from_camera_position(lat, lon, azimuth, alt=250.0)
    xy = np.vstack([ring(1000.0), [[0.0, 0.0], [3.0, 4.0]]])
    ll = ref.to_latlon(xy)
    assert ll.shape == (len(xy), 2)
    back = ref.to_scene(ll)
    assert np.max(np.linalg.norm(back - xy, axis=1)) <= 0.01  # the acceptance: 1 cm
    assert np.max(np.linalg.norm(back - xy, axis=1)) <= 1e-6  # what it actually does
    # and the other way round, degrees
    again = ref.to_latlon(back)
    dlon = (again[:, 1] - ll[:, 1] + 180.0) % 360.0 - 180.0
    assert np.max(np.abs(again[:, 0] - ll[:, 0])) < 1e-10
    assert np.max(np.abs(dlon)) < 1e-9


@pytest.mark.parametrize(("lat", "lon"), SITES)
def test_distances_and_bearings_match_geodesics(lat: float, lon: float) -> None:
    """Against pyproj.Geod (Karney's geodesics, independent of the topocentric pipeline): a
    scene point at 1 km lies 1 km away (the tangent-plane chord and the geodesic differ by
    d³/3R² ≈ 8 µm) at the bearing the scene axes imply."""
    az0 = 33.0
    ref = GeoReference.from_camera_position(lat, lon, az0)
    xy = ring(1000.0, 12)
    ll = ref.to_latlon(xy)
    fwd, _, dist = GEOD.inv(np.full(12, lon), np.full(12, lat), ll[:, 1], ll[:, 0])
    np.testing.assert_allclose(dist, 1000.0, atol=0.01)
    # Scene direction angle a (ccw from +x) has bearing az0 + 90° − a.
    expected = az0 + 90.0 - np.degrees(np.arctan2(xy[:, 1], xy[:, 0]))
    diff = (np.asarray(fwd) - expected + 180.0) % 360.0 - 180.0
    if abs(lat) < 89.0:
        # 1 cm across 1 km ≈ 6e-4°; near the pole the azimuth itself is ill-conditioned.
        assert np.max(np.abs(diff)) < 6e-4


@pytest.mark.parametrize("lat", [0.0, 30.0, 60.0, -75.0])
def test_one_km_north_is_the_meridian_arc(lat: float) -> None:
    """1 km north of a point is Δφ = 1000 m / M(φ) with the WGS84 meridian radius
    M = a(1−e²)/(1−e² sin²φ)^{3/2} (evaluated mid-arc; M varies < 1e-6 relative over 1 km).

    At the equator this is 0.0090437° — the often-quoted 0.008993° is the spherical value for
    R = 6371 km, 0.56 % off, i.e. 5.6 m; the test resolves 1e-7° ≈ 1 cm.
    """
    ref = GeoReference.from_camera_position(lat, 20.0, 0.0)
    got = ref.to_latlon([[0.0, 1000.0]])[0]
    mid = lat + math.degrees(1000.0 / meridian_radius_m(lat)) / 2.0
    expected = lat + math.degrees(1000.0 / meridian_radius_m(mid))
    assert meridian_radius(lat) == pytest.approx(meridian_radius_m(lat), rel=1e-15)
    assert got[0] == pytest.approx(expected, abs=1e-7)
    assert got[1] == pytest.approx(20.0, abs=1e-12)
    if lat == 0.0:
        assert got[0] == pytest.approx(0.0090437, abs=1e-7)
        assert abs(got[0] - 0.008993) > 4e-5  # the spherical figure would fail this test


def test_one_km_east_is_the_prime_vertical_arc() -> None:
    """East: Δλ = d / (N cos φ), N = a / sqrt(1 − e² sin²φ) the prime-vertical radius; the
    tangent-plane point sits d² tanφ / (2N) south of the parallel (the east line is a great
    circle, which curves towards the equator)."""
    lat, d = 52.0, 1000.0
    ref = GeoReference.from_camera_position(lat, 4.0, 0.0)
    got = ref.to_latlon([[d, 0.0]])[0]
    s = math.sin(math.radians(lat))
    n = WGS84_A / math.sqrt(1.0 - WGS84_E2 * s * s)
    dlon = math.degrees(d / (n * math.cos(math.radians(lat))))
    south_m = d**2 * math.tan(math.radians(lat)) / (2.0 * n)
    assert got[1] - 4.0 == pytest.approx(dlon, abs=1e-7)
    assert (lat - got[0]) * math.radians(1.0) * meridian_radius_m(lat) == pytest.approx(
        south_m, abs=0.005
    )


def test_scene_axes_follow_the_azimuth() -> None:
    ref = GeoReference.from_camera_position(10.0, 10.0, 90.0)  # optical axis due east
    ll = ref.to_latlon([[0.0, 100.0], [100.0, 0.0]])
    # +y → east: same latitude (to the great circle's 1e-4 m), larger longitude
    assert ll[0, 0] == pytest.approx(10.0, abs=1e-8)
    assert ll[0, 1] > 10.0
    # +x (right of the axis) → south
    assert ll[1, 0] < 10.0
    assert ll[1, 1] == pytest.approx(10.0, abs=1e-8)


def test_utm_zone_edge_is_seamless() -> None:
    """Two points 1 km apart straddling the 6° E UTM zone edge stay 1 km apart."""
    ref = GeoReference.from_camera_position(48.0, 6.0, 90.0)
    ll = ref.to_latlon([[0.0, -500.0], [0.0, 500.0]])
    assert ll[0, 1] < 6.0 < ll[1, 1]
    _, _, dist = GEOD.inv(ll[0, 1], ll[0, 0], ll[1, 1], ll[1, 0])
    assert dist == pytest.approx(1000.0, abs=0.01)


def test_heights_pass_through() -> None:
    ref = GeoReference.from_camera_position(40.0, -3.0, 10.0, alt=650.0)
    llh = ref.to_latlon([[0.0, 0.0, 0.0], [0.0, 0.0, 12.5], [300.0, 400.0, 2.0]])
    assert llh.shape == (3, 3)
    assert llh[0, 2] == pytest.approx(650.0, abs=1e-6)
    assert llh[1, 2] == pytest.approx(662.5, abs=1e-6)
    # 500 m away the tangent plane is d²/2R ≈ 2 cm above the ellipsoid
    assert llh[2, 2] - 652.0 == pytest.approx(500.0**2 / (2 * 6.37e6), abs=0.005)
    back = ref.to_scene(llh)
    np.testing.assert_allclose(back, [[0, 0, 0], [0, 0, 12.5], [300, 400, 2]], atol=1e-6)


@pytest.mark.parametrize(("lat", "lon"), [(37.0, -122.0), (69.6, 18.9), (-16.0, 179.999)])
def test_control_points_recover_rotation_and_offset(lat: float, lon: float) -> None:
    truth = GeoReference.from_camera_position(lat, lon, 217.0)
    rng = np.random.default_rng(4)
    xy = rng.uniform(-80, 80, (12, 2)) + np.array([0.0, 60.0])
    ll = truth.to_latlon(xy)
    fit = GeoReference.from_control_points(xy, ll)
    # The fit's tangent plane touches at the points' centroid, where north is turned by the
    # meridian convergence (~5e-4° here) against north at the camera: compare there.
    at_centroid = truth.heading_to_bearing(np.array([np.pi / 2]), xy=[xy.mean(axis=0)])[0]
    assert abs(at_centroid - 217.0) < 2e-3
    assert fit.azimuth_deg == pytest.approx(at_centroid, abs=1e-6)
    assert fit.fitted_scale == pytest.approx(1.0, abs=1e-8)
    assert fit.rmse_m < 1e-4
    probe = np.vstack([ring(500.0, 8), [[0.0, 0.0]]])
    a, b = truth.to_latlon(probe), fit.to_latlon(probe)
    _, _, dist = GEOD.inv(a[:, 1], a[:, 0], b[:, 1], b[:, 0])
    assert np.max(dist) < 0.002  # 2 mm at 500 m: same frame
    # the scene origin (the camera) lands on the camera position
    assert b[-1, 0] == pytest.approx(lat, abs=1e-9)


def test_control_points_with_noise_and_scale() -> None:
    truth = GeoReference.from_camera_position(51.5, -0.12, 300.0)
    rng = np.random.default_rng(7)
    xy_m = rng.uniform(-100, 100, (30, 2))
    ll = truth.to_latlon(xy_m)
    xy_ft = xy_m / 0.3048  # a survey in feet
    noisy = xy_ft + rng.normal(0.0, 0.1 / 0.3048, xy_ft.shape)  # 10 cm noise
    rigid = GeoReference.from_control_points(noisy, ll)
    assert rigid.scale == 1.0
    assert rigid.fitted_scale == pytest.approx(0.3048, rel=2e-3)  # reported, not applied
    scaled = GeoReference.from_control_points(noisy, ll, estimate_scale=True)
    assert scaled.scale == pytest.approx(0.3048, rel=2e-3)
    assert scaled.azimuth_deg == pytest.approx(300.0, abs=0.05)
    assert scaled.rmse_m == pytest.approx(0.1 * math.sqrt(2), rel=0.35)
    assert rigid.rmse_m > 10 * scaled.rmse_m  # the wrong-units rigid fit is visibly bad


def test_two_control_points_are_enough() -> None:
    truth = GeoReference.from_camera_position(-23.5, -46.6, 45.0)
    xy = np.array([[0.0, 0.0], [30.0, 40.0]])
    fit = GeoReference.from_control_points(xy, truth.to_latlon(xy))
    at_centroid = truth.heading_to_bearing(np.array([np.pi / 2]), xy=[xy.mean(axis=0)])[0]
    assert fit.azimuth_deg == pytest.approx(at_centroid, abs=1e-6)
    assert fit.azimuth_deg == pytest.approx(45.0, abs=5e-4)
    np.testing.assert_allclose(fit.to_scene(truth.to_latlon(xy)), xy, atol=1e-5)


@pytest.mark.parametrize(
    ("xy", "ll", "match"),
    [
        ([[0.0, 0.0]], [[10.0, 10.0]], "at least 2"),
        ([[0.0, 0.0], [1.0, 1.0]], [[10.0, 10.0]], "same number"),
        ([[5.0, 5.0], [5.0, 5.0]], [[10.0, 10.0], [10.001, 10.0]], "scene_xy.*coincide"),
        ([[0.0, 0.0], [9.0, 1.0]], [[10.0, 10.0], [10.0, 10.0]], "latlon.*coincide"),
        ([[0.0, np.nan], [9.0, 1.0]], [[10.0, 10.0], [10.001, 10.0]], "NaN"),
        ([[0.0, 0.0], [9.0, 1.0]], [[91.0, 10.0], [10.001, 10.0]], "latitude"),
        ([[0.0, 0.0, 0.0], [9.0, 1.0, 0]], [[10.0, 10.0], [10.001, 10.0]], "shape"),
    ],
)
def test_control_point_errors(xy, ll, match: str) -> None:
    with pytest.raises(CalibrationError, match=match):
        GeoReference.from_control_points(xy, ll)


def test_heading_to_bearing() -> None:
    ref = GeoReference.from_camera_position(45.0, 7.0, 30.0)
    assert ref.heading_to_bearing(np.pi / 2) == pytest.approx(30.0)  # along the axis
    assert ref.heading_to_bearing(0.0) == pytest.approx(120.0)  # to its right
    assert ref.heading_to_bearing(np.pi) == pytest.approx(300.0)
    b = ref.heading_to_bearing(np.array([-np.pi / 2, np.radians(120.0)]))
    np.testing.assert_allclose(b, [210.0, 0.0], atol=1e-9)  # 0 not 360
    h = ref.bearing_to_heading(np.array([30.0, 120.0, 210.0]))
    np.testing.assert_allclose(h, [np.pi / 2, 0.0, -np.pi / 2], atol=1e-12)


def test_heading_to_bearing_accounts_for_meridian_convergence() -> None:
    """Meridians converge towards the pole: at a point 1 km east of the origin (northern
    hemisphere) local north is turned γ ≈ Δλ sin φ anticlockwise from the origin's north, so
    a heading along the origin's north reads there as the bearing +γ."""
    lat = 60.0
    ref = GeoReference.from_camera_position(lat, 25.0, 0.0)
    pos = np.array([[1000.0, 0.0]])
    b = ref.heading_to_bearing(np.array([np.pi / 2]), xy=pos)[0]
    dlon = ref.to_latlon(pos)[0, 1] - 25.0
    gamma = dlon * math.sin(math.radians(lat))
    assert ((b + 180.0) % 360.0 - 180.0) == pytest.approx(gamma, abs=2e-5)
    # at the origin both forms agree
    at0 = ref.heading_to_bearing(np.array([0.3]), xy=[[0.0, 0.0]])[0]
    assert at0 == pytest.approx(ref.heading_to_bearing(0.3), abs=1e-6)


def test_dict_round_trip_and_errors() -> None:
    ref = GeoReference.from_control_points(
        [[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], [[1.0, 2.0], [1.0, 2.0001], [1.0001, 2.0]]
    )
    again = GeoReference.from_dict(ref.to_dict())
    assert again == ref
    np.testing.assert_allclose(again.to_latlon([[5.0, 5.0]]), ref.to_latlon([[5.0, 5.0]]))
    with pytest.raises(CalibrationError, match="lat0"):
        GeoReference.from_dict({"lon0": 1.0})
    with pytest.raises(CalibrationError, match="lat0"):
        GeoReference(lat0=95.0, lon0=0.0)
    with pytest.raises(CalibrationError, match="scale"):
        GeoReference(lat0=0.0, lon0=0.0, scale=0.0)


def test_inputs_are_not_mutated_and_bad_shapes_raise() -> None:
    ref = GeoReference.from_camera_position(0.0, 0.0, 0.0)
    xy = np.array([[1.0, 2.0]])
    keep = xy.copy()
    ref.to_latlon(xy)
    np.testing.assert_array_equal(xy, keep)
    with pytest.raises(CalibrationError, match="shape"):
        ref.to_latlon(np.zeros((3, 4)))
    with pytest.raises(CalibrationError, match="NaN"):
        ref.to_scene([[np.nan, 0.0]])


def test_mean_position_across_the_antimeridian() -> None:
    lat, lon = mean_position([[0.0, 179.9], [0.0, -179.9]])
    assert lat == pytest.approx(0.0, abs=1e-9)
    assert abs(lon) == pytest.approx(180.0, abs=1e-9)
