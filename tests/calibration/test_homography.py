"""Ground control points: homography (DLT, RANSAC, refinement), pixel↔metre mapping, cameras
from homographies and from 3-D points, the seed-003 scale check, and degenerate input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.camera import Camera
from calibration.errors import CalibrationError
from calibration.geo import GeoReference
from calibration.homography import (
    GroundHomography,
    calibrate_camera_dlt,
    camera_from_ground_points,
    camera_from_homography,
    decompose_projection,
    distance_check,
    dlt_homography,
    dlt_projection_matrix,
    fit_ground_homography,
    fit_ground_homography_latlon,
    focal_from_homography,
    grid_search_pixels_per_metre,
    ground_to_image,
    image_to_ground,
    percent_errors,
)

# Cameras from a low pole to a high mast, with roll, yaw and an off-centre position.
CAMERAS = [
    dict(f=1000.0, height=6.0, tilt=12.0, roll=0.0, yaw=0.0, cx=640.0, cy=360.0),
    dict(f=1400.0, height=9.0, tilt=22.0, roll=2.5, yaw=35.0, cx=960.0, cy=540.0),
    dict(f=700.0, height=12.0, tilt=35.0, roll=-4.0, yaw=-120.0, cx=320.0, cy=240.0),
]


def make_camera(spec: dict, **kw) -> Camera:
    s = dict(spec)
    s.update(kw)
    for a in ("tilt", "roll", "yaw"):
        s[a] = math.radians(s[a])
    return Camera.from_pose(**s, x=3.0, y=-2.0)


def ground_in_view(cam: Camera, n: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """n ground points 8-60 m in front of the camera that project inside a 2cx × 2cy image."""
    pts, uv = [], []
    pose = cam.pose()
    while len(pts) < n:
        r = rng.uniform(8.0, 60.0)
        a = pose.yaw + rng.uniform(-0.4, 0.4)
        p = np.array([pose.x + r * math.sin(a), pose.y + r * math.cos(a), 0.0])
        q = cam.project(p[None])[0]
        if np.all(np.isfinite(q)) and 0 <= q[0] <= 2 * cam.cx and 0 <= q[1] <= 2 * cam.cy:
            pts.append(p[:2])
            uv.append(q)
    return np.array(pts), np.array(uv)


def unit(h: np.ndarray) -> np.ndarray:
    return h / np.linalg.norm(h)


# ----------------------------------------------------------------------------- DLT, RANSAC
def test_dlt_recovers_a_known_homography() -> None:
    h = np.array([[1.2, 0.1, 30.0], [-0.05, 0.9, -12.0], [1e-3, 2e-4, 1.0]])
    rng = np.random.default_rng(0)
    src = rng.uniform(-100, 100, (9, 2))
    q = np.column_stack([src, np.ones(9)]) @ h.T
    dst = q[:, :2] / q[:, 2:]
    est = dlt_homography(src, dst)
    assert np.min([np.abs(est - unit(h)).max(), np.abs(est + unit(h)).max()]) < 1e-12


@pytest.mark.parametrize("spec", CAMERAS)
def test_exact_recovery_without_noise(spec: dict) -> None:
    cam = make_camera(spec)
    xy, uv = ground_in_view(cam, 12, np.random.default_rng(1))
    hom = fit_ground_homography(uv, xy)
    assert hom.inliers.all()
    assert hom.rmse_px < 1e-8
    truth = unit(cam.ground_homography())  # oriented: depth positive in front
    np.testing.assert_allclose(hom.H, truth, atol=1e-10)
    # pixel → metre on fresh points
    xy2, uv2 = ground_in_view(cam, 50, np.random.default_rng(2))
    np.testing.assert_allclose(hom.image_to_ground(uv2), xy2, atol=1e-7)


def test_four_points_are_enough() -> None:
    cam = make_camera(CAMERAS[1])
    xy, uv = ground_in_view(cam, 4, np.random.default_rng(3))
    hom = fit_ground_homography(uv, xy)
    np.testing.assert_allclose(hom.H, unit(cam.ground_homography()), atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ransac_with_30_percent_outliers(seed: int) -> None:
    cam = make_camera(CAMERAS[1])
    rng = np.random.default_rng(10 + seed)
    xy, uv = ground_in_view(cam, 40, rng)
    noisy = uv + rng.normal(0.0, 0.5, uv.shape)
    bad = rng.choice(40, 12, replace=False)  # 30 %
    # blunders: 15-150 px off, in random directions (a mis-click or a mismatched point)
    ang = rng.uniform(0, 2 * np.pi, 12)
    noisy[bad] += rng.uniform(15, 150, 12)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    hom = fit_ground_homography(noisy, xy, ransac_threshold_px=3.0, seed=seed)
    expected = np.ones(40, dtype=bool)
    expected[bad] = False
    np.testing.assert_array_equal(hom.inliers, expected)
    # 0.5 px noise per axis: rmse ≈ 0.5 √2 √(1 − 8/56) ≈ 0.65 px over the 28 inliers
    assert 0.4 < hom.rmse_px < 0.9
    # ground accuracy on a grid of road points 10-50 m ahead: better than 10 cm
    xy2, uv2 = ground_in_view(cam, 200, np.random.default_rng(99))
    near = np.linalg.norm(xy2 - cam.pose()[:2], axis=1) < 50
    err = np.linalg.norm(hom.image_to_ground(uv2[near]) - xy2[near], axis=1)
    assert np.percentile(err, 95) < 0.10
    # plain least squares over all points (no RANSAC) is visibly worse
    h_lsq = dlt_homography(xy, noisy)
    h_lsq = h_lsq * np.sign(np.column_stack([xy, np.ones(40)]) @ h_lsq[2]).sum()  # orient
    err_lsq = np.linalg.norm(image_to_ground(h_lsq, uv2[near]) - xy2[near], axis=1)
    err_lsq = np.where(np.isfinite(err_lsq), err_lsq, np.inf)
    assert np.percentile(err_lsq, 95) > 3 * np.percentile(err, 95)


def test_ransac_is_deterministic_for_a_seed() -> None:
    cam = make_camera(CAMERAS[0])
    rng = np.random.default_rng(5)
    xy, uv = ground_in_view(cam, 20, rng)
    uv = uv + rng.normal(0, 1.0, uv.shape)
    uv[:5] += 40.0
    a = fit_ground_homography(uv, xy, seed=7)
    b = fit_ground_homography(uv, xy, seed=7)
    np.testing.assert_array_equal(a.H, b.H)
    np.testing.assert_array_equal(a.inliers, b.inliers)


def test_refinement_lowers_the_reprojection_error() -> None:
    cam = make_camera(CAMERAS[2])
    rng = np.random.default_rng(6)
    xy, uv = ground_in_view(cam, 30, rng)
    uv = uv + rng.normal(0, 1.0, uv.shape)
    plain = fit_ground_homography(uv, xy, refine=False)
    refined = fit_ground_homography(uv, xy, refine=True)
    assert refined.rmse_px < plain.rmse_px
    # the refined fit is the least-squares optimum: a perturbation cannot beat it
    for k in range(9):
        dh = np.zeros(9)
        dh[k] = 1e-6
        h2 = refined.H + dh.reshape(3, 3)
        err = np.linalg.norm(ground_to_image(h2, xy) - uv, axis=1)
        assert np.sqrt(np.mean(err**2)) >= refined.rmse_px - 1e-9


# ----------------------------------------------------------------------------- mapping
def test_mapping_round_trips_and_horizon() -> None:
    cam = make_camera(CAMERAS[1])
    h = unit(cam.ground_homography())
    rng = np.random.default_rng(8)
    xy = rng.uniform(-30, 30, (100, 2)) + cam.pose()[:2] + [15.0, 20.0]
    uv = ground_to_image(h, xy)
    front = cam.world_to_camera(np.column_stack([xy, np.zeros(100)]))[:, 2] > 0
    assert np.all(np.isnan(uv[~front])) and np.all(np.isfinite(uv[front]))
    np.testing.assert_allclose(image_to_ground(h, uv[front]), xy[front], atol=1e-8)
    # pixels: the projection of ground points agrees with the camera
    np.testing.assert_allclose(
        uv[front], cam.project(np.column_stack([xy, np.zeros(100)]))[front], atol=1e-8
    )
    # A column of pixels across the horizon: above → NaN, below → finite and on the ground,
    # agreeing with the camera's own ray-plane intersection.
    # (this camera's horizon is just above the image top, v ≈ −25)
    col = np.column_stack([np.full(200, 960.0), np.linspace(-600, 1079, 200)])
    g = image_to_ground(h, col)
    truth = cam.intersect_plane(col)[:, :2]
    np.testing.assert_array_equal(np.isnan(g[:, 0]), np.isnan(truth[:, 0]))
    assert np.isnan(g[:, 0]).sum() > 10 and np.isfinite(g[:, 0]).sum() > 10
    ok = np.isfinite(g[:, 0])
    np.testing.assert_allclose(g[ok], truth[ok], rtol=1e-9, atol=1e-8)
    # the horizon line separates them
    hom = GroundHomography(H=h, inliers=np.ones(1, bool), errors_px=np.zeros(1), rmse_px=0.0)
    side = np.column_stack([col, np.ones(200)]) @ hom.horizon()
    np.testing.assert_array_equal(side > 0, ok)


def test_mapping_shapes() -> None:
    h = unit(make_camera(CAMERAS[0]).ground_homography())
    assert image_to_ground(h, [640.0, 500.0]).shape == (1, 2)
    assert image_to_ground(h, np.zeros((0, 2))).shape == (0, 2)
    with pytest.raises(CalibrationError, match="shape"):
        image_to_ground(h, np.zeros((3, 3)))


def test_bev_matrix() -> None:
    cam = make_camera(CAMERAS[0])
    hom = GroundHomography(
        H=unit(cam.ground_homography()),
        inliers=np.ones(1, bool),
        errors_px=np.zeros(1),
        rmse_px=0.0,
    )
    m = hom.bev_matrix(20.0, x_min=-10.0, y_max=60.0)
    xy = np.array([[-10.0, 60.0], [0.0, 20.0], [5.0, 30.0]])
    q = np.column_stack([cam.project(np.column_stack([xy, np.zeros(3)])), np.ones(3)]) @ m.T
    bev = q[:, :2] / q[:, 2:]
    np.testing.assert_allclose(bev, [[0, 0], [200, 800], [300, 600]], atol=1e-7)


def test_lat_lon_control_points() -> None:
    cam = make_camera(CAMERAS[1])
    xy, uv = ground_in_view(cam, 10, np.random.default_rng(12))
    ref = GeoReference.from_camera_position(46.5, 6.6, 0.0)
    latlon = ref.to_latlon(xy)
    hom, used = fit_ground_homography_latlon(uv, latlon, ref)
    assert used is ref
    np.testing.assert_allclose(hom.H, unit(cam.ground_homography()), atol=1e-8)
    # default frame: tangent plane at the points' centroid; metres still come out right
    hom2, ref2 = fit_ground_homography_latlon(uv, latlon)
    a, b = hom2.image_to_ground(uv[:2])
    assert np.linalg.norm(a - b) == pytest.approx(np.linalg.norm(xy[0] - xy[1]), abs=1e-5)
    np.testing.assert_allclose(ref2.to_latlon(hom2.image_to_ground(uv)), latlon, atol=1e-10)


def test_homography_dict_round_trip() -> None:
    cam = make_camera(CAMERAS[0])
    xy, uv = ground_in_view(cam, 8, np.random.default_rng(13))
    hom = fit_ground_homography(uv, xy)
    again = GroundHomography.from_dict(hom.to_dict())
    np.testing.assert_array_equal(again.H, hom.H)
    np.testing.assert_array_equal(again.inliers, hom.inliers)
    with pytest.raises(CalibrationError, match="'H'"):
        GroundHomography.from_dict({})


# ----------------------------------------------------------------------------- cameras
@pytest.mark.parametrize("spec", CAMERAS)
def test_focal_from_homography(spec: dict) -> None:
    cam = make_camera(spec)
    f = focal_from_homography(cam.ground_homography(), cam.cx, cam.cy)
    assert f == pytest.approx(cam.f, rel=1e-10)
    # any ground frame (rotated, shifted, in another origin) gives the same f
    c, s = math.cos(0.7), math.sin(0.7)
    g = np.array([[c, -s, 40.0], [s, c, -7.0], [0, 0, 1]])
    assert focal_from_homography(cam.ground_homography() @ g, cam.cx, cam.cy) == pytest.approx(
        cam.f, rel=1e-10
    )


def test_focal_from_noisy_clicks() -> None:
    cam = make_camera(CAMERAS[1])
    rng = np.random.default_rng(14)
    xy, uv = ground_in_view(cam, 40, rng)
    hom = fit_ground_homography(uv + rng.normal(0, 0.5, uv.shape), xy)
    assert focal_from_homography(hom, cam.cx, cam.cy) == pytest.approx(cam.f, rel=0.03)


def test_focal_is_refused_looking_straight_down() -> None:
    cam = make_camera(CAMERAS[0], tilt=90.0)
    with pytest.raises(CalibrationError, match=r"straight down|not determined"):
        focal_from_homography(cam.ground_homography(), cam.cx, cam.cy)


@pytest.mark.parametrize("spec", CAMERAS)
def test_camera_from_homography_reproduces_the_camera(spec: dict) -> None:
    cam = make_camera(spec)
    for f in (cam.f, None):
        est = camera_from_homography(unit(cam.ground_homography()), cx=cam.cx, cy=cam.cy, f=f)
        assert est.f == pytest.approx(cam.f, rel=1e-9)
        np.testing.assert_allclose(est.R, cam.R, atol=1e-9)
        np.testing.assert_allclose(est.center, cam.center, atol=1e-7)


def test_camera_from_noisy_ground_points() -> None:
    spec = CAMERAS[1]
    cam = make_camera(spec)
    rng = np.random.default_rng(15)
    xy, uv = ground_in_view(cam, 30, rng)
    uv = uv + rng.normal(0, 0.5, uv.shape)
    uv[:4] += 60.0  # blunders
    fit = camera_from_ground_points(uv, xy, image_size=(1920, 1080))
    assert not fit.used[:4].any() and fit.used[4:].all()
    pose = fit.camera.pose()
    assert fit.camera.f == pytest.approx(cam.f, rel=0.03)
    assert pose.height == pytest.approx(9.0, rel=0.03)
    assert math.degrees(pose.tilt) == pytest.approx(spec["tilt"], abs=0.3)
    assert math.degrees(pose.roll) == pytest.approx(spec["roll"], abs=0.3)
    assert math.degrees(pose.yaw) == pytest.approx(spec["yaw"], abs=0.3)
    # refinement reaches the noise floor (0.5 √2 ≈ 0.71 px, less the 7 fitted parameters)
    assert fit.rmse_px < 0.75
    assert fit.homography is not None and fit.rmse_px <= fit.homography.rmse_px + 0.05


def non_coplanar_points(cam: Camera, n: int, rng: np.random.Generator) -> np.ndarray:
    xy, _ = ground_in_view(cam, n, rng)
    return np.column_stack([xy, rng.uniform(0.0, 4.0, n)])


@pytest.mark.parametrize("spec", CAMERAS)
def test_camera_from_3d_points_exact(spec: dict) -> None:
    cam = make_camera(spec).replace(sx=1.02, cx=spec["cx"] + 7.0, cy=spec["cy"] - 5.0)
    xw = non_coplanar_points(cam, 6, np.random.default_rng(16))
    fit = calibrate_camera_dlt(xw, cam.project(xw), estimate_sx=True)
    est = fit.camera
    assert est.f == pytest.approx(cam.f, rel=1e-8)
    assert est.sx == pytest.approx(1.02, rel=1e-8)
    assert (est.cx, est.cy) == pytest.approx((cam.cx, cam.cy), abs=1e-6)
    np.testing.assert_allclose(est.R, cam.R, atol=1e-9)
    np.testing.assert_allclose(est.T, cam.T, atol=1e-7)
    assert fit.rmse_px < 1e-6


def test_projection_matrix_decomposition() -> None:
    cam = make_camera(CAMERAS[2])
    xw = non_coplanar_points(cam, 10, np.random.default_rng(17))
    p = dlt_projection_matrix(xw, cam.project(xw))
    k, r, t = decompose_projection(p)
    np.testing.assert_allclose(k, cam.K, atol=1e-7)
    np.testing.assert_allclose(r, cam.R, atol=1e-11)
    np.testing.assert_allclose(t, cam.T, atol=1e-9)
    k2, r2, _ = decompose_projection(-p)  # the overall sign of P does not matter
    np.testing.assert_allclose(k2, k, atol=1e-9)
    np.testing.assert_allclose(r2, r, atol=1e-12)


def test_camera_from_3d_points_with_distortion_and_noise() -> None:
    cam = make_camera(CAMERAS[1]).replace(k1=-3e-8)  # ~3 % barrel at the image corner
    rng = np.random.default_rng(18)
    xw = non_coplanar_points(cam, 60, rng)
    uv = cam.project(xw) + rng.normal(0, 0.3, (60, 2))
    fit = calibrate_camera_dlt(xw, uv, estimate_distortion=True)
    assert fit.camera.f == pytest.approx(cam.f, rel=0.01)
    assert fit.camera.k1 == pytest.approx(cam.k1, rel=0.2)
    assert fit.rmse_px < 0.45  # ≈ 0.3 √2
    # without k1 the fit is clearly worse
    plain = calibrate_camera_dlt(xw, uv)
    assert plain.rmse_px > 2 * fit.rmse_px
    # a known principal point stays fixed
    fixed = calibrate_camera_dlt(xw, uv, principal_point=(cam.cx, cam.cy), estimate_distortion=True)
    assert (fixed.camera.cx, fixed.camera.cy) == (cam.cx, cam.cy)


# ----------------------------------------------------------------------------- degenerate
def test_degenerate_homography_input() -> None:
    cam = make_camera(CAMERAS[0])
    xy, uv = ground_in_view(cam, 10, np.random.default_rng(19))
    with pytest.raises(CalibrationError, match="at least 4"):
        fit_ground_homography(uv[:3], xy[:3])
    with pytest.raises(CalibrationError, match="same number"):
        fit_ground_homography(uv, xy[:9])
    with pytest.raises(CalibrationError, match="shape"):
        fit_ground_homography(uv, np.column_stack([xy, xy[:, :1]]))
    bad = uv.copy()
    bad[3, 1] = np.nan
    with pytest.raises(CalibrationError, match="NaN"):
        fit_ground_homography(bad, xy)
    line = np.column_stack([np.linspace(0, 10, 10), 2.0 * np.linspace(0, 10, 10) + 1.0])
    with pytest.raises(CalibrationError, match="collinear"):
        fit_ground_homography(uv, line)
    with pytest.raises(CalibrationError, match="collinear"):
        fit_ground_homography(line * 10, xy)
    # four points of which three are collinear
    four = np.array([[0.0, 10.0], [5.0, 10.0], [10.0, 10.0], [3.0, 20.0]])
    uv4 = cam.project(np.column_stack([four, np.zeros(4)]))
    with pytest.raises(CalibrationError, match="collinear"):
        fit_ground_homography(uv4, four)
    with pytest.raises(CalibrationError, match="ransac_threshold_px"):
        fit_ground_homography(uv, xy, ransac_threshold_px=0.0)


def test_too_few_inliers() -> None:
    rng = np.random.default_rng(20)
    xy = rng.uniform(0, 50, (12, 2))
    uv = rng.uniform(0, 1000, (12, 2))  # unrelated: no homography explains a majority
    with pytest.raises(CalibrationError, match="agree"):
        fit_ground_homography(uv, xy)
    cam = make_camera(CAMERAS[0])
    xy, uv = ground_in_view(cam, 10, rng)
    uv = uv.copy()
    uv[:3] += 50.0
    with pytest.raises(CalibrationError, match="need at least 9"):
        fit_ground_homography(uv, xy, min_inliers=9)
    assert fit_ground_homography(uv, xy, min_inliers=7).n_inliers == 7


def test_degenerate_3d_input() -> None:
    cam = make_camera(CAMERAS[1])
    xw = non_coplanar_points(cam, 8, np.random.default_rng(21))
    uv = cam.project(xw)
    with pytest.raises(CalibrationError, match="at least 6"):
        calibrate_camera_dlt(xw[:5], uv[:5])
    flat = xw.copy()
    flat[:, 2] = 0.0
    with pytest.raises(CalibrationError, match="coplanar"):
        calibrate_camera_dlt(flat, cam.project(flat))
    with pytest.raises(CalibrationError, match="same number"):
        calibrate_camera_dlt(xw, uv[:7])
    nan = xw.copy()
    nan[0, 0] = np.inf
    with pytest.raises(CalibrationError, match="NaN"):
        calibrate_camera_dlt(nan, uv)
    # a mirrored world (x → −x) is seen from behind by every camera that fits it
    mirrored = xw * [-1.0, 1.0, 1.0]
    with pytest.raises(CalibrationError, match=r"behind|left-handed"):
        calibrate_camera_dlt(mirrored, uv)


# ----------------------------------------------------------------------------- scale check
# Seed 003, Table 1: satellite (true) and BEV (observed) lengths in metres, % error.
TABLE1_TRUE = [38.5, 38.7, 12.2, 10.2, 33.8]
TABLE1_BEV = [38.76, 38.91, 12.24, 10.37, 34.13]
TABLE1_ERR = [0.68, 0.54, 0.33, 1.67, 0.98]


def test_seed_table1_percent_errors() -> None:
    err = percent_errors(TABLE1_BEV, TABLE1_TRUE)
    np.testing.assert_array_equal(np.round(err, 2), TABLE1_ERR)
    assert round(float(np.mean(np.abs(err))), 2) == 0.84  # the seed's average
    assert round(float(np.max(err)), 2) == 1.67  # and its maximum


def test_seed_table1_through_the_bev_scale() -> None:
    """The seed measured the lines in a BEV image at its grid-searched 19.2 px/m: BEV pixel
    lengths of 19.2 × the observed metres, read back at 19.2 px/m, give Table 1 again."""
    px = 19.2 * np.asarray(TABLE1_BEV)
    res = grid_search_pixels_per_metre(px, TABLE1_TRUE, start=19.2, stop=19.2)
    assert res.pixels_per_metre == 19.2
    np.testing.assert_allclose(res.measured_m, TABLE1_BEV, rtol=1e-12)
    np.testing.assert_array_equal(np.round(res.errors_pct, 2), TABLE1_ERR)


def test_grid_search_finds_the_mae_optimum() -> None:
    """The MAE Σ|p/r − d| is convex in s = 1/r with its minimum at the p-weighted median of
    d/p; the grid's choice must be the grid value next to that optimum."""
    rng = np.random.default_rng(22)
    true = rng.uniform(3.0, 40.0, 15)
    px = 19.2 * true * (1.0 + rng.normal(0.0, 0.01, 15))  # 1 % measurement scatter
    res = grid_search_pixels_per_metre(px, true)
    # p-weighted median of d/p
    ratio = true / px
    order = np.argsort(ratio)
    cum = np.cumsum(px[order])
    s_opt = ratio[order][np.searchsorted(cum, cum[-1] / 2.0)]
    r_opt = 1.0 / s_opt
    assert abs(res.pixels_per_metre - r_opt) <= 0.1
    assert res.pixels_per_metre == pytest.approx(19.2, abs=0.3)
    assert not res.at_boundary
    # the grid is exact decimal steps from 1.0
    assert res.pixels_per_metre == round(res.pixels_per_metre, 1)
    # no grid value does better
    for r in np.round(np.arange(1.0, 40.0, 0.1), 1):
        assert np.mean(np.abs(px / r - true)) >= res.mae_m - 1e-12


