"""Quality of the shipped model on held-out simulator crops (seed never used in training).

A regression guard in the norfair style: the committed figures are the model card's,
measured on the first 300 crops of the held-out seed, less a small margin for onnxruntime
versions; a retrained or broken model that scores worse fails here.
"""

from __future__ import annotations

import pytest

from keypoints.data import load_source
from keypoints.eval import evaluate
from keypoints.infer import KeypointPredictor

pytest.importorskip("rsu.sim.crops")

HELD_OUT = "sim:300:2000003"  # training used seed 0, validation seed 1000003
MARGIN = 0.02
#: PCK@0.1 and class accuracy of the shipped model on HELD_OUT (see MODEL_CARD.md).
COMMITTED = {
    "visible": 0.964,
    "occluded": 0.947,
    "class_accuracy": 0.927,
}


@pytest.fixture(scope="module")
def result():
    return evaluate(KeypointPredictor(), load_source(HELD_OUT))


def test_visible_and_occluded_pck_hold(result):
    assert result["graph"]["visible"]["0.1"] >= COMMITTED["visible"] - MARGIN
    assert result["graph"]["occluded"]["0.1"] >= COMMITTED["occluded"] - MARGIN


def test_graph_network_beats_the_hourglass_on_occluded_keypoints(result):
    assert result["graph"]["occluded"]["0.1"] > result["hourglass"]["occluded"]["0.1"] + 0.05


def test_class_accuracy_holds(result):
    assert result["class_accuracy"] >= COMMITTED["class_accuracy"] - MARGIN
