"""Mamba's selective scan, with mamba_ssm ``selective_scan_fn`` semantics.

    h_t = exp(delta_t * A) h_{t-1} + delta_t * B_t * u_t        (per channel d, state n)
    y_t = C_t . h_t + D * u_t,   out = y * silu(z)

Shapes: u, delta, z (b, d, l); A (d, n) real; B, C (b, n, l); D, delta_bias (d,).

Four implementations behind one function:

* ``selective_scan_ref``: a plain loop with autograd (the reference the others are held to).
* the default on CPU, ``fused_scan.FusedScan``: the recurrence in C++ (``kernels/scan.cpp``),
  one pass over the sequence per block of 16 channels with the state in registers and cache,
  built with the compiler at hand at set-up or on first use.
* where that cannot be built, the pure-PyTorch chunked algorithm (``chunked_scan.py``).
* mamba_ssm's CUDA kernel, when it is importable and the tensors are on CUDA.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from oebevseg_core.ops import cpu_kernels, fused_scan
from oebevseg_core.ops.chunked_scan import chunked_scan
from oebevseg_core.ops.gather import gather_sum
from oebevseg_core.ops.graph_mode import in_graph_mode, scan_formulation
from oebevseg_core.ops.graph_scan import graph_scan

try:  # optional fast path
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _mamba_scan_fn
except Exception:  # noqa: BLE001 - any import failure means "not available"
    _mamba_scan_fn = None

DEFAULT_CHUNK = 100  # steps per chunk of the chunked algorithm


def _prepare_delta(delta, delta_bias, delta_softplus):
    if delta_bias is not None:
        delta = delta + delta_bias[..., None]
    if delta_softplus:
        delta = F.softplus(delta)
    return delta


def _finish(y, u, D, z):
    if D is not None:
        y = y + u * D[..., None]
    if z is not None:
        y = y * F.silu(z)
    return y


def selective_scan_ref(u, delta, A, B, C, D=None, z=None, delta_bias=None,
                       delta_softplus=False):
    """Loop reference: one step at a time, autograd through every step."""
    dtype_in = u.dtype
    u, delta, A, B, C = (t.float() for t in (u, delta, A, B, C))
    delta = _prepare_delta(delta, delta_bias.float() if delta_bias is not None else None,
                           delta_softplus)
    b, d, _ = u.shape
    x = u.new_zeros(b, d, A.shape[1])
    dA = torch.exp(delta.transpose(1, 2)[..., None] * A).unbind(1)  # l x (b, d, n)
    du = (delta * u).unbind(2)  # l x (b, d)
    Bs, Cs = B.unbind(2), C.unbind(2)  # l x (b, n)
    ys = []
    for a_t, du_t, b_t, c_t in zip(dA, du, Bs, Cs):
        x = a_t * x + du_t[..., None] * b_t[:, None]
        ys.append((x * c_t[:, None]).sum(-1))
    y = torch.stack(ys, dim=2)
    out = _finish(y, u, D.float() if D is not None else None, z.float() if z is not None else z)
    return out.to(dtype_in)


def selective_scan_batched(u, delta, A, B, C, D, delta_bias, chunk: int = DEFAULT_CHUNK):
    """Several independent scans in one call, token-major, each batch element with its own
    parameters.

    u, delta (b, l, d); B, C (b, l, n); A (b, d, n); D, delta_bias (b, d); returns (b, l, d)
    in u's dtype. Otherwise ``selective_scan`` with delta_softplus=True and no z. EBC runs its
    three branches (each with its own A, D and dt bias) as one call, which amortises the
    per-step cost of the chunked algorithm, and its tensors are token-major already (the
    layout of its linear layers), so no transposes. Pure PyTorch on CPU; on CUDA with
    mamba_ssm, its kernel once per element. The reference is one ``selective_scan`` per
    element. In graph mode, ``graph_scan``.
    """
    if in_graph_mode():
        return graph_scan(u.float(), delta.float(), A.float(), B.float(), C.float(), D.float(),
                          delta_bias.float(), scan_formulation()).to(u.dtype)
    if _use_kernel(u):
        # mamba_ssm's kernel takes one A for its whole batch: one call per element.
        t = lambda x, e: x[e:e + 1].transpose(1, 2)  # noqa: E731 - (1, k, l) view
        return torch.cat([
            _mamba_scan_fn(t(u, e), t(delta, e), A[e].float(), t(B, e), t(C, e), D[e].float(),
                           None, delta_bias[e].float(), True)
            for e in range(u.shape[0])]).transpose(1, 2)
    dtype_in = u.dtype
    with torch.autocast(device_type=u.device.type, enabled=False):
        out = _scan_padded(u.float(), delta.float(), A.float(), B.float(), C.float(), D.float(),
                           delta_bias.float(), True, chunk)
    return out.to(dtype_in)


def raster_rows(orders: torch.Tensor) -> torch.Tensor:
    """(G, L) rows of the (G * L) branch-major scan outputs that hold raster token l of branch
    g: orders' inverse permutations, offset by branch."""
    g, length = orders.shape
    return torch.argsort(orders, dim=1) + torch.arange(g, device=orders.device)[:, None] * length