def test_grid_search_exact_scale_and_errors() -> None:
    true = np.array([38.5, 38.7, 12.2, 10.2, 33.8])
    res = grid_search_pixels_per_metre(19.2 * true, true)
    assert res.pixels_per_metre == 19.2
    assert res.mae_m == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(CalibrationError, match="same non-zero length"):
        grid_search_pixels_per_metre([1.0, 2.0], [1.0])
    with pytest.raises(CalibrationError, match="positive"):
        grid_search_pixels_per_metre([1.0, -2.0], [1.0, 2.0])
    with pytest.raises(CalibrationError, match="positive"):
        percent_errors([1.0], [0.0])


def test_distance_check_through_a_homography() -> None:
    cam = make_camera(CAMERAS[1])
    rng = np.random.default_rng(23)
    xy, uv = ground_in_view(cam, 12, rng)
    hom = fit_ground_homography(uv, xy)
    a, ua = ground_in_view(cam, 5, rng)
    b, ub = ground_in_view(cam, 5, rng)
    true = np.linalg.norm(a - b, axis=1)
    check = distance_check(hom, np.stack([ua, ub], axis=1), true)
    assert check.max_abs_pct < 1e-6
    # ground coordinates scaled 1 % too large show up as +1 % on every line
    hom_big = fit_ground_homography(uv, xy * 1.01)
    check = distance_check(hom_big, np.stack([ua, ub], axis=1), true)
    np.testing.assert_allclose(check.errors_pct, 1.0, atol=1e-6)
    assert check.mean_abs_pct == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(CalibrationError, match="horizon"):
        distance_check(hom, [[[960.0, -300.0], ua[0]]], [10.0])
