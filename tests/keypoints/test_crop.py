from __future__ import annotations

import numpy as np
import pytest

from keypoints.crop import apply_affine, crop_image, crop_transform, invert_affine
from keypoints.errors import LabelError


def test_box_centre_maps_to_crop_centre_and_side_to_margin():
    box = (100.0, 50.0, 180.0, 90.0)  # 80 x 40 px
    a = crop_transform(box, 64, margin=0.1)
    centre = apply_affine(np.array([[140.0, 70.0]]), a)
    np.testing.assert_allclose(centre, [[31.5, 31.5]], atol=1e-9)
    # the longer side (80 px) spans size / (1 + 2 margin) crop px
    ends = apply_affine(np.array([[100.0, 70.0], [180.0, 70.0]]), a)
    assert ends[1, 0] - ends[0, 0] == pytest.approx(64 / 1.2, abs=1e-9)


def test_crop_samples_the_image_where_the_transform_says():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    box = (40.5, 30.5, 104.5, 94.5)  # 64 px square, margin 0 -> unit scale
    crop, a = crop_image(img, box, 64, margin=0.0)
    # centre 72.5 -> crop centre 31.5: an integer shift of -41 px (x) and -31 px (y)
    np.testing.assert_allclose(a[:, :2], np.eye(2))
    p = apply_affine(np.array([[10.0, 20.0]]), invert_affine(a))[0]
    assert p[0] == pytest.approx(51.0) and p[1] == pytest.approx(51.0)
    np.testing.assert_array_equal(crop[20, 10], img[51, 51])


@pytest.mark.parametrize("box", [(0, 0, 0, 10), (5, 5, 1, 9), (0, 0, float("nan"), 1), (1, 2)])
def test_bad_boxes_are_named(box):
    with pytest.raises(LabelError, match="box"):
        crop_transform(box, 64)
