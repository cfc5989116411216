"""Small shared blocks with norm and activation passed in."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

NormFn = Callable[[int], nn.Module]


def instance_norm(c: int) -> nn.Module:
    """Instance norm with a per-channel affine, as GroupNorm with one group per channel: the
    same function (statistics per sample and channel, no running statistics) and the same
    parameters as nn.InstanceNorm2d(c, affine=True), but on channels-last input it is several
    times faster and keeps channels-last output (InstanceNorm2d returned channels-first, so
    every conv after it ran in the slower layout)."""
    return nn.GroupNorm(c, c)


class ConvNormAct(nn.Sequential):
    """conv(k) -> norm -> activation, bias-free conv."""

    def __init__(self, c_in: int, c_out: int, *, kernel: int = 3, stride: int = 1,
                 norm: NormFn = nn.BatchNorm2d, act: type[nn.Module] | None = nn.ReLU) -> None:
        layers = [nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False), norm(c_out)]
        if act is not None:
            layers.append(act())
        super().__init__(*layers)


class Head(nn.Sequential):
    """conv3x3 + norm + ReLU + conv1x1: one output head of the decoder."""

    def __init__(self, c_in: int, c_out: int, *, norm: NormFn = instance_norm) -> None:
        super().__init__(ConvNormAct(c_in, c_in, norm=norm), nn.Conv2d(c_in, c_out, 1))

    @property
    def feature(self) -> nn.Module:
        return self[0]

    @property
    def out(self) -> nn.Module:
        return self[1]


def upsample_like(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    return nn.functional.interpolate(x, size=ref.shape[-2:], mode="bilinear", align_corners=False)
