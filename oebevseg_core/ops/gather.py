"""A sum of row gathers whose backward is a gather too (no index_add_ scatter)."""

from __future__ import annotations

import torch

from oebevseg_core.ops.graph_mode import in_graph_mode


class _GatherSum(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, index, adjoint):
        ctx.save_for_backward(index, adjoint)
        return _gathered(x, index)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        index, adjoint = ctx.saved_tensors
        return _gathered(g.contiguous(), adjoint), None, None


def _gathered(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    out = x.index_select(1, index[0])
    for idx in index[1:]:
        out += x.index_select(1, idx)
    return out


def gather_sum(x: torch.Tensor, index: torch.Tensor, adjoint: torch.Tensor) -> torch.Tensor:
    """sum over rows r of x.index_select(1, index[r]), for x (B, N, D) and index (R, M), whose
    backward is the same op with ``adjoint`` (R', N) instead of autograd's zero-filled
    index_add_ scatter. ``adjoint`` must be index's transpose as a 0/1 matrix: every (r, m)
    of index pointing at n appears once as adjoint[r', n] = m (EBC's orders are
    permutations, so it is a gather too). The EBC tests hold the gradients to autograd's."""
    if in_graph_mode():
        return _gathered(x, index)
    return _GatherSum.apply(x, index, adjoint)
