"""Tsai solver: exact recovery on synthetic cameras, Willson's reference data, bad input."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from calibration.camera import Camera
from calibration.errors import CalibrationError
from calibration.tsai import (
    calibrate_points,
    camera_from_willson,
    classify_points,
    linear_calibration,
    refine,
    solve_coplanar_linear,
    solve_focal_and_tz,
    solve_noncoplanar_linear,
)

SIZE = (1280, 720)


def make_camera(k1: float = 0.0, sx: float = 1.0, **kw: float) -> Camera:
    args = dict(f=1100.0, height=9.0, tilt=np.radians(22), roll=np.radians(3), yaw=np.radians(35))
    args.update(kw)
    return Camera.from_pose(
        **args, x=4.0, y=-6.0, cx=655.0, cy=352.0, k1=k1, sx=sx, image_size=SIZE
    )


def volume_points(cam: Camera, n: int = 60, seed: int = 0) -> np.ndarray:
    """(n, 3) world points spread in 3-D inside the camera's view, 12-45 m away."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(12.0, 45.0, n)
    pc = np.column_stack([rng.uniform(-0.45, 0.45, n) * z, rng.uniform(-0.28, 0.28, n) * z, z])
    return (pc - cam.T) @ cam.R  # Rᵀ (X_c - T) row-wise


def ground_points(cam: Camera, n: int = 50, z: float = 0.0, seed: int = 1) -> np.ndarray:
    """(n, 3) points on the plane Z = z seen in the lower part of the image."""
    rng = np.random.default_rng(seed)
    uv = np.column_stack([rng.uniform(20, SIZE[0] - 20, n), rng.uniform(330, SIZE[1] - 20, n)])
    pts = cam.intersect_plane(uv, z=z)
    assert np.all(np.isfinite(pts))
    return pts


def assert_same_camera(got: Camera, want: Camera, rtol: float, atol_px: float) -> None:
    assert got.f == pytest.approx(want.f, rel=rtol)
    assert got.sx == pytest.approx(want.sx, rel=rtol)
    assert got.cx == pytest.approx(want.cx, abs=atol_px)
    assert got.cy == pytest.approx(want.cy, abs=atol_px)
    np.testing.assert_allclose(got.R, want.R, atol=rtol)
    np.testing.assert_allclose(got.T, want.T, rtol=rtol, atol=rtol * np.linalg.norm(want.T))


# --- linear stages on exact data ---------------------------------------------------------
def test_noncoplanar_linear_stage_is_exact_without_distortion() -> None:
    cam = make_camera(sx=1.004)
    world = volume_points(cam)
    lin = solve_noncoplanar_linear(world, cam.project(world), (cam.cx, cam.cy), image_size=SIZE)
    assert_same_camera(lin, cam, rtol=1e-9, atol_px=0.0)
    assert lin.k1 == 0.0 and lin.image_size == SIZE


def test_coplanar_linear_stage_is_exact_without_distortion() -> None:
    cam = make_camera()
    world = ground_points(cam)
    lin = solve_coplanar_linear(world, cam.project(world), (cam.cx, cam.cy))
    assert_same_camera(lin, cam, rtol=1e-9, atol_px=0.0)


@pytest.mark.parametrize("coplanar", [False, True])
def test_minimum_point_counts_are_enough(coplanar: bool) -> None:
    # 7 non-coplanar / 5 coplanar points determine the linear system exactly.
    cam = make_camera(sx=1.0 if coplanar else 1.003)
    world = ground_points(cam, n=5) if coplanar else volume_points(cam, n=7)
    res = calibrate_points(world, cam.project(world), SIZE, (cam.cx, cam.cy))
    assert res.n_points == len(world)
    assert_same_camera(res.linear_camera, cam, rtol=1e-8, atol_px=0.0)
    assert_same_camera(res.camera, cam, rtol=1e-9, atol_px=0.0)


@pytest.mark.parametrize("z0", [1.5, -3.0])
def test_coplanar_plane_off_z0_is_translated(z0: float) -> None:
    cam = make_camera()
    world = ground_points(cam, z=z0)
    assert classify_points(world) is True
    lin = linear_calibration(world, cam.project(world), (cam.cx, cam.cy))
    assert_same_camera(lin, cam, rtol=1e-9, atol_px=0.0)


def test_fixed_sx_is_used_by_the_noncoplanar_solve() -> None:
    cam = make_camera(sx=1.0)
    world = volume_points(cam)
    lin = solve_noncoplanar_linear(world, cam.project(world), (cam.cx, cam.cy), sx=1.0)
    assert lin.sx == 1.0
    assert_same_camera(lin, cam, rtol=1e-9, atol_px=0.0)


