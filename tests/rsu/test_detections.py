from __future__ import annotations

import numpy as np
import pytest

from rsu.detections import CLASS_NAMES, NO_TRACK, Detections, box_iou, class_id
from rsu.errors import InputError


def _dets(n: int = 3) -> Detections:
    xyxy = np.array([[10, 20, 50, 60], [100, 100, 140, 130], [0, 0, 5, 5]], np.float32)[:n]
    return Detections(xyxy, np.array([0.9, 0.4, 0.7])[:n], np.array([0, 5, 8])[:n])


def test_class_list_is_fixed_project_list():
    assert CLASS_NAMES == (
        "car",
        "suv",
        "van",
        "pickup",
        "bus",
        "truck",
        "motorcycle",
        "bicycle",
        "pedestrian",
        "vehicle",
    )
    assert class_id("truck") == 5
    with pytest.raises(InputError, match="valid classes: car, suv"):
        class_id("tank")


def test_fields_are_typed_and_names_follow_ids():
    d = _dets()
    assert d.xyxy.dtype == np.float32 and d.xyxy.shape == (3, 4)
    assert d.confidence.dtype == np.float32
    assert d.class_id.dtype == np.int64
    assert d.class_name.tolist() == ["car", "truck", "pedestrian"]
    assert len(d) == 3 and d.tracker_id is None


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"xyxy": np.zeros((2, 3))}, r"shape \(N, 4\), got \(2, 3\)"),
        (
            {"confidence": np.ones(2)},
            r"confidence must have shape \(3,\) to match xyxy, got \(2,\)",
        ),
        ({"class_id": np.zeros(4)}, r"class_id must have shape \(3,\) to match xyxy, got \(4,\)"),
        ({"tracker_id": np.zeros(1)}, r"tracker_id must have shape \(3,\)"),
        ({"class_id": np.array([0, 1, 99])}, r"class_id must lie in \[0, 9\]"),
        ({"confidence": np.array([0.5, 1.5, 0.2])}, r"confidence must lie in \[0, 1\]"),
        ({"class_id": np.array([0.0, 1.5, 2.0])}, "must hold integers"),
    ],
)
def test_validation_names_expected_and_actual(kwargs, message):
    base = {"xyxy": _dets().xyxy, "confidence": _dets().confidence, "class_id": _dets().class_id}
    base.update(kwargs)
    with pytest.raises(InputError, match=message):
        Detections(**base)


def test_inverted_box_and_nan_rejected():
    with pytest.raises(InputError, match="row 0 has x2 < x1"):
        Detections([[10, 0, 5, 5]], [0.5], [0])
    with pytest.raises(InputError, match="NaN"):
        Detections([[np.nan, 0, 5, 5]], [0.5], [0])


def test_boolean_mask_index_and_slice():
    d = _dets().with_tracker_id([7, NO_TRACK, 9])
    hi = d[d.confidence > 0.5]
    assert len(hi) == 2
    np.testing.assert_array_equal(hi.tracker_id, [7, 9])
    np.testing.assert_array_equal(hi.class_name, ["car", "pedestrian"])
    assert d[1].class_name.tolist() == ["truck"]
    assert len(d[1:]) == 2 and len(d[[]]) == 0
    with pytest.raises(InputError, match=r"boolean mask must have shape \(3,\), got \(2,\)"):
        d[np.array([True, False])]


def test_immutable_and_inputs_not_mutated():
    xyxy = np.array([[0, 0, 1, 1]], np.float32)
    d = Detections(xyxy, [0.5], [0])
    with pytest.raises(ValueError):
        d.xyxy[0, 0] = 5
    xyxy[0, 0] = 0.5  # caller's array stays writable and is not shared
    assert d.xyxy[0, 0] == 0


def test_tracks_view():
    d = _dets().with_tracker_id([3, NO_TRACK, 4])
    assert len(d.tracked()) == 2
    view = d.by_tracker_id()
    assert set(view) == {3, 4}
    assert view[4].class_name == "pedestrian" and view[4].confidence == pytest.approx(0.7)
    rows = list(d)
    assert rows[1].tracker_id == NO_TRACK and rows[0].xyxy.tolist() == [10, 20, 50, 60]
    assert len(_dets().tracked()) == 0


def test_concatenate_empty_and_from_names():
    e = Detections.empty()
    assert len(e) == 0 and e.class_name.shape == (0,)
    d = Detections.concatenate([_dets(2), e, _dets(1)])
    assert len(d) == 3 and d.class_id.tolist() == [0, 5, 0]
    n = Detections.from_names([[0, 0, 2, 2]], [0.3], ["bus"])
    assert n.class_id.tolist() == [4]
    with pytest.raises(InputError, match="unknown class 'tank'"):
        Detections.from_names([[0, 0, 2, 2]], [0.3], ["tank"])


def test_geometry_helpers():
    d = _dets(1)
    np.testing.assert_allclose(d.center, [[30, 40]])
    np.testing.assert_allclose(d.bottom_center, [[30, 60]])
    np.testing.assert_allclose(d.area, [1600])
    shifted = d.transformed([[1, 0, 5], [0, 1, -3]])
    np.testing.assert_allclose(shifted.xyxy, [[15, 17, 55, 57]])
    # 90° rotation about the origin: (x, y) -> (-y, x)
    rot = d.transformed([[0, -1, 0], [1, 0, 0]])
    np.testing.assert_allclose(rot.xyxy, [[-60, 10, -20, 50]])
    clipped = Detections([[-5, -5, 400, 300]], [1], [0]).clipped(320, 240)
    np.testing.assert_allclose(clipped.xyxy, [[0, 0, 320, 240]])


def test_box_iou_known_values():
    a = [[0, 0, 10, 10]]
    b = [[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]]
    np.testing.assert_allclose(box_iou(a, b), [[1.0, 50 / 150, 0.0]])
    assert box_iou(np.zeros((0, 4)), b).shape == (0, 3)
