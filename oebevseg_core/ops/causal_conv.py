"""EBC's causal depthwise conv1d along the tokens, followed by SiLU.

On CPU with the C++ kernels built (``cpu_kernels``), one pass per block of channels forward
and one backward, in place of PyTorch's depthwise conv backward, which is slow on CPU.
Elsewhere, conv2d on the token-major layout.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from oebevseg_core.ops import cpu_kernels

MAX_TAPS = 16  # the kernel's limit on the conv width (Mamba uses 4)


def _conv_torch(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """x (B, L, C), weight (C, k), bias (C) -> pre-activation (B, L, C).

    Token-major x is already a channels-last (B, C, 1, L) image, so this is one depthwise
    conv2d with no layout change (it measured faster than k shifted multiply-adds, and than
    transposing for conv1d).
    """
    b, length, c = x.shape
    k = weight.shape[-1]
    img = x.transpose(1, 2).unsqueeze(2)  # (B, C, 1, L)
    out = F.conv2d(img, weight.reshape(c, 1, 1, k), bias, padding=(0, k - 1),
                   groups=c)[..., :length]
    return out.squeeze(2).transpose(1, 2)


class _CausalConvSilu(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias):
        b, length, c = x.shape
        k = weight.shape[-1]
        out = torch.empty_like(x)
        cpu_kernels.library().oebevseg_causal_conv_fwd(
            x.data_ptr(), weight.data_ptr(), bias.data_ptr(), out.data_ptr(), b, length, c, k,
            torch.get_num_threads())
        ctx.save_for_backward(x, weight, bias)
        return out

    @staticmethod
    def backward(ctx, g):
        x, weight, bias = ctx.saved_tensors
        b, length, c = x.shape
        k = weight.shape[-1]
        g = g.float().contiguous()
        gx, gw, gbias = torch.empty_like(x), torch.empty(c, k), torch.empty(c)
        cpu_kernels.library().oebevseg_causal_conv_bwd(
            x.data_ptr(), weight.data_ptr(), bias.data_ptr(), g.data_ptr(), gx.data_ptr(),
            gw.data_ptr(), gbias.data_ptr(), b, length, c, k, torch.get_num_threads())
        return gx, gw, gbias


def causal_conv_silu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """silu(causal depthwise conv1d of x along its tokens): x (B, L, C), weight (C, k), bias
    (C) -> (B, L, C) in x's dtype. nn.Conv1d with padding k - 1, cut to L, then SiLU."""
    if cpu_kernels.available(x) and weight.shape[-1] <= MAX_TAPS:
        f32 = lambda t: t.float().contiguous()  # noqa: E731
        with torch.autocast(device_type="cpu", enabled=False):
            return _CausalConvSilu.apply(f32(x), f32(weight), f32(bias)).to(x.dtype)
    return F.silu(_conv_torch(x, weight, bias))