def test_focal_and_tz_stage_known_answer() -> None:
    cam = make_camera()
    world = volume_points(cam)
    f, tz = solve_focal_and_tz(
        world, cam.project(world), cam.R, cam.T[0], cam.T[1], (cam.cx, cam.cy)
    )
    assert f == pytest.approx(cam.f, rel=1e-10)
    assert tz == pytest.approx(cam.T[2], rel=1e-10)


@pytest.mark.parametrize("coplanar", [False, True])
def test_ty_zero_moves_the_world_origin(coplanar: bool, caplog: pytest.LogCaptureFixture) -> None:
    # The world origin on the camera's Y_c = 0 plane makes Ty = 0: the seed's 1/Ty
    # unknowns are undefined there and the solver must move the origin itself.
    base = make_camera()
    cam = base.replace(T=np.array([base.T[0], 0.0, base.T[2]]))
    world = ground_points(cam) if coplanar else volume_points(cam)
    with caplog.at_level(logging.INFO, logger="calibration.tsai"):
        res = calibrate_points(world, cam.project(world), SIZE, (cam.cx, cam.cy), refine=False)
    assert "moving it to" in caplog.text
    assert_same_camera(res.linear_camera, cam, rtol=1e-8, atol_px=0.0)
    assert res.camera.T[1] == pytest.approx(0.0, abs=1e-8)


def test_far_world_origin_map_coordinates() -> None:
    cam = make_camera(k1=-1e-7)
    world_local = volume_points(cam)
    offset = np.array([4.5e5, 5.2e6, 120.0])  # UTM-sized coordinates
    far = cam.replace(T=cam.T - cam.R @ offset)
    res = calibrate_points(
        world_local + offset,
        cam.project(world_local),
        SIZE,
        estimate_principal_point=True,
        estimate_distortion=True,
    )
    np.testing.assert_allclose(res.camera.center, far.center, atol=1e-5)
    assert res.camera.f == pytest.approx(cam.f, rel=1e-7)
    assert res.sse_px2 < 1e-12


# --- full refinement on exact data -------------------------------------------------------
@pytest.mark.parametrize("coplanar", [False, True])
def test_full_refinement_recovers_a_distorted_camera(coplanar: bool) -> None:
    # r ≈ 700 px at the corners: k1 r² ≈ -0.07, a typical wide-angle barrel distortion.
    cam = make_camera(k1=-1.5e-7, sx=1.0 if coplanar else 1.004)
    world = ground_points(cam, n=80) if coplanar else volume_points(cam)
    image = cam.project(world)
    res = calibrate_points(
        world, image, SIZE, estimate_principal_point=True, estimate_distortion=True
    )
    assert res.coplanar is coplanar
    assert res.n_points == len(world)
    assert res.sse_px2 < 1e-12
    assert res.rmse_px == pytest.approx(np.sqrt(res.sse_px2 / len(world)))
    assert_same_camera(res.camera, cam, rtol=1e-6, atol_px=1e-4)
    assert res.camera.k1 == pytest.approx(cam.k1, rel=1e-5)
    # The linear stage knew neither k1 nor the principal point: it is only a start.
    assert res.linear_camera.k1 == 0.0
    assert res.linear_camera.cx == SIZE[0] / 2
    assert set(res.estimated) >= {"f", "k1", "cx", "cy", "R", "T"}
    assert ("sx" in res.estimated) is not coplanar


def test_flags_hold_unestimated_parameters() -> None:
    cam = make_camera(sx=1.002)
    world = volume_points(cam)
    res = calibrate_points(world, cam.project(world), SIZE, principal_point=(650.0, 350.0))
    assert (res.camera.cx, res.camera.cy) == (650.0, 350.0)
    assert res.camera.k1 == 0.0
    cop = ground_points(cam)
    res = calibrate_points(cop, make_camera().project(cop), SIZE, estimate_principal_point=True)
    # One plane without distortion leaves a family of exact (f, cx, cy) solutions; only
    # the fit and the held parameters are determined.
    assert res.camera.sx == 1.0 and res.camera.k1 == 0.0
    assert res.sse_px2 < 1e-10


def test_noisy_fit_reaches_the_noise_floor() -> None:
    sigma = 0.5
    cam = make_camera(k1=-1e-7, sx=1.003)
    world = volume_points(cam, n=200)
    rng = np.random.default_rng(7)
    image = cam.project(world) + rng.normal(0.0, sigma, (len(world), 2))
    res = calibrate_points(
        world, image, SIZE, estimate_principal_point=True, estimate_distortion=True
    )
    dof = 2 * len(world) - 11
    # E[sse] = dof σ²; ±20 % is > 4 standard deviations of a χ² with 389 dof.
    assert res.sse_px2 / (dof * sigma**2) == pytest.approx(1.0, abs=0.2)
    assert res.camera.f == pytest.approx(cam.f, rel=0.01)
    np.testing.assert_allclose(res.camera.center, cam.center, atol=0.1)


