"""Fixtures of the keypoint tests."""

from __future__ import annotations

import pytest

from keypoints.data import LabeledCrop
from tests.keypoints.synthetic import synthetic_crops


@pytest.fixture(scope="session")
def fake_crops() -> list[LabeledCrop]:
    """200 drawn vehicle crops (96 px) standing in for the simulator."""
    return [LabeledCrop.from_sample(c) for c in synthetic_crops(200, seed=1)]
