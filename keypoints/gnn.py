"""Keypoint graph network: completes and corrects the 12 keypoints (torch; training only).

After the 2D-KGNN of Reddy et al. (2019) used in the seed report: every keypoint is a
node with features (x, y, confidence, type one-hot); layers of graph attention over the
complete graph, with a learned per-type-pair bias initialised from the skeleton, pass
shape information between nodes. Each node then classifies its visibility (outside /
occluded / visible; cross-entropy) and regresses a correction of its location, so an
occluded keypoint is placed from the visible ones.

The hourglass' class probabilities are appended to every node, since the rigid shape
that ties the nodes together depends on the vehicle class.

Coordinates in and out are normalised crop coordinates: ``(px + 0.5) / S * 2 - 1``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from keypoints.schema import NUM_CLASSES, NUM_KEYPOINTS, SKELETON


@dataclass(frozen=True)
class GraphConfig:
    hidden: int = 96
    layers: int = 3
    heads: int = 4

    def to_dict(self) -> dict:
        return asdict(self)


class GraphAttention(nn.Module):
    """Multi-head attention over the 12 nodes with a learned per-type-pair bias."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"hidden width {dim} not divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        adj = torch.zeros(NUM_KEYPOINTS, NUM_KEYPOINTS)
        for a, b in SKELETON:
            adj[a, b] = adj[b, a] = 1.0
        adj += torch.eye(NUM_KEYPOINTS)
        self.edge_bias = nn.Parameter(adj.unsqueeze(0).repeat(heads, 1, 1))
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, 2 * dim), nn.ReLU(inplace=True), nn.Linear(2 * dim, dim)
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        n, k, d = h.shape
        dh = d // self.heads
        q, kk, v = self.qkv(self.norm1(h)).reshape(n, k, 3, self.heads, dh).permute(2, 0, 3, 1, 4)
        att = torch.softmax(q @ kk.transpose(-1, -2) * dh**-0.5 + self.edge_bias, dim=-1)
        msg = (att @ v).transpose(1, 2).reshape(n, k, d)
        h = h + self.out(msg)
        return h + self.mlp(self.norm2(h))


class KeypointGraph(nn.Module):
    """(x, y, conf, type) nodes + class probabilities -> visibility logits and refined xy.

    forward(xy_norm (N,12,2), conf (N,12), class_prob (N,6)) returns
    ``vis_logits`` (N,12,3) over (outside, occluded, visible) and ``xy_norm`` (N,12,2).
    """

    def __init__(self, config: GraphConfig | None = None):
        super().__init__()
        cfg = config or GraphConfig()
        self.config = cfg
        self.register_buffer("types", torch.eye(NUM_KEYPOINTS), persistent=False)
        self.embed = nn.Sequential(
            nn.Linear(3 + NUM_KEYPOINTS + NUM_CLASSES, cfg.hidden),
            nn.ReLU(inplace=True),
            nn.Linear(cfg.hidden, cfg.hidden),
        )
        self.layers = nn.ModuleList(
            GraphAttention(cfg.hidden, cfg.heads) for _ in range(cfg.layers)
        )
        self.norm = nn.LayerNorm(cfg.hidden)
        self.vis_head = nn.Linear(cfg.hidden, 3)
        self.loc_head = nn.Linear(cfg.hidden, 2)
        nn.init.zeros_(self.loc_head.weight)  # start as the identity on locations
        nn.init.zeros_(self.loc_head.bias)

    def forward(
        self, xy_norm: torch.Tensor, conf: torch.Tensor, class_prob: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        n = xy_norm.shape[0]
        types = self.types.unsqueeze(0).expand(n, -1, -1)
        cls = class_prob.unsqueeze(1).expand(-1, NUM_KEYPOINTS, -1)
        h = self.embed(torch.cat([xy_norm, conf.unsqueeze(-1), types, cls], dim=-1))
        for layer in self.layers:
            h = layer(h)
        h = self.norm(h)
        return {"vis_logits": self.vis_head(h), "xy_norm": xy_norm + self.loc_head(h)}


def normalise_xy(xy_px: torch.Tensor, size: int) -> torch.Tensor:
    """Crop pixels (centres on integers) -> [-1, 1] across the crop."""
    return (xy_px + 0.5) * (2.0 / size) - 1.0


def denormalise_xy(xy_norm: torch.Tensor, size: int) -> torch.Tensor:
    return (xy_norm + 1.0) * (size / 2.0) - 0.5