def test_refine_subset_keeps_the_other_parameters() -> None:
    cam = make_camera()
    world = volume_points(cam)
    image = cam.project(world)
    start = cam.replace(T=cam.T + np.array([0.3, -0.2, 0.5]))
    res = refine(start, world, image, params=("T",))
    assert res.camera.f == cam.f and res.camera.cx == cam.cx and res.camera.k1 == 0.0
    np.testing.assert_allclose(res.camera.R, cam.R, atol=1e-15)
    np.testing.assert_allclose(res.camera.T, cam.T, atol=1e-8)
    assert res.sse_px2 < 1e-12 and res.converged


def test_inputs_are_not_mutated() -> None:
    cam = make_camera(k1=-1e-7)
    world = volume_points(cam)
    image = cam.project(world)
    w0, i0 = world.copy(), image.copy()
    calibrate_points(world, image, SIZE, estimate_principal_point=True, estimate_distortion=True)
    np.testing.assert_array_equal(world, w0)
    np.testing.assert_array_equal(image, i0)


# --- degenerate and malformed input ------------------------------------------------------
def _good() -> tuple[np.ndarray, np.ndarray]:
    cam = make_camera()
    world = volume_points(cam, n=12)
    return world, cam.project(world)


def _bad_inputs() -> list[tuple[str, np.ndarray, np.ndarray, str]]:
    world, image = _good()
    cam = make_camera()
    ground = ground_points(cam, n=8)
    line = np.column_stack([np.linspace(0, 10, 9), np.linspace(5, 30, 9), np.zeros(9)])
    tilted = ground.copy()
    tilted[:, 2] = 0.3 * tilted[:, 0] + 1.0
    nan_world = world.copy()
    nan_world[3, 1] = np.nan
    inf_image = image.copy()
    inf_image[5, 0] = np.inf
    return [
        ("six non-coplanar", world[:6], image[:6], "need at least 7 non-coplanar points, got 6"),
        ("four coplanar", ground[:4], cam.project(ground[:4]), "need at least 5 coplanar"),
        ("collinear", line, cam.project(line), "collinear"),
        ("tilted plane", tilted, cam.project(tilted), "not Z = const"),
        ("nan world", nan_world, image, "world: non-finite values (NaN/inf) in rows [3]"),
        ("inf image", world, inf_image, "image: non-finite values (NaN/inf) in rows [5]"),
        ("lengths", world, image[:-1], "different numbers of points (12 vs 11)"),
        ("world 2-D", world[:, :2], image, "world: expected shape (N, 3), got (12, 2)"),
        ("image 3-D", world, np.column_stack([image, image[:, 0]]), "expected shape (N, 2)"),
        (
            "image collinear",
            ground,
            np.column_stack([np.linspace(100, 900, 8), np.full(8, 400.0)]),
            "image: points are collinear",
        ),
    ]


@pytest.mark.parametrize("case", _bad_inputs(), ids=lambda c: c[0])
def test_degenerate_input_is_refused(case: tuple[str, np.ndarray, np.ndarray, str]) -> None:
    _, world, image, message = case
    with pytest.raises(CalibrationError, match=None) as info:
        calibrate_points(world, image, SIZE)
    assert message in str(info.value)


def test_left_handed_world_is_refused() -> None:
    world, image = _good()
    mirrored = world * np.array([-1.0, 1.0, 1.0])  # a left-handed copy of the same points
    with pytest.raises(CalibrationError, match="left-handed"):
        calibrate_points(mirrored, image, SIZE)


def test_points_behind_the_camera_are_refused() -> None:
    # Every 4th point mirrored through the camera centre: the same pinhole pixel, but the
    # point is behind the camera, which no real camera can see.
    cam = make_camera()
    pc = cam.world_to_camera(volume_points(cam, n=20))
    pc[::4] *= -1.0
    world = (pc - cam.T) @ cam.R
    image = np.column_stack(
        [cam.cx + cam.f * pc[:, 0] / pc[:, 2], cam.cy + cam.f * pc[:, 1] / pc[:, 2]]
    )
    with pytest.raises(CalibrationError, match="5 points end up behind the camera"):
        calibrate_points(world, image, SIZE)


def test_shuffled_correspondences_are_refused() -> None:
    world, image = _good()
    shuffled = image[np.random.default_rng(0).permutation(len(image))]
    with pytest.raises(CalibrationError, match="correspondences"):
        calibrate_points(world, shuffled, SIZE)


def test_missing_principal_point_and_image_size() -> None:
    world, image = _good()
    with pytest.raises(CalibrationError, match="need image_size or principal_point"):
        calibrate_points(world, image)
    with pytest.raises(CalibrationError, match="image_size"):
        calibrate_points(world, image, (0, 720))
    with pytest.raises(CalibrationError, match="principal_point"):
        calibrate_points(world, image, SIZE, principal_point=(1.0, np.nan))


