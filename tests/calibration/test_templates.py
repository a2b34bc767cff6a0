"""Vehicle templates: geometry of the contract's vehicle frame and file round trips."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.errors import CalibrationError
from calibration.templates import (
    KEYPOINT_NAMES,
    SHAPES,
    TEMPLATES,
    VEHICLE_CLASSES,
    load_templates,
    save_templates,
    templates_from_json,
)


def test_all_classes_present_in_contract_order() -> None:
    assert tuple(TEMPLATES) == VEHICLE_CLASSES
    assert KEYPOINT_NAMES[0] == "left_front_wheel" and KEYPOINT_NAMES[11] == (
        "upper_right_rearwindow"
    )


@pytest.mark.parametrize("cls", VEHICLE_CLASSES)
def test_vehicle_frame_conventions(cls: str) -> None:
    kp = TEMPLATES[cls].keypoints
    shape = SHAPES[cls]
    left = [i for i, n in enumerate(KEYPOINT_NAMES) if "left" in n]
    right = [i for i, n in enumerate(KEYPOINT_NAMES) if "right" in n]
    assert np.all(kp[left, 0] < 0) and np.all(kp[right, 0] > 0)  # x to the right
    np.testing.assert_allclose(kp[left, 0], -kp[right, 0])  # symmetric
    # Origin midway between the back wheels' ground contacts: back hubs at y = 0.
    np.testing.assert_allclose(kp[[2, 3], 1], 0.0)
    np.testing.assert_allclose(kp[:4, 2], shape.wheel_radius)
    assert kp[0, 1] == pytest.approx(shape.wheelbase)
    # Front lights ahead of everything, back lights behind, roof on top.
    assert kp[4, 1] == pytest.approx(shape.length - shape.rear_overhang)
    assert kp[4, 1] - kp[6, 1] == pytest.approx(shape.length)
    assert np.all(kp[8:, 2] <= shape.height + 1e-12) and kp[8, 2] == pytest.approx(shape.height)
    assert np.all(np.abs(kp[:, 0]) <= shape.width / 2)


def test_scaling_keeps_origin_and_scales_extents() -> None:
    base = SHAPES["car"]
    big = base.scaled([1.1, 1.05, 0.9])
    assert big.width == pytest.approx(base.width * 1.1)
    assert big.length == pytest.approx(base.length * 1.05)
    kp, kb = base.keypoints(), big.keypoints()
    np.testing.assert_allclose(kb[[2, 3], 1], 0.0)
    np.testing.assert_allclose(kb[4:, 1], kp[4:, 1] * 1.05)
    np.testing.assert_allclose(kb[4:, 2], kp[4:, 2] * 0.9)
    with pytest.raises(CalibrationError, match="scale"):
        base.scaled(-1.0)


def test_json_round_trip(tmp_path) -> None:
    path = tmp_path / "t.json"
    save_templates(TEMPLATES, path)
    doc = json.loads(path.read_text())
    assert len(doc["classes"]["bus"]["keypoints"]) == 12
    back = load_templates(path)
    for cls in VEHICLE_CLASSES:
        np.testing.assert_allclose(back[cls].keypoints, TEMPLATES[cls].keypoints)
        np.testing.assert_allclose(back[cls].std, TEMPLATES[cls].std)


def test_bad_template_files_are_named(tmp_path) -> None:
    with pytest.raises(CalibrationError, match=r"'car'.*shape"):
        templates_from_json({"classes": {"car": {"keypoints": [[0, 0, 0]] * 11}}})
    with pytest.raises(CalibrationError, match="classes"):
        templates_from_json({"car": {}})
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match="invalid JSON"):
        load_templates(bad)
