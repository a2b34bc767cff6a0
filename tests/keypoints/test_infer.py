from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from keypoints.crop import crop_image, invert_affine
from keypoints.errors import LabelError, ModelError
from keypoints.infer import DEFAULT_MODEL, KeypointPredictor


@pytest.fixture(scope="module")
def predictor():
    return KeypointPredictor()  # the shipped model must load


def _frame(fake_crops):
    frame = np.full((240, 320, 3), 90, np.uint8)
    frame[40:136, 30:126] = fake_crops[0].image
    frame[100:196, 180:276] = fake_crops[1].image
    boxes = np.array(
        [
            fake_crops[0].box + np.array([30, 40, 30, 40]),
            fake_crops[1].box + np.array([180, 100, 180, 100]),
        ]
    )
    return frame, boxes


def test_shipped_model_is_small():
    assert DEFAULT_MODEL.is_file()
    assert DEFAULT_MODEL.stat().st_size <= 10e6


def test_predict_maps_crop_outputs_back_to_the_frame(predictor, fake_crops):
    frame, boxes = _frame(fake_crops)
    kps = predictor.predict(frame, boxes)
    assert len(kps) == 2 and kps.xy.shape == (2, 12, 2)
    for i, box in enumerate(boxes):
        crop, a = crop_image(frame, box, predictor.input_size, predictor.margin)
        raw = predictor.run_crops(crop[None])
        inv = invert_affine(a)
        expect = raw["xy"][0] @ inv[:, :2].T + inv[:, 2]
        # batch 1 vs batch 2 takes different onnxruntime conv kernels: ~5e-3 px apart
        np.testing.assert_allclose(kps.xy[i], expect, atol=0.02)
        assert kps.class_id[i] == raw["class_prob"][0].argmax()


def test_translation_of_frame_and_boxes_translates_keypoints(predictor, fake_crops):
    frame, boxes = _frame(fake_crops)
    shifted = np.full((260, 350, 3), 90, np.uint8)
    shifted[13 : 13 + 240, 21 : 21 + 320] = frame
    a = predictor.predict(frame, boxes)
    b = predictor.predict(shifted, boxes + np.array([21, 13, 21, 13]))
    np.testing.assert_allclose(b.xy - a.xy, np.broadcast_to([21, 13], a.xy.shape), atol=1e-3)
    np.testing.assert_allclose(b.score, a.score, atol=1e-5)


def test_no_boxes_gives_empty_result(predictor):
    assert len(predictor.predict(np.zeros((50, 50, 3), np.uint8), np.zeros((0, 4)))) == 0


def test_bad_inputs_are_named(predictor):
    with pytest.raises(LabelError, match="image"):
        predictor.predict(np.zeros((50, 50), np.uint8), [[0, 0, 10, 10]])
    with pytest.raises(LabelError, match="box"):
        predictor.predict(np.zeros((50, 50, 3), np.uint8), [[10, 10, 5, 20]])


def test_missing_and_corrupt_model_files(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        KeypointPredictor(tmp_path / "none.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage" * 100)
    with pytest.raises(ModelError, match=r"bad\.onnx"):
        KeypointPredictor(bad)
    truncated = tmp_path / "truncated.onnx"
    truncated.write_bytes(DEFAULT_MODEL.read_bytes()[:5000])
    with pytest.raises(ModelError, match=r"truncated\.onnx"):
        KeypointPredictor(truncated)


def test_foreign_onnx_model_is_refused(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    path = tmp_path / "foreign.onnx"
    onnx.save(model, str(path))
    with pytest.raises(ModelError, match="format"):
        KeypointPredictor(path)


def test_inference_does_not_import_torch():
    code = textwrap.dedent(
        """
        import sys
        import numpy as np
        from keypoints.infer import KeypointPredictor
        k = KeypointPredictor().predict(np.zeros((120, 160, 3), np.uint8), [[10, 10, 60, 40]])
        assert len(k) == 1
        print("torch" in sys.modules)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
