"""The ring detector network (torch): small, anchor-free, one output grid at stride 4.

A 4x4 stride-4 stem, depthwise-separable blocks down to stride 16, and a top-down path back to
stride 4 (a small FPN), then a head with the five output maps of ``pipeline.learned``. About
30 k parameters and 80 M multiply-adds at 640x400: a ring is a simple, high-contrast shape, and
the detector must stay under 10 ms for two images on two CPU cores. The receptive field (about
150 px) covers the largest ring (about 40 px at 250 mm) with its surround and skin.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from ringlocd.pipeline.learned import HEAT, STRIDE

WIDTHS = (16, 32, 48, 64)  # channels at stride 4, 4 (head), 8, 16
HEAT_PRIOR = 0.01  # initial heatmap value: the CenterNet/focal-loss prior, keeps early loss sane

assert STRIDE == 4, "the stem and the top-down path below build a stride-4 grid"


def _cbr(cin: int, cout: int, k: int = 3, stride: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def _sep(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """Depthwise 3x3 then pointwise 1x1."""
    return nn.Sequential(_cbr(cin, cin, 3, stride, groups=cin), _cbr(cin, cout, 1))


class RingNet(nn.Module):
    """Input (N, 3, H, W) float in 0..255; output (N, 5, H/4, W/4), the heatmap as logits."""

    def __init__(self, widths: tuple[int, int, int, int] = WIDTHS) -> None:
        super().__init__()
        a, b, c, d = widths
        self.stem = nn.Sequential(nn.Conv2d(3, a, 4, 4, bias=False), nn.BatchNorm2d(a), nn.ReLU())
        self.s4 = _sep(a, b)
        self.s8 = nn.Sequential(_sep(b, c, 2), _sep(c, c))
        self.s16 = nn.Sequential(_sep(c, d, 2), _sep(d, d), _sep(d, d))
        self.lat8 = _cbr(d, c, 1)
        self.top8 = _sep(c, c)
        self.lat4 = _cbr(c, b, 1)
        self.top4 = _sep(b, b)
        out = nn.Conv2d(b, 5, 1)
        bias = torch.zeros(5)
        bias[HEAT] = -math.log((1 - HEAT_PRIOR) / HEAT_PRIOR)
        out.bias = nn.Parameter(bias)
        self.head = nn.Sequential(_cbr(b, b, 3, groups=b), out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - 128.0) / 64.0  # normalisation is part of the graph: the runtime feeds raw gray
        f4 = self.s4(self.stem(x))
        f8 = self.s8(f4)
        f16 = self.s16(f8)
        f8 = self.top8(f8 + F.interpolate(self.lat8(f16), size=f8.shape[-2:], mode="nearest"))
        f4 = self.top4(f4 + F.interpolate(self.lat4(f8), size=f4.shape[-2:], mode="nearest"))
        return self.head(f4)


class Exported(nn.Module):
    """What goes into the ONNX file: the network with the heatmap through its sigmoid."""

    def __init__(self, net: RingNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.net(x)
        return torch.cat([torch.sigmoid(y[:, HEAT : HEAT + 1]), y[:, HEAT + 1 :]], dim=1)
