"""ResNet bottleneck stages (He et al.; torchvision's v1.5 layout: the stride on the 3x3 conv),
with torchvision's parameter names, so that a ResNet-101 trained elsewhere loads key for key.
The project keeps torchvision out of its dependencies; these few blocks are all it needs."""

from __future__ import annotations

import torch
from torch import nn

EXPANSION = 4


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (stride) -> 1x1 x4, BatchNorm after each, ReLU, identity or projected skip."""

    def __init__(self, c_in: int, width: int, stride: int = 1) -> None:
        super().__init__()
        c_out = width * EXPANSION
        self.conv1 = nn.Conv2d(c_in, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, c_out, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False),
                                            nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return self.relu(y + (x if self.downsample is None else self.downsample(x)))


def bottleneck_stage(c_in: int, width: int, blocks: int, stride: int) -> nn.Sequential:
    """torchvision's ``_make_layer`` for Bottleneck: the first block changes shape."""
    return nn.Sequential(Bottleneck(c_in, width, stride),
                         *(Bottleneck(width * EXPANSION, width) for _ in range(blocks - 1)))


def resnet_stem() -> list[nn.Module]:
    """conv1 (7x7/2), bn1, relu, maxpool (3x3/2): torchvision's first four children."""
    return [nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2, 1)]
