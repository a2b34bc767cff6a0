"""Stacked hourglass for the 12 vehicle keypoints, sized for the edge (torch; training only).

Newell et al. 2016 as described in the seed report: residual modules, max-pool down
``order`` times, nearest-neighbour up-sampling and a skip branch at every scale; one or
two stacks with intermediate supervision. A global-pooled class head on the last stack's
features names the vehicle class so a class-agnostic detector still yields a class.

Decoding is a soft-argmax over each heat map (differentiable, exports to plain ONNX ops):
``p = softmax(beta * h)`` over the cells, coordinates = expectation of the cell centres.
Coordinates are crop pixels with pixel centres on integers (OpenCV convention).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as F

from keypoints.schema import NUM_CLASSES, NUM_KEYPOINTS


@dataclass(frozen=True)
class HourglassConfig:
    """Size of the network; stored in checkpoints so a model rebuilds itself."""

    input_size: int = 64  # crop side, px
    channels: int = 64  # feature width inside the hourglass
    stacks: int = 1
    order: int = 3  # number of max-pool steps inside one hourglass
    stem_stride: int = 4  # heat-map side = input_size / stem_stride
    beta: float = 25.0  # soft-argmax sharpness on heat maps with a peak ~1

    @property
    def heatmap_size(self) -> int:
        return self.input_size // self.stem_stride

    def to_dict(self) -> dict:
        return asdict(self)


class ConvBnRelu(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int = 3, stride: int = 1, relu: bool = True):
        layers: list[nn.Module] = [
            nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
            nn.BatchNorm2d(cout),
        ]
        if relu:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class Residual(nn.Module):
    """Bottleneck residual module (1x1 -> 3x3 -> 1x1) with a 1x1 skip when widths differ.

    Post-activation (conv-BN-ReLU) order so onnxruntime folds every BN into its conv.
    """

    def __init__(self, cin: int, cout: int):
        super().__init__()
        mid = max(cout // 2, 8)
        self.body = nn.Sequential(
            ConvBnRelu(cin, mid, 1), ConvBnRelu(mid, mid, 3), ConvBnRelu(mid, cout, 1, relu=False)
        )
        self.skip = nn.Identity() if cin == cout else ConvBnRelu(cin, cout, 1, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.skip(x))


class Hourglass(nn.Module):
    """One hourglass of ``order`` levels; input side must be divisible by 2**order."""

    def __init__(self, order: int, channels: int):
        super().__init__()
        self.up1 = Residual(channels, channels)
        self.low1 = Residual(channels, channels)
        self.low2 = Hourglass(order - 1, channels) if order > 1 else Residual(channels, channels)
        self.low3 = Residual(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        up1 = self.up1(x)
        low = self.low3(self.low2(self.low1(F.max_pool2d(x, 2))))
        return up1 + F.interpolate(low, scale_factor=2.0, mode="nearest")


def soft_argmax(heat: torch.Tensor, beta: float, stride: int) -> torch.Tensor:
    """Expected cell-centre position under ``softmax(beta * heat)``.

    heat: (N, K, H, W) -> (N, K, 2) crop pixels (x, y), pixel centres on integers.
    """
    n, k, h, w = heat.shape
    prob = torch.softmax(beta * heat.reshape(n, k, h * w), dim=-1).reshape(n, k, h, w)
    # centre of cell j in input pixels: j*stride + (stride-1)/2
    xs = torch.arange(w, dtype=heat.dtype, device=heat.device) * stride + (stride - 1) / 2
    ys = torch.arange(h, dtype=heat.dtype, device=heat.device) * stride + (stride - 1) / 2
    x = (prob.sum(dim=2) * xs).sum(dim=-1)
    y = (prob.sum(dim=3) * ys).sum(dim=-1)
    return torch.stack([x, y], dim=-1)


class KeypointHourglass(nn.Module):
    """Image crop -> heat maps, decoded keypoints, peak confidences and class logits.

    forward(image) with image (N, 3, S, S) float BGR in 0..255 returns a dict:
    ``heatmaps`` list of (N, 12, S/s, S/s) per stack, ``xy`` (N, 12, 2) crop px from the
    last stack, ``conf`` (N, 12) heat-map peak in 0..1, ``class_logits`` (N, 6).
    """

    def __init__(self, config: HourglassConfig | None = None):
        super().__init__()
        cfg = config or HourglassConfig()
        if cfg.heatmap_size % (2**cfg.order):
            raise ValueError(
                f"heat-map side {cfg.heatmap_size} not divisible by 2**order={2**cfg.order}"
            )
        self.config = cfg
        c = cfg.channels
        stem: list[nn.Module] = [ConvBnRelu(3, c // 2, 3, stride=2)]
        if cfg.stem_stride == 4:
            stem += [Residual(c // 2, c // 2), nn.MaxPool2d(2)]
        elif cfg.stem_stride != 2:
            raise ValueError(f"stem_stride must be 2 or 4, got {cfg.stem_stride}")
        stem.append(Residual(c // 2, c))
        self.stem = nn.Sequential(*stem)
        self.hourglasses = nn.ModuleList(Hourglass(cfg.order, c) for _ in range(cfg.stacks))
        self.features = nn.ModuleList(
            nn.Sequential(Residual(c, c), ConvBnRelu(c, c, 1)) for _ in range(cfg.stacks)
        )
        self.heads = nn.ModuleList(nn.Conv2d(c, NUM_KEYPOINTS, 1) for _ in range(cfg.stacks))
        for head in self.heads:  # start from flat heat maps: no spurious peaks to unlearn
            nn.init.normal_(head.weight, std=1e-3)
            nn.init.zeros_(head.bias)
        # re-inject features and heat maps between stacks (intermediate supervision)
        self.merge_feat = nn.ModuleList(nn.Conv2d(c, c, 1) for _ in range(cfg.stacks - 1))
        self.merge_heat = nn.ModuleList(
            nn.Conv2d(NUM_KEYPOINTS, c, 1) for _ in range(cfg.stacks - 1)
        )
        self.class_head = nn.Sequential(nn.Linear(2 * c, c), nn.ReLU(inplace=True))
        self.class_out = nn.Linear(c, NUM_CLASSES)

    def forward(self, image: torch.Tensor) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        x = self.stem(image * (1.0 / 255.0) - 0.5)
        heatmaps: list[torch.Tensor] = []
        feat = x
        for i, hg in enumerate(self.hourglasses):
            feat = self.features[i](hg(x))
            heat = self.heads[i](feat)
            heatmaps.append(heat)
            if i < len(self.hourglasses) - 1:
                x = x + self.merge_feat[i](feat) + self.merge_heat[i](heat)
        pooled = torch.cat([feat.mean(dim=(2, 3)), feat.amax(dim=(2, 3))], dim=1)
        class_logits = self.class_out(self.class_head(pooled))
        last = heatmaps[-1]
        xy = soft_argmax(last, self.config.beta, self.config.stem_stride)
        conf = last.amax(dim=(2, 3)).clamp(0.0, 1.0)
        return {"heatmaps": heatmaps, "xy": xy, "conf": conf, "class_logits": class_logits}


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
