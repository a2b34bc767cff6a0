from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from keypoints.gnn import (  # noqa: E402
    GraphConfig,
    KeypointGraph,
    denormalise_xy,
    normalise_xy,
)


def test_shapes_and_identity_at_initialisation():
    torch.manual_seed(0)
    g = KeypointGraph(GraphConfig(hidden=32, layers=2, heads=4)).eval()
    xy = torch.rand(5, 12, 2) * 2 - 1
    conf = torch.rand(5, 12)
    cls = torch.softmax(torch.rand(5, 6), -1)
    out = g(xy, conf, cls)
    assert out["vis_logits"].shape == (5, 12, 3)
    # the location head starts at zero: the network begins as the identity on positions
    assert torch.equal(out["xy_norm"], xy)


def test_nodes_exchange_information():
    torch.manual_seed(0)
    g = KeypointGraph(GraphConfig(hidden=32, layers=2, heads=4)).eval()
    torch.nn.init.normal_(g.loc_head.weight)
    xy = torch.zeros(1, 12, 2)
    conf = torch.ones(1, 12)
    cls = torch.full((1, 6), 1 / 6)
    base = g(xy, conf, cls)["xy_norm"]
    moved = xy.clone()
    moved[0, 0] = torch.tensor([0.5, -0.5])
    other = g(moved, conf, cls)["xy_norm"]
    # moving keypoint 0 changes the prediction for keypoint 11 (message passing)
    assert (other[0, 11] - base[0, 11]).abs().max().item() > 1e-4


def test_normalisation_round_trip_and_corners():
    px = torch.tensor([[[-0.5, -0.5], [63.5, 63.5], [31.5, 10.0]]])
    n = normalise_xy(px, 64)
    assert n[0, 0].tolist() == [-1.0, -1.0] and n[0, 1].tolist() == [1.0, 1.0]
    assert torch.allclose(denormalise_xy(n, 64), px, atol=1e-5)


def test_heads_must_divide_width():
    with pytest.raises(ValueError, match="divisible"):
        KeypointGraph(GraphConfig(hidden=30, heads=4))
