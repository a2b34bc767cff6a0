from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from keypoints.crop import apply_affine, crop_transform
from keypoints.data import (
    Augment,
    LabeledCrop,
    heatmap_targets,
    load_coco,
    load_crops_dir,
    load_source,
    make_example,
    stack_examples,
)
from keypoints.errors import LabelError
from keypoints.schema import flip_permutation


def test_labeled_crop_validates_shapes(fake_crops):
    c = fake_crops[0]
    with pytest.raises(LabelError, match="keypoints"):
        LabeledCrop(c.image, c.keypoints[:5], c.visibility, c.box, c.cls)
    with pytest.raises(LabelError, match="visibility"):
        LabeledCrop(c.image, c.keypoints, np.full(12, 3), c.box, c.cls)
    with pytest.raises(LabelError, match="unknown vehicle class"):
        LabeledCrop(c.image, c.keypoints, c.visibility, c.box, "tank")


def test_example_without_augmentation_follows_the_crop_convention(fake_crops):
    c = fake_crops[3]
    img, kp, vis, side, _ = make_example(c, 64)
    a = crop_transform(c.box, 64)
    np.testing.assert_allclose(kp, apply_affine(c.keypoints, a), atol=1e-4)
    assert side == pytest.approx(64 / 1.2, rel=1e-6)  # margin 0.1 each side
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(vis, c.visibility)  # all inside a 0.1-margin crop


def test_flip_mirrors_coordinates_and_swaps_left_right(fake_crops):
    c = fake_crops[5]
    flip_only = Augment(0, 0, 0, 1.0, 0, 0, 0, 0, 0, False)
    img_f, kp_f, vis_f, _, _ = make_example(c, 64, np.random.default_rng(0), flip_only)
    img, kp, vis, _, _ = make_example(c, 64)
    perm = list(flip_permutation())
    np.testing.assert_allclose(kp_f[:, 0], 63.0 - kp[perm, 0], atol=1e-4)
    np.testing.assert_allclose(kp_f[:, 1], kp[perm, 1], atol=1e-4)
    np.testing.assert_array_equal(vis_f, vis[perm])
    np.testing.assert_array_equal(img_f, img[:, ::-1])


def test_augmentation_is_deterministic_and_keeps_labels_consistent(fake_crops):
    a = stack_examples(fake_crops[:8], 64, np.random.default_rng(7), Augment())
    b = stack_examples(fake_crops[:8], 64, np.random.default_rng(7), Augment())
    np.testing.assert_array_equal(a["image"], b["image"])
    inside = (a["keypoints"] >= -0.5).all(-1) & (a["keypoints"] <= 63.5).all(-1)
    assert np.all(a["visibility"][~inside] == 0)


def test_heatmap_peaks_at_keypoints_with_visibility_amplitude():
    kp = np.full((12, 2), 30.0, np.float32)
    kp[0] = (10.0 * 4 + 1.5, 5.0 * 4 + 1.5)  # centre of heat-map cell (x=10, y=5), stride 4
    vis = np.zeros(12, np.int8)
    vis[0], vis[1] = 2, 1
    h = heatmap_targets(kp, vis, 64, 4)
    assert h.shape == (12, 16, 16)
    assert np.unravel_index(h[0].argmax(), h[0].shape) == (5, 10)
    assert h[0].max() == pytest.approx(1.0)
    assert h[1].max() == pytest.approx(0.5, abs=0.02)  # occluded peak
    assert h[2:].max() == 0.0


def _write_crops_dir(tmp_path, crops):
    (tmp_path / "images").mkdir()
    with (tmp_path / "labels.jsonl").open("w") as fh:
        for i, c in enumerate(crops):
            name = f"images/{i:06d}.png"
            cv2.imwrite(str(tmp_path / name), c.image)
            kp = [
                [float(u), float(v), int(s)]
                for (u, v), s in zip(c.keypoints, c.visibility, strict=True)
            ]
            rec = {"file": name, "class": c.cls, "box": c.box.tolist(), "keypoints": kp}
            fh.write(json.dumps(rec) + "\n")


def test_crops_dir_round_trip(tmp_path, fake_crops):
    _write_crops_dir(tmp_path, fake_crops[:4])
    back = load_crops_dir(tmp_path)
    assert len(back) == 4
    for a, b in zip(back, fake_crops[:4], strict=True):
        np.testing.assert_array_equal(a.image, b.image)  # PNG is lossless
        np.testing.assert_allclose(a.keypoints, b.keypoints, atol=1e-4)
        np.testing.assert_array_equal(a.visibility, b.visibility)
        assert a.cls == b.cls
    assert len(load_source(str(tmp_path))) == 4


def test_crops_dir_errors_name_the_file(tmp_path):
    with pytest.raises(LabelError, match=r"labels\.jsonl"):
        load_crops_dir(tmp_path)
    (tmp_path / "labels.jsonl").write_text('{"file": "x.jpg"}\n')
    with pytest.raises(LabelError, match=r"labels\.jsonl:1"):
        load_crops_dir(tmp_path)


CARFUSION = [
    "Right_Front_wheel",
    "Left_Front_wheel",
    "Right_Back_wheel",
    "Left_Back_wheel",
    "Right_Front_HeadLight",
    "Left_Front_HeadLight",
    "Right_Back_HeadLight",
    "Left_Back_HeadLight",
    "Exhaust",
    "Right_Front_Top",
    "Left_Front_Top",
    "Right_Back_Top",
    "Left_Back_Top",
    "Center",
]


@pytest.mark.parametrize("with_names", [True, False])
def test_coco_carfusion_layout_maps_onto_the_contract(tmp_path, with_names):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((100, 200, 3), np.uint8))
    flat = []
    for i in range(14):
        flat += [float(i), float(100 + i), 2 if i != 3 else 1]
    doc = {
        "images": [{"id": 1, "file_name": "a.png", "width": 200, "height": 100}],
        "categories": [
            {"id": 3, "name": "car", **({"keypoints": CARFUSION} if with_names else {})}
        ],
        "annotations": [
            {"id": 9, "image_id": 1, "category_id": 3, "bbox": [5, 6, 50, 40], "keypoints": flat}
        ],
    }
    path = tmp_path / "ann.json"
    path.write_text(json.dumps(doc))
    crops = load_coco(path, layout=None if with_names else "carfusion")
    assert len(crops) == 1
    c = crops[0]
    # rsu index <- CarFusion index
    expect = {0: 1, 1: 0, 2: 3, 3: 2, 4: 5, 5: 4, 6: 7, 7: 6, 8: 10, 9: 9, 10: 12, 11: 11}
    for dst, src in expect.items():
        assert c.keypoints[dst, 0] == src, (dst, src)
    assert c.visibility[2] == 1 and c.visibility[0] == 2  # Left_Back_wheel was occluded
    np.testing.assert_allclose(c.box, [5, 6, 55, 46])


def test_coco_without_names_or_layout_is_an_error(tmp_path):
    doc = {
        "images": [],
        "categories": [{"id": 1, "name": "car"}],
        "annotations": [
            {
                "id": 1,
                "image_id": 1,
                "category_id": 1,
                "bbox": [0, 0, 1, 1],
                "keypoints": [0.0] * 42,
            }
        ],
    }
    path = tmp_path / "ann.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(LabelError, match="layout"):
        load_coco(path)


def test_bad_data_spec_is_named():
    with pytest.raises(LabelError, match="sim:N"):
        load_source("sim:many")
    with pytest.raises(LabelError, match="neither"):
        load_source("/nonexistent/folder")