def test_wrong_variant_and_unknown_refine_parameter() -> None:
    world, image = _good()
    with pytest.raises(CalibrationError, match="not coplanar"):
        solve_coplanar_linear(world, image, (640, 360))
    cam = make_camera()
    ground = ground_points(cam)
    with pytest.raises(CalibrationError, match="are coplanar"):
        solve_noncoplanar_linear(ground, cam.project(ground), (640, 360))
    with pytest.raises(CalibrationError, match="unknown parameters"):
        refine(cam, world, image, params=("f", "zoom"))


# --- Reg Willson's reference data ----------------------------------------------------------
def _rpy(rx: float, ry: float, rz: float) -> np.ndarray:
    """Willson's R from his Rx, Ry, Rz (rad): R = Rz(rz) Ry(ry) Rx(rx)."""
    sa, ca, sb, cb = np.sin(rx), np.cos(rx), np.sin(ry), np.cos(ry)
    sg, cg = np.sin(rz), np.cos(rz)
    return np.array(
        [
            [cb * cg, cg * sa * sb - ca * sg, sa * sg + ca * cg * sb],
            [cb * sg, sa * sb * sg + ca * cg, ca * sb * sg - cg * sa],
            [-sb, cb * sa, ca * cb],
        ]
    )


def willson(shared_data: Path, name: str) -> tuple[np.ndarray, np.ndarray, Camera]:
    """Points of ``<name>_cd.dat`` and the camera of ``<name>_cpcc.dat`` (his full fit)."""
    data = np.loadtxt(shared_data / "tsai" / f"{name}_cd.dat")
    p = np.loadtxt(shared_data / "tsai" / f"{name}_cpcc.dat")
    # cpcc layout: Ncx Nfx dx dy dpx dpy Cx Cy sx f kappa1 Tx Ty Tz Rx Ry Rz p1 p2
    cx, cy, sx, f, kappa1, tx, ty, tz, rx, ry, rz = p[6:17]
    cam = camera_from_willson(
        f, kappa1, cx, cy, sx, _rpy(rx, ry, rz), [tx, ty, tz], dx=p[2], dy=p[3]
    )
    return data[:, :3], data[:, 3:], cam


@pytest.mark.parametrize(("name", "sse"), [("ncc", 2.401149), ("cc", 1.213781)])
def test_willson_conversion_reproduces_his_error(shared_data: Path, name: str, sse: float) -> None:
    # His logs' "distorted image plane error" sse, recomputed through our camera model.
    world, image, cam = willson(shared_data, name)
    assert float(np.sum((cam.project(world) - image) ** 2)) == pytest.approx(sse, abs=5e-7)
    assert cam.f == pytest.approx({"ncc": 69.974574, "cc": 257.133427}[name] / 0.023, rel=1e-8)


@pytest.mark.parametrize("start", [None, (258.0, 204.0)], ids=["image-centre", "willson-start"])
def test_willson_noncoplanar_acceptance(shared_data: Path, start: tuple | None) -> None:
    world, image, ref = willson(shared_data, "ncc")
    res = calibrate_points(
        world, image, (576, 480), start, estimate_principal_point=True, estimate_distortion=True
    )
    cam = res.camera
    assert not res.coplanar and res.n_points == 300
    assert res.sse_px2 <= 2.4012  # Willson: 2.401149
    assert cam.f == pytest.approx(ref.f, rel=2e-3)
    np.testing.assert_allclose(cam.T, ref.T, rtol=2e-3)
    np.testing.assert_allclose(cam.R, ref.R, atol=2e-3)
    assert cam.cx == pytest.approx(ref.cx, abs=0.5)
    assert cam.cy == pytest.approx(ref.cy, abs=0.5)
    assert cam.k1 == pytest.approx(ref.k1, rel=0.02)
    assert cam.sx == pytest.approx(ref.sx, abs=1e-4)


@pytest.mark.parametrize("start", [None, (258.0, 204.0)], ids=["image-centre", "willson-start"])
def test_willson_coplanar_acceptance(shared_data: Path, start: tuple | None) -> None:
    world, image, ref = willson(shared_data, "cc")
    res = calibrate_points(
        world, image, (576, 480), start, estimate_principal_point=True, estimate_distortion=True
    )
    cam = res.camera
    assert res.coplanar and res.n_points == 100
    assert res.sse_px2 <= 1.2138  # Willson: 1.213781
    assert cam.f == pytest.approx(ref.f, rel=0.01)
    np.testing.assert_allclose(cam.T, ref.T, rtol=0.01)
    assert cam.sx == 1.0
