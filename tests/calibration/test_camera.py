"""Round trips and known answers of the camera model contract."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.camera import (
    Camera,
    distort_offsets,
    orthonormalize,
    pose_angles_from_rotation,
    rotation_from_pose,
    undistort_offsets,
)
from calibration.errors import CalibrationError


def make_camera(**kw) -> Camera:
    args = dict(f=1000.0, height=8.0, tilt=np.radians(20), roll=np.radians(2), cx=640, cy=360)
    args.update(kw)
    return Camera.from_pose(**args)


def test_design_rotation_matches_contract_formula() -> None:
    t, r = np.radians(25.0), np.radians(-3.0)
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    m = np.array([[1, 0, 0], [0, -np.sin(t), -np.cos(t)], [0, np.cos(t), -np.sin(t)]])
    np.testing.assert_allclose(rotation_from_pose(t, r), rz @ m, atol=1e-15)


def test_optical_axis_points_down_and_forward() -> None:
    cam = make_camera(roll=0.0)
    # A point on the ground straight ahead at distance h / tan(tilt) is on the optical axis.
    d = 8.0 / np.tan(np.radians(20))
    uv = cam.project([[0.0, d, 0.0]])
    np.testing.assert_allclose(uv, [[640, 360]], atol=1e-9)
    np.testing.assert_allclose(cam.center, [0, 0, 8.0], atol=1e-12)


def test_positive_roll_moves_right_side_down() -> None:
    level = make_camera(roll=0.0)
    rolled = make_camera(roll=np.radians(5.0))
    p = [[10.0, 30.0, 0.0]]  # right of the optical axis
    assert rolled.project(p)[0, 1] > level.project(p)[0, 1]


@pytest.mark.parametrize("yaw_deg", [0.0, 37.0, -120.0, 179.0])
def test_pose_round_trip(yaw_deg: float) -> None:
    cam = make_camera(yaw=np.radians(yaw_deg), x=3.0, y=-4.0)
    pose = cam.pose()
    assert pose.x == pytest.approx(3.0) and pose.y == pytest.approx(-4.0)
    assert pose.height == pytest.approx(8.0)
    assert np.degrees(pose.tilt) == pytest.approx(20.0, abs=1e-9)
    assert np.degrees(pose.roll) == pytest.approx(2.0, abs=1e-9)
    assert np.degrees(pose.yaw) == pytest.approx(yaw_deg, abs=1e-9)
    t, r, y = pose_angles_from_rotation(cam.R)
    np.testing.assert_allclose(rotation_from_pose(t, r, y), cam.R, atol=1e-12)


def test_yaw_is_clockwise_from_plus_y() -> None:
    cam = make_camera(yaw=np.radians(90.0), roll=0.0)  # looking along +x ("east")
    axis = cam.R[2]
    np.testing.assert_allclose(axis[1], 0.0, atol=1e-12)
    assert axis[0] > 0.9


@pytest.mark.parametrize("k1", [0.0, 3e-7, -3e-7])
def test_distortion_round_trip(k1: float) -> None:
    rng = np.random.default_rng(0)
    xd = rng.uniform(-600, 600, size=(200, 2))
    xu = undistort_offsets(xd, k1)
    np.testing.assert_allclose(distort_offsets(xu, k1), xd, atol=1e-7)


def test_distortion_known_answer() -> None:
    # x_d = (100, 0), k1 = 1e-6: x_u = 100 (1 + 1e-6 * 1e4) = 101.
    np.testing.assert_allclose(undistort_offsets([[100.0, 0.0]], 1e-6), [[101.0, 0.0]])
    np.testing.assert_allclose(distort_offsets([[101.0, 0.0]], 1e-6), [[100.0, 0.0]], atol=1e-9)


def test_project_then_intersect_ground_round_trip() -> None:
    cam = make_camera(k1=-2e-7, sx=1.01)
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-10, 10, 50), rng.uniform(10, 60, 50), np.zeros(50)])
    uv = cam.project(pts)
    np.testing.assert_allclose(cam.intersect_plane(uv, 0.0), pts, atol=1e-6)


def test_intersect_plane_at_height() -> None:
    cam = make_camera(k1=1e-7)
    p = np.array([[1.5, 25.0, 1.2]])
    np.testing.assert_allclose(cam.intersect_plane(cam.project(p), z=1.2), p, atol=1e-7)


def test_rays_are_unit_and_pass_through_points() -> None:
    cam = make_camera(k1=1e-7)
    p = np.array([[2.0, 30.0, 0.5], [-4.0, 15.0, 1.0]])
    d = cam.rays(cam.project(p))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    v = p - cam.center
    np.testing.assert_allclose(d, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-9)


def test_points_behind_camera_are_nan_and_sky_misses_ground() -> None:
    cam = make_camera()
    assert np.all(np.isnan(cam.project([[0.0, -20.0, 0.0]])))
    sky = cam.intersect_plane([[640.0, -2000.0]])
    assert np.all(np.isnan(sky))


def test_ground_homography_matches_projection_without_distortion() -> None:
    cam = make_camera(sx=1.02)
    pts = np.array([[1.0, 20.0, 0.0], [-3.0, 40.0, 0.0]])
    h = cam.ground_homography() @ np.column_stack([pts[:, :2], np.ones(2)]).T
    np.testing.assert_allclose((h[:2] / h[2]).T, cam.project(pts), atol=1e-9)


def test_undistort_pixels_round_trip() -> None:
    cam = make_camera(k1=2e-7, sx=0.99)
    uv = np.array([[10.0, 20.0], [1200.0, 700.0], [640.0, 360.0]])
    np.testing.assert_allclose(cam.distort_pixels(cam.undistort_pixels(uv)), uv, atol=1e-7)


def test_dict_round_trip_and_errors() -> None:
    cam = make_camera(k1=1e-7, image_size=(1280, 720))
    back = Camera.from_dict(cam.to_dict())
    np.testing.assert_allclose(back.R, cam.R)
    assert back.image_size == (1280, 720) and back.k1 == cam.k1
    with pytest.raises(CalibrationError, match="'f'"):
        Camera.from_dict({"cx": 1, "cy": 1, "R": np.eye(3).tolist(), "T": [0, 0, 1]})
    with pytest.raises(CalibrationError, match="R"):
        Camera(f=1.0, cx=0, cy=0, R=np.eye(2), T=np.zeros(3))
    with pytest.raises(CalibrationError, match="f"):
        Camera(f=-1.0, cx=0, cy=0, R=np.eye(3), T=np.zeros(3))
    with pytest.raises(CalibrationError, match="points_w"):
        cam.project(np.zeros((3, 2)))


def test_orthonormalize_recovers_rotation() -> None:
    R = rotation_from_pose(0.3, 0.1, 0.2)
    noisy = R + 1e-3 * np.random.default_rng(2).standard_normal((3, 3))
    Q = orthonormalize(noisy)
    np.testing.assert_allclose(Q @ Q.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Q) == pytest.approx(1.0)
    np.testing.assert_allclose(Q, R, atol=3e-3)
