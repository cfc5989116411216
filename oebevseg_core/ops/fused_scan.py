"""The fused selective scan on CPU: autograd around the scan of ``kernels/scan.cpp``."""

from __future__ import annotations

import torch

from oebevseg_core.ops.chunked_scan import _to_shape  # (b, d) -> the parameter's shape
from oebevseg_core.ops.cpu_kernels import library

CHECKPOINT_STEPS = 64  # states kept every this many steps for the backward's recompute


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _per_batch(p: torch.Tensor | None, b: int) -> torch.Tensor | None:
    """A per-channel parameter (d,) or (b, d) -> contiguous float32 (b, d)."""
    return None if p is None else (p[None] if p.dim() == 1 else p).expand(b, -1).contiguous()


def _strides(*ts: torch.Tensor) -> torch.Tensor:
    """The (b, l, channel) strides of each tensor, as the kernel's int64 array."""
    return torch.tensor([t.stride() for t in ts], dtype=torch.int64)


class FusedScan(torch.autograd.Function):
    """out (b, l, d) = scan(u, delta') + D u, delta' = softplus(delta + delta_bias) (each part
    optional), on float32 u, delta (b, l, d), A (d, n) or (b, d, n), B, C (b, l, n) of any
    strides; D and delta_bias (d,) or (b, d). The output has u's memory layout, so a (b, d, l)
    caller gets a (b, d, l)-contiguous result without a transpose.

    With ``out_rows`` (b, l) int64 and ``branches`` k, the output is (b / k, l, d): step t of
    element e is added at row out_rows[e, t] % l of output e // k (out_rows holds
    (e // k) * l + row), so k consecutive scans land merged, each in its own token order.

    The states live only inside the kernel: the backward recomputes them from checkpoints
    every CHECKPOINT_STEPS steps, so the forward keeps its inputs and
    b * l / CHECKPOINT_STEPS * n * d floats."""

    @staticmethod
    def forward(ctx, u, delta, A, B, C, D, delta_bias, softplus: bool, out_rows=None,
                branches: int = 1):
        b, length, d = u.shape
        n = A.shape[-1]
        An = A.transpose(-1, -2).expand(b, n, d).contiguous()  # (b, n, d)
        Db, biasb = _per_batch(D, b), _per_batch(delta_bias, b)
        if out_rows is None:
            y = torch.empty_like(u)
        else:
            out_rows = out_rows.contiguous()
            y = torch.zeros(b // branches, length, d)
        grad = any(ctx.needs_input_grad[:7])
        ckpt = torch.empty(b, -(-length // CHECKPOINT_STEPS), n, d) if grad else None
        strides = _strides(u, delta, B, C, y)
        library().oebevseg_scan_fwd(
            _ptr(u), _ptr(delta), _ptr(biasb), _ptr(Db), _ptr(An), _ptr(B), _ptr(C), _ptr(y),
            _ptr(ckpt), _ptr(strides), _ptr(out_rows), branches, b, length, d, n,
            CHECKPOINT_STEPS, int(softplus), torch.get_num_threads())
        if grad:
            ctx.save_for_backward(u, delta, A, An, B, C, ckpt, D, delta_bias, Db, biasb,
                                  out_rows)
        ctx.softplus = softplus
        return y

    @staticmethod
    def backward(ctx, gy):
        u, delta, A, An, B, C, ckpt, D, delta_bias, Db, biasb, out_rows = ctx.saved_tensors
        b, length, d = u.shape
        n = A.shape[-1]
        g = gy.float() if out_rows is None else gy.float().contiguous()
        du, ddelta, dA = torch.empty_like(u), torch.empty_like(u), torch.empty(b, n, d)
        dB, dC = torch.empty_like(B), torch.empty_like(C)
        want_D = D is not None and ctx.needs_input_grad[5]
        want_bias = delta_bias is not None and ctx.needs_input_grad[6]
        dD = torch.empty(b, d) if want_D else None
        dbias = torch.empty(b, d) if want_bias else None
        strides = _strides(u, delta, B, C, g, du, ddelta, dB, dC)
        library().oebevseg_scan_bwd(
            _ptr(u), _ptr(delta), _ptr(biasb), _ptr(Db), _ptr(An), _ptr(B), _ptr(C),
            _ptr(ckpt), _ptr(g), _ptr(du), _ptr(ddelta), _ptr(dA), _ptr(dB), _ptr(dC),
            _ptr(dD), _ptr(dbias), _ptr(strides), _ptr(out_rows), b, length, d, n,
            CHECKPOINT_STEPS, int(ctx.softplus), torch.get_num_threads())
        dA = dA.transpose(1, 2)
        dA = dA.sum(0) if A.dim() == 2 else dA
        gD = _to_shape(dD, D) if want_D else None
        gbias = _to_shape(dbias, delta_bias) if want_bias else None
        return du, ddelta, dA, dB, dC, gD, gbias, None, None, None
