"""Renderer: features land where the camera projects them; depth buffer; nuisances."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.camera import Camera
from calibration.templates import SHAPES
from rsu.sim import render as rd
from rsu.sim.meshes import Material, vehicle_mesh
from rsu.sim.visibility import keypoint_visibility


def _scene(k1: float = 0.0, heading: float = 0.6):
    cam = Camera.from_pose(f=900.0, height=8.0, tilt=np.radians(25), cx=320, cy=240, k1=k1,
                           image_size=(640, 480))
    inst = rd.Instance(vehicle_mesh(SHAPES["car"]), rd.pose_matrix(heading),
                       np.array([1.0, 17.0, 0.0]), rd.palette_with_body((40, 90, 200)), uid=7)
    img = np.full((480, 640, 3), 120, np.uint8)
    ids = np.full((480, 640), -1, np.int32)
    depth = rd.rasterize(cam, [inst], img, rd.Lighting(), face_ids=ids)
    return cam, inst, img, depth


@pytest.mark.parametrize("k1", [0.0, -3e-7])
@pytest.mark.parametrize("heading", [0.6, 2.5, -1.2])
def test_visible_keypoints_sample_the_right_pixels(k1, heading):
    cam, inst, img, depth = _scene(k1, heading)
    uv, vis = keypoint_visibility(cam, inst, depth, (640, 480))
    gray = img.mean(axis=2)
    mat = depth.material_map()
    assert (vis == 2).sum() >= 6
    for j in np.nonzero(vis == 2)[0]:
        u, v = np.floor(uv[j] + 0.5).astype(int)
        if j < 4:
            assert mat[v, u] in (Material.TYRE, Material.RIM)
            assert gray[v, u] < 70  # wheels are dark
        elif j < 6:
            assert mat[v, u] == Material.HEADLIGHT
            assert gray[v, u] > 170  # headlights are bright
        elif j < 8:
            assert mat[v, u] == Material.TAILLIGHT
            assert img[v, u, 2] > 150 and img[v, u, 2] > 2 * img[v, u, 0]  # bright red
        else:
            win = depth.owner_map()[v - 1 : v + 2, u - 1 : u + 2]
            assert (win == 7).any()


def test_depth_buffer_matches_camera_depth_of_keypoints():
    cam, inst, _, depth = _scene()
    uv, vis = keypoint_visibility(cam, inst, depth, (640, 480))
    kw = inst.world_keypoints()
    z = cam.world_to_camera(kw)[:, 2]
    owner, zb = depth.lookup(uv[[0, 1, 2, 3, 4, 5, 6, 7]])
    for j in range(8):  # wheels and lights lie inside faces: depth must agree closely
        if vis[j] == 2:
            assert owner[j] == 7
            assert zb[j] == pytest.approx(z[j], abs=0.02)


def test_image_untouched_outside_the_vehicle():
    _cam, _inst, img, depth = _scene()
    bg = depth.face_id < 0
    assert np.all(img[bg] == 120)
    assert (~bg).sum() > 500


def test_shadow_falls_away_from_the_sun():
    cam = Camera.from_pose(f=900.0, height=8.0, tilt=np.radians(25), cx=320, cy=240)
    inst = rd.Instance(vehicle_mesh(SHAPES["bus"]), rd.pose_matrix(np.pi / 2),
                       np.array([0.0, 20.0, 0.0]), rd.BASE_PALETTE, 1)
    sun_right = rd.Lighting.from_angles(35, 90)  # sun towards +x: shadow towards -x
    m = rd.shadow_mask(cam, [inst], sun_right, (640, 480))
    cols = np.nonzero(m.any(axis=0))[0]
    foot = cam.project(np.array([[0.0, 20.0, 0.0]]))[0]
    assert cols.mean() < foot[0]
    assert not rd.shadow_mask(cam, [inst], rd.Lighting(night=True), (640, 480)).any()


def test_nuisance_functions_are_pure_and_change_the_image():
    rng = np.random.default_rng(0)
    img = np.full((60, 80, 3), 128, np.uint8)
    img[20:40, 30:50] = 250
    before = img.copy()
    outs = [
        rd.add_sensor_noise(img, 5.0, rng), rd.jpeg(img, 20), rd.motion_blur(img, 6.0, 0.0),
        rd.fog(img, np.full((60, 80), 200.0, np.float32), 0.01), rd.rain(img, rng, 50),
        rd.night(img), rd.NoiseBank(img.shape, 5.0, rng).apply(img, rng),
    ]
    np.testing.assert_array_equal(img, before)
    for o in outs:
        assert o.shape == img.shape and o.dtype == np.uint8
        assert not np.array_equal(o, img)
    noisy = outs[-1].astype(float) - img
    assert 3.0 < noisy[img < 200].std() < 7.0
