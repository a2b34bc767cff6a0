"""Quality of the shipped models on held-out simulator crops (seeds never used in training).

A regression guard in the norfair style: the committed figures are the model card's,
measured on the first 300 crops of the held-out seed, less a small margin for onnxruntime
versions; a retrained or broken model that scores worse fails here. The simulator's
keypoint model (``keypoints_sim.onnx``, the companion of the simulator-trained CenterNet
detector) is held to its figures there and on the first 6 clips of the held-out
scene-crop seed: crops framed on CenterNet's boxes in rendered scenes, its own input.
"""

from __future__ import annotations

import pytest

from keypoints.data import load_source
from keypoints.eval import evaluate
from keypoints.infer import SIM_MODEL, KeypointPredictor

pytest.importorskip("rsu.sim.crops")

HELD_OUT = "sim:300:2000003"  # training used seed 0, validation seed 1000003
MARGIN = 0.02
#: PCK@0.1 and class accuracy of the shipped model on HELD_OUT (see MODEL_CARD.md).
COMMITTED = {
    "visible": 0.964,
    "occluded": 0.947,
    "class_accuracy": 0.927,
}


#: The same for the simulator's keypoint model (MODEL_CARD.md, step 5).
COMMITTED_SIM = {
    "visible": 0.960,
    "occluded": 0.924,
    "class_accuracy": 0.923,
}
#: Scene crops: seed 21, clips 0-5 (its training used seeds 11 and 12, validation seed 9).
SCENE_SEED, SCENE_CLIPS = 21, range(6)
#: The simulator's keypoint model on those 226 crops; the model for any camera (the one it
#: was fine-tuned from) scores 0.801 / 0.561 / 0.699 there.
COMMITTED_SCENE = {
    "visible": 0.968,
    "occluded": 0.937,
    "class_accuracy": 0.898,
}


@pytest.fixture(scope="module")
def result():
    return evaluate(KeypointPredictor(), load_source(HELD_OUT))


@pytest.fixture(scope="module")
def sim_model():
    return KeypointPredictor(SIM_MODEL)


@pytest.fixture(scope="module")
def sim_result(sim_model):
    return evaluate(sim_model, load_source(HELD_OUT))


@pytest.fixture(scope="module")
def scene_result(sim_model):
    from keypoints.data import LabeledCrop
    from rsu.sim.scene_crops import iter_scene_crops, pipeline_detector

    detector = pipeline_detector(threads=1)
    crops = [LabeledCrop.from_sample(s) for clip in SCENE_CLIPS
             for s in iter_scene_crops(SCENE_SEED, clip, detector=detector)]
    assert len(crops) == 226  # the set the committed figures were measured on
    return evaluate(sim_model, crops)


def test_visible_and_occluded_pck_hold(result):
    assert result["graph"]["visible"]["0.1"] >= COMMITTED["visible"] - MARGIN
    assert result["graph"]["occluded"]["0.1"] >= COMMITTED["occluded"] - MARGIN


def test_graph_network_beats_the_hourglass_on_occluded_keypoints(result):
    assert result["graph"]["occluded"]["0.1"] > result["hourglass"]["occluded"]["0.1"] + 0.05


def test_class_accuracy_holds(result):
    assert result["class_accuracy"] >= COMMITTED["class_accuracy"] - MARGIN


def test_the_simulators_model_holds_its_figures_on_one_vehicle_crops(sim_result):
    assert sim_result["graph"]["visible"]["0.1"] >= COMMITTED_SIM["visible"] - MARGIN
    assert sim_result["graph"]["occluded"]["0.1"] >= COMMITTED_SIM["occluded"] - MARGIN
    assert sim_result["class_accuracy"] >= COMMITTED_SIM["class_accuracy"] - MARGIN


def test_the_simulators_model_holds_its_figures_on_its_own_crops(scene_result):
    """Framed on CenterNet's boxes, small far vehicles, queued vehicles partly hidden."""
    assert scene_result["graph"]["visible"]["0.1"] >= COMMITTED_SCENE["visible"] - MARGIN
    assert scene_result["graph"]["occluded"]["0.1"] >= COMMITTED_SCENE["occluded"] - MARGIN
    assert scene_result["class_accuracy"] >= COMMITTED_SCENE["class_accuracy"] - MARGIN
