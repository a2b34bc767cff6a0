from __future__ import annotations

import numpy as np
import pytest

from keypoints.errors import LabelError
from keypoints.result import Keypoints


def _kps(n=3):
    rng = np.random.default_rng(0)
    return Keypoints(
        xy=rng.uniform(0, 100, (n, 12, 2)),
        score=rng.uniform(0, 1, (n, 12)),
        visible=rng.uniform(0, 1, (n, 12)) > 0.5,
        class_id=np.arange(n) % 6,
        class_score=np.full(n, 0.9),
        box=np.tile([1.0, 2.0, 30.0, 40.0], (n, 1)),
    )


def test_shapes_are_checked_with_expected_and_actual():
    k = _kps()
    with pytest.raises(LabelError, match=r"score must have shape \(3, 12\)"):
        Keypoints(k.xy, k.score[:, :5], k.visible, k.class_id, k.class_score, k.box)
    with pytest.raises(LabelError, match="xy must have shape"):
        Keypoints(k.xy[:, :4], k.score, k.visible, k.class_id, k.class_score, k.box)
    with pytest.raises(LabelError, match=r"\[0, 1\]"):
        Keypoints(k.xy, k.score + 2, k.visible, k.class_id, k.class_score, k.box)
    with pytest.raises(LabelError, match="class_id"):
        Keypoints(k.xy, k.score, k.visible, k.class_id + 6, k.class_score, k.box)


def test_mask_and_int_indexing_keep_rows_aligned():
    k = _kps(4)
    sub = k[np.array([True, False, True, False])]
    assert len(sub) == 2
    np.testing.assert_array_equal(sub.xy[1], k.xy[2])
    assert list(sub.class_name) == ["car", "van"]
    assert len(k[1]) == 1 and k[1].class_name[0] == "suv"
    with pytest.raises(LabelError, match="mask"):
        k[np.array([True, False])]


def test_arrays_are_read_only_and_inputs_not_aliased():
    xy = np.zeros((1, 12, 2), np.float32)
    k = Keypoints(xy, np.zeros((1, 12)), np.zeros((1, 12), bool), [0], [1.0], [[0, 0, 1, 1]])
    xy[0, 0, 0] = 5.0
    assert k.xy[0, 0, 0] == 0.0
    with pytest.raises(ValueError):
        k.xy[0, 0, 0] = 1.0


def test_json_follows_the_cli_contract():
    k = _kps(2)
    doc = k.to_json()
    assert len(doc) == 2 and set(doc[0]) >= {"box", "class", "keypoints"}
    assert len(doc[0]["keypoints"]) == 12 and len(doc[0]["keypoints"][0]) == 3
    assert doc[1]["class"] == "suv"
    assert doc[0]["keypoints"][3][2] == pytest.approx(float(k.score[0, 3]))


def test_empty():
    e = Keypoints.empty()
    assert len(e) == 0 and e.xy.shape == (0, 12, 2) and e.to_json() == []
