"""The selective scan in standard operators only, for a graph exporter (graph mode).

The same chunked algorithm as ``chunked_scan`` (forward only, as inference needs), written
without in-place buffers or custom autograd, in one of two formulations:

* ``unrolled``: the loops over the steps of a chunk and over the chunks are Python loops, so
  the traced graph holds every step (2 T + chunks steps of a few elementwise operators and one
  small matmul each).
* ``loop``: the same three loops as ``torch`` scans (``torch._higher_order_ops.scan``), which
  the ONNX exporter writes as ONNX ``Scan`` operators: a graph of constant size.

The sequence is cut into chunks of T steps, T about sqrt(L / 2), which minimises the
sequential steps 2 T + L / T. Pass 1 runs every chunk from a zero state at once, pass 2
carries the true start state of each chunk through the chunk decays, pass 3 produces the
outputs from those states. Decays are only ever multiplied, as in ``chunked_scan``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def chunk_steps(length: int) -> int:
    """Steps per chunk that minimise the sequential steps 2 T + ceil(L / T)."""
    return max(1, min(length, round(math.sqrt(length / 2))))


def graph_scan(u, delta, A, B, C, D, delta_bias, formulation: str = "unrolled",
               chunk: int | None = None) -> torch.Tensor:
    """``selective_scan_batched``'s contract (delta_softplus=True, no z): token-major float32
    u, delta (b, l, d); B, C (b, l, n); A (b, d, n); D, delta_bias (b, d) -> (b, l, d)."""
    e, length, d = u.shape
    n = A.shape[-1]
    T = chunk or chunk_steps(length)
    nc = -(-length // T)
    pad = nc * T - length
    dt = _softplus(delta + delta_bias[:, None])
    du = dt * u
    if pad:  # padded steps come last and their outputs are dropped
        dt, du, B, C = (F.pad(t, (0, 0, 0, pad)) for t in (dt, du, B, C))
    step_major = lambda t: t.reshape(e, nc, T, t.shape[-1]).permute(2, 0, 1, 3)  # noqa: E731
    dtT, duT, BT, CT = (step_major(t) for t in (dt, du, B, C))  # (T, b, nc, d | n)
    An = A.transpose(1, 2)[:, None]  # (b, 1, n, d)
    decay = torch.exp(dtT.sum(0)[:, :, None] * An)  # (b, nc, n, d): a whole chunk's decay
    zeros = u.new_zeros(e, nc, n, d)
    if formulation == "unrolled":
        h = zeros
        for t in range(T):
            h = _step(h, dtT[t], duT[t], BT[t], An)
        starts = [u.new_zeros(e, n, d)]
        for c in range(1, nc):
            starts.append(decay[:, c - 1] * starts[-1] + h[:, c - 1])
        h = torch.stack(starts, 1)
        ys = []
        for t in range(T):
            h = _step(h, dtT[t], duT[t], BT[t], An)
            ys.append(torch.matmul(CT[t][:, :, None], h)[:, :, 0])  # C_t . h_t (b, nc, d)
        y = torch.stack(ys, 2)  # (b, nc, T, d)
    elif formulation == "loop":
        y = _looped(zeros, dtT, duT, BT, CT, An, decay)
    else:
        raise ValueError(f"unknown scan formulation {formulation!r}")
    return y.reshape(e, nc * T, d)[:, :length] + u * D[:, None]


def _step(h, dt, du, Bt, An):
    """h <- exp(dt A) h + du B for one step of every chunk: h (b, nc, n, d)."""
    return torch.exp(dt[:, :, None] * An) * h + du[:, :, None] * Bt[..., None]


def _looped(zeros, dtT, duT, BT, CT, An, decay):
    """The three passes as scans (ONNX Scan). The bodies see A at the states' full shape
    (the exporter's tracer does not broadcast a captured tensor's unit axes)."""
    from torch._higher_order_ops.scan import scan

    An = An.expand(zeros.shape).contiguous()

    def local(h, xs):
        h = _dense(_step(h, *xs, An))
        return h, h.new_zeros(())

    h, _ = scan(local, _dense(zeros), (dtT, duT, BT))

    def carry_chunks(start, xs):
        dec, loc = xs
        return _dense(dec * start + loc), start.clone()

    chunk_major = (decay.transpose(0, 1), h.transpose(0, 1))
    _, starts = scan(carry_chunks, _dense(zeros[:, 0]), chunk_major)

    def outputs(h, xs):
        dt, du, Bt, Ct = xs
        h = _dense(_step(h, dt, du, Bt, An))
        return h, torch.matmul(Ct[:, :, None], h)[:, :, 0]

    _, ys = scan(outputs, _dense(starts.transpose(0, 1)), (dtT, duT, BT, CT))  # (T, b, nc, d)
    return ys.permute(1, 2, 0, 3)


def _dense(t: torch.Tensor) -> torch.Tensor:
    """A copy with row-major strides, unit axes included (a scan's carry must keep its
    metadata from step to step, and ``contiguous`` leaves a unit axis's stride as it was)."""
    return t.clone(memory_format=torch.contiguous_format)


def _softplus(x: torch.Tensor) -> torch.Tensor:
    """log(1 + e^x) as max(x, 0) + log(1 + e^-|x|): the same function in operators that
    runtimes vectorise (onnxruntime's Softplus measured tens of times slower per element)."""
    return torch.relu(x) + torch.log(1 + torch.exp(-x.abs()))