def selective_scan_merged(u, delta, A, B, C, D, delta_bias, orders: torch.Tensor,
                          chunk: int = DEFAULT_CHUNK, inverse: torch.Tensor | None = None):
    """``selective_scan_batched`` over G branches per batch element, each branch's output put
    back in raster order and the branches summed: EBC's scan.

    u, delta (b * G, L, d) etc. as ``selective_scan_batched``, element e = batch * G + branch;
    orders (G, L): token t of branch g is raster token orders[g, t]. Returns (b, L, d). On CPU
    with the C++ kernels, the scan writes each output row at its raster row and adds the
    branches there (no gather of (b * G, L, d) outputs, and the backward reads the merged
    gradient through the same rows); elsewhere a gather per branch and a sum (``inverse``:
    ``raster_rows(orders)``, when the caller keeps it).
    """
    g, length = orders.shape
    e = u.shape[0]
    if cpu_kernels.available(u):  # CPU only: CUDA takes the per-branch path below
        rows = orders.repeat(e // g, 1) + (torch.arange(e) // g * length)[:, None]
        dtype_in = u.dtype
        with torch.autocast(device_type=u.device.type, enabled=False):
            out = fused_scan.FusedScan.apply(u.float(), delta.float(), A.float(), B.float(),
                                             C.float(), D.float(), delta_bias.float(), True,
                                             rows, g)
        return out.to(dtype_in)
    ys = selective_scan_batched(u, delta, A, B, C, D, delta_bias, chunk=chunk)
    if inverse is None:
        inverse = raster_rows(orders)
    return gather_sum(ys.reshape(e // g, g * length, -1), inverse, orders.reshape(1, -1))


def _use_kernel(u: torch.Tensor) -> bool:
    """mamba_ssm's CUDA kernel when it imported and the tensors are on CUDA (not in graph
    mode)."""
    return _mamba_scan_fn is not None and u.is_cuda and not in_graph_mode()


def _scan_padded(uf, df, Af, Bf, Cf, Df, biasf, softplus: bool, chunk: int) -> torch.Tensor:
    """Token-major float32 (b, l, d) / (b, l, n) in, (b, l, d) out: the fused C++ kernel
    where it is built (CPU), else the chunked algorithm."""
    if cpu_kernels.available(uf):
        return fused_scan.FusedScan.apply(uf, df, Af, Bf, Cf, Df, biasf, softplus)
    return chunked_scan(uf, df, Af, Bf, Cf, Df, biasf, softplus, chunk)


def selective_scan(u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=False,
                   chunk: int = DEFAULT_CHUNK):
    """Selective scan with mamba_ssm ``selective_scan_fn`` semantics (see module docstring).

    Differentiable in every tensor argument. Returns (b, d, l) in u's dtype.
    """
    for name, t, dims in (("u", u, 3), ("delta", delta, 3), ("A", A, 2), ("B", B, 3),
                          ("C", C, 3)):
        if t.dim() != dims:
            raise ValueError(f"selective_scan: {name} must have {dims} dims, got {tuple(t.shape)}")
    if A.is_complex():
        raise ValueError("selective_scan: complex A is not supported")
    if _use_kernel(u):
        return _mamba_scan_fn(u, delta, A, B, C, D, z, delta_bias, delta_softplus)
    dtype_in = u.dtype
    f = lambda t: None if t is None else t.float()  # noqa: E731
    with torch.autocast(device_type=u.device.type, enabled=False):
        # Token-major views (b, l, k) of the (b, k, l) inputs; the scan copies each once.
        tm = lambda t: t.float().transpose(1, 2)  # noqa: E731
        out = _scan_padded(tm(u), tm(delta), A.float(), tm(B), tm(C), f(D), f(delta_bias),
                           delta_softplus, chunk).transpose(1, 2)
        if z is not None:
            out = out * F.silu(z.float())
    return out.contiguous().to(dtype_in)  # contiguous (b, d, l), as mamba_ssm returns
