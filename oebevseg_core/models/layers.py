"""Small shared blocks with norm and activation passed in."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from oebevseg_core.ops.graph_mode import in_graph_mode

NormFn = Callable[[int], nn.Module]


class InstanceNorm(nn.GroupNorm):
    """Instance norm with a per-channel affine, as GroupNorm with one group per channel: the
    same function (statistics per sample and channel, no running statistics) and the same
    parameters as nn.InstanceNorm2d(c, affine=True), but on channels-last input it is several
    times faster and keeps channels-last output (InstanceNorm2d returned channels-first, so
    every conv after it ran in the slower layout).

    On channels-last float32 input with gradients wanted (outside autocast and graph mode) the
    backward is ``_ChannelsLastInstanceNorm``'s: torch's own GroupNorm backward is several
    times slower than it on channels-last input (bench/bench_bev_backward.py).
    """

    def __init__(self, channels: int, eps: float = 1e-5) -> None:
        super().__init__(channels, channels, eps=eps)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (x.dim() == 4 and x.dtype == torch.float32 and torch.is_grad_enabled()
                and x.is_contiguous(memory_format=torch.channels_last)
                and not x.is_contiguous() and not torch.is_autocast_enabled(x.device.type)
                and not in_graph_mode()):
            return _ChannelsLastInstanceNorm.apply(x, self.weight, self.bias, self.eps)
        return super().forward(x)


class _ChannelsLastInstanceNorm(torch.autograd.Function):
    """y = (x - mean) * rstd * w + b per (sample, channel), with the backward written as
    dx = a g + b' x + c' per (sample, channel) from two channel sums (g and g x): three
    elementwise passes that keep the channels-last layout."""

    @staticmethod
    def forward(ctx, x, weight, bias, eps):
        n, c, h, w = x.shape
        y, mean, rstd = torch.native_group_norm(x, weight, bias, n, c, h * w, c, eps)
        ctx.save_for_backward(x, weight, mean, rstd)
        return y

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        x, weight, mean, rstd = ctx.saved_tensors
        n, c, h, w = x.shape
        hw = h * w
        sum_g = g.sum((2, 3))  # (N, C)
        sum_gxhat = rstd * ((g * x).sum((2, 3)) - mean * sum_g)  # sum of g * xhat
        dx = None
        if ctx.needs_input_grad[0]:
            # dx = rstd w (g - mean(g) - xhat mean(g xhat)) = a g + b x + c0
            a = rstd * weight
            b = -(rstd * a) * sum_gxhat / hw
            c0 = -a * sum_g / hw - mean * b
            dx = g * a.view(n, c, 1, 1)
            dx.addcmul_(x, b.view(n, c, 1, 1)).add_(c0.view(n, c, 1, 1))
        dw = sum_gxhat.sum(0) if ctx.needs_input_grad[1] else None
        db = sum_g.sum(0) if ctx.needs_input_grad[2] else None
        return dx, dw, db, None


def instance_norm(c: int) -> nn.Module:
    """``InstanceNorm(c)``: what the model's BEV blocks, heads and neck normalise with."""
    return InstanceNorm(c)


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
