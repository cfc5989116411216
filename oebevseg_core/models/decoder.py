"""BEV decoder: ResNet-18 layers 1-3 down, bilinear upsampling with additive skips back up."""

from __future__ import annotations

import torch
from torch import nn

from oebevseg_core.models.layers import NormFn, instance_norm, upsample_like


class BasicBlock(nn.Module):
    """ResNet basic block (two conv3x3) with a 1x1 projection when the shape changes."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1,
                 norm: NormFn = nn.BatchNorm2d) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = norm(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = norm(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False),
                                            norm(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + (x if self.downsample is None else self.downsample(x)))


def resnet_layer(c_in: int, c_out: int, stride: int, blocks: int = 2) -> nn.Sequential:
    return nn.Sequential(BasicBlock(c_in, c_out, stride),
                         *(BasicBlock(c_out, c_out) for _ in range(blocks - 1)))


class UpsampleAdd(nn.Module):
    """Bilinear x2 -> conv1x1 -> norm, then add the skip connection (U_i = Up(U_i+1) + S_i)."""

    def __init__(self, c_in: int, c_out: int, norm: NormFn = instance_norm) -> None:
        super().__init__()
        self.proj = nn.Sequential(nn.Conv2d(c_in, c_out, 1, bias=False), norm(c_out))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.proj(upsample_like(x, skip)) + skip


class BevDecoder(nn.Module):
    """(B, C, Y, X) -> (B, C, Y, X): 7x7/2 stem, ResNet-18 layer1-3, three upsample-adds.
    ``norm`` normalises the upsample-adds (SimpleBEV's Decoder: InstanceNorm2d without affine)."""

    def __init__(self, channels: int, widths: tuple[int, int, int] = (64, 128, 256),
                 norm: NormFn = instance_norm) -> None:
        super().__init__()
        w1, w2, w3 = widths
        self.stem = nn.Sequential(nn.Conv2d(channels, w1, 7, 2, 3, bias=False),
                                  nn.BatchNorm2d(w1), nn.ReLU(inplace=True))
        self.layer1 = resnet_layer(w1, w1, 1)  # 1/2
        self.layer2 = resnet_layer(w1, w2, 2)  # 1/4
        self.layer3 = resnet_layer(w2, w3, 2)  # 1/8
        self.up3 = UpsampleAdd(w3, w2, norm)
        self.up2 = UpsampleAdd(w2, w1, norm)
        self.up1 = UpsampleAdd(w1, channels, norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s1 = self.layer1(self.stem(x))
        s2 = self.layer2(s1)
        s3 = self.layer3(s2)
        return self.up1(self.up2(self.up3(s3, s2), s1), x)
