"""Training crops: labels agree with the rendered pixels, the interface, determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.templates import VEHICLE_CLASSES
from rsu.errors import InputError
from rsu.sim.crops import iter_crops, make_crop_debug, write_crops
from rsu.sim.meshes import Material

N = 40


@pytest.fixture(scope="module")
def debug_samples():
    return [make_crop_debug(np.random.default_rng((7, i)), 96) for i in range(N)]


def _near(mat: np.ndarray, uv: np.ndarray, codes: tuple[int, ...], r: int = 1) -> bool:
    """True when a pixel within ``r`` of ``uv`` (pixel centres at integers) has a code."""
    h, w = mat.shape
    u, v = int(np.floor(uv[0] + 0.5)), int(np.floor(uv[1] + 0.5))
    win = mat[max(0, v - r) : min(h, v + r + 1), max(0, u - r) : min(w, u + r + 1)]
    return bool(np.isin(win, codes).any())


def test_interface_shapes_and_ranges():
    samples = list(iter_crops(6, seed=3, size=64))
    assert len(samples) == 6
    for s in samples:
        assert s.image.shape == (64, 64, 3) and s.image.dtype == np.uint8
        assert s.keypoints.shape == (12, 2) and s.keypoints.dtype == np.float32
        assert s.visibility.shape == (12,) and s.visibility.dtype == np.int8
        assert s.box.shape == (4,) and s.box.dtype == np.float32
        assert s.cls in VEHICLE_CLASSES
        assert set(np.unique(s.visibility)) <= {0, 1, 2}
        x1, y1, x2, y2 = s.box
        assert 0 <= x1 < x2 <= 64 and 0 <= y1 < y2 <= 64
        inside = np.all((s.keypoints >= 0) & (s.keypoints < 64), axis=1)
        # 0 exactly for points outside the crop; points inside are 1 or 2.
        np.testing.assert_array_equal(s.visibility == 0, ~inside)


def test_deterministic_by_seed():
    a = list(iter_crops(3, seed=11))
    b = list(iter_crops(3, seed=11))
    c = list(iter_crops(3, seed=12))
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.image, y.image)
        np.testing.assert_array_equal(x.keypoints, y.keypoints)
        np.testing.assert_array_equal(x.visibility, y.visibility)
        assert x.cls == y.cls
    assert any(not np.array_equal(x.image, z.image) for x, z in zip(a, c, strict=True))
    # Sample i does not depend on how many came before it.
    tail = list(iter_crops(3, seed=11))[2]
    np.testing.assert_array_equal(tail.image, a[2].image)


def test_visible_keypoints_lie_on_their_mesh_features(debug_samples):
    """Visible wheel keypoints land on tyre/rim pixels, lights on light pixels, roof corners
    on the vehicle's own body or glass (within 1 render pixel: corners sit on silhouettes)."""
    checked = {"wheel": 0, "light": 0, "roof": 0}
    failures = []
    for s, d in debug_samples:
        for j in np.nonzero(s.visibility == 2)[0]:
            uv = d.keypoints[j]
            own = np.where(d.owner == 0, d.material, -1)
            if j < 4:
                ok, kind = _near(own, uv, (Material.TYRE, Material.RIM)), "wheel"
            elif j < 6:
                ok, kind = _near(own, uv, (Material.HEADLIGHT,)), "light"
            elif j < 8:
                ok, kind = _near(own, uv, (Material.TAILLIGHT,)), "light"
            else:
                ok, kind = _near(own, uv, (Material.BODY, Material.GLASS)), "roof"
            checked[kind] += 1
            if not ok:
                failures.append((s.cls, int(j)))
    assert min(checked.values()) >= 10, checked
    total = sum(checked.values())
    assert len(failures) <= 0.02 * total, failures


def test_wheels_dark_lights_bright_in_the_image(debug_samples):
    """On the final (noisy, compressed) crops the visible wheel hubs are darker than the
    visible headlights of the same crop, in nearly every crop that shows both."""
    pairs = 0
    wins = 0
    for s, _ in debug_samples:
        gray = s.image.mean(axis=2)
        vis = s.visibility == 2
        if not (vis[:4].any() and vis[4:6].any()):
            continue
        if s.box[3] - s.box[1] < 30:
            continue  # too small after resampling for single pixels to mean much
        px = np.clip(np.round(s.keypoints).astype(int), 0, 95)
        vals = gray[px[:, 1], px[:, 0]]
        wheel = np.mean([vals[j] for j in range(4) if vis[j]])
        light = np.mean([vals[j] for j in range(4, 6) if vis[j]])
        pairs += 1
        wins += wheel < light
    assert pairs >= 3
    assert wins >= 0.8 * pairs


def test_visibility_agrees_with_the_rendered_owner(debug_samples):
    """A keypoint marked occluded by *another* vehicle shows that vehicle at its pixel, and
    a visible one is drawn by the target vehicle itself (within 1 px)."""
    n_vis = 0
    bad = 0
    for s, d in debug_samples:
        for j in range(12):
            if s.visibility[j] == 2:
                n_vis += 1
                bad += not _near(d.owner, d.keypoints[j], (0,))
    assert n_vis > 100
    assert bad <= 0.01 * n_vis


def test_occlusion_by_neighbours_occurs(debug_samples):
    """Some crops have keypoints hidden by a neighbour: the pixel shows another uid."""
    hidden_by_other = 0
    for s, d in debug_samples:
        for j in np.nonzero(s.visibility == 1)[0]:
            u, v = np.floor(d.keypoints[j] + 0.5).astype(int)
            if 0 <= v < d.owner.shape[0] and 0 <= u < d.owner.shape[1] and d.owner[v, u] > 0:
                hidden_by_other += 1
    assert hidden_by_other >= 1


def test_workers_and_shards_give_the_same_output(tmp_path):
    one = write_crops(70, tmp_path / "a", seed=5, size=32).read_text()
    two = write_crops(70, tmp_path / "b", seed=5, size=32, workers=2).read_text()
    assert one == two
    assert (tmp_path / "a" / "images" / "000069.jpg").read_bytes() == (
        tmp_path / "b" / "images" / "000069.jpg").read_bytes()
    shard = next(iter_crops(1, seed=5, size=32, start=69))
    full = list(iter_crops(70, seed=5, size=32))[69]
    np.testing.assert_array_equal(shard.image, full.image)


def test_write_crops_layout(tmp_path):
    labels = write_crops(3, tmp_path, seed=1, size=48)
    lines = [json.loads(x) for x in labels.read_text().splitlines()]
    assert [x["file"] for x in lines] == [f"images/{i:06d}.jpg" for i in range(3)]
    for rec in lines:
        assert (tmp_path / rec["file"]).is_file()
        assert rec["class"] in VEHICLE_CLASSES
        assert len(rec["box"]) == 4
        assert len(rec["keypoints"]) == 12 and all(len(k) == 3 for k in rec["keypoints"])


def test_bad_arguments():
    with pytest.raises(InputError, match="size"):
        next(iter_crops(1, size=8))
    with pytest.raises(InputError, match="n"):
        next(iter_crops(-1))
