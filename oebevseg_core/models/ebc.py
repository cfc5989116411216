"""Environment-aware BEV Compressor (paper Algorithm 1) with the Bi-Surround Scan.

The fused BEV features (B, D, H, W) are cut into 2x2 patches without parameters (average
pool), giving H/2 x W/2 tokens (10,000 on the paper grid). A shared LayerNorm and input
projection give x and the gate z (expand 2). Each scan branch has its own causal depthwise
conv1d + SiLU, its own projections to B, C (d_state) and delta (dt_rank = ceil(D / 16),
softplus, Mamba's dt-bias and A_log initialisation) and its own D, and scans the tokens in its
own order: ``forward`` (raster), ``forward_surround`` (square rings from the centre outwards,
zone A then B then C, each ring clockwise seen from above) and ``backward_surround`` (the
reverse). Outputs go back to raster order, are gated by SiLU(z), summed, projected out,
upsampled back to (H, W) (nearest: the patch is undone without parameters) and added to the
input.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from oebevseg_core.ops.causal_conv import causal_conv_silu
from oebevseg_core.ops.gather import gather_sum
from oebevseg_core.ops.graph_mode import in_graph_mode
from oebevseg_core.ops.selective_scan import raster_rows, selective_scan_merged

SCAN_BRANCHES = ("forward", "forward_surround", "backward_surround")


def scan_orders(h: int, w: int) -> dict[str, torch.LongTensor]:
    """Token orders over a row-major [h, w] patch grid in BEV layout (row = y, column = x).

    ``forward`` is raster order. ``forward_surround`` visits square rings around the grid
    centre (Chebyshev distance) from the innermost outwards; within a ring cells go clockwise
    seen from above, starting straight ahead (+x) and turning towards the right (-y), then
    back, then left. ``backward_surround`` is ``forward_surround`` reversed.
    """
    rows = torch.arange(h, dtype=torch.float64)[:, None].expand(h, w)
    cols = torch.arange(w, dtype=torch.float64)[None, :].expand(h, w)
    dy = rows - (h - 1) / 2  # +y (left) with the row index
    dx = cols - (w - 1) / 2  # +x (forward) with the column index
    ring = torch.floor(torch.maximum(dy.abs(), dx.abs()) + 1e-9)
    # Clockwise from above = decreasing heading atan2(y, x), starting at heading 0.
    clockwise = torch.remainder(-torch.atan2(dy, dx), 2 * math.pi)
    clockwise = torch.where(clockwise > 2 * math.pi - 1e-9, torch.zeros_like(clockwise),
                            clockwise)
    key = ring.flatten() * 10.0 + clockwise.flatten()  # ring first, then angle in [0, 2 pi)
    surround = torch.argsort(key, stable=True)
    return {"forward": torch.arange(h * w), "forward_surround": surround,
            "backward_surround": surround.flip(0)}


class ScanBranch(nn.Module):
    """One Mamba scan direction's parameters: conv1d, x -> (dt, B, C), dt bias, A, D.

    EBC runs all its branches together (weights stacked along a branch axis), so this module
    only holds and initialises the parameters.
    """

    def __init__(self, d_inner: int, d_state: int, d_conv: int, dt_rank: int,
                 dt_min: float = 1e-3, dt_max: float = 0.1, dt_floor: float = 1e-4) -> None:
        super().__init__()
        self.d_state, self.dt_rank = d_state, dt_rank
        self.conv1d = nn.Conv1d(d_inner, d_inner, d_conv, groups=d_inner, padding=d_conv - 1)
        self.x_proj = nn.Linear(d_inner, dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(dt_rank, d_inner, bias=True)
        # Mamba's initialisation: dt in [dt_min, dt_max] log-uniformly through the softplus.
        nn.init.uniform_(self.dt_proj.weight, -dt_rank ** -0.5, dt_rank ** -0.5)
        dt = torch.exp(torch.rand(d_inner) * (math.log(dt_max) - math.log(dt_min))
                       + math.log(dt_min)).clamp(min=dt_floor)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        A = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(d_inner, 1)
        self.A_log = nn.Parameter(torch.log(A))
        self.D = nn.Parameter(torch.ones(d_inner))


def add_to_patches(cells: torch.Tensor, tokens: torch.Tensor, patch: int) -> torch.Tensor:
    """cells (B, H, W, D) plus each P x P patch's token from tokens (B, H/P * W/P, D), in
    raster order: (B, H, W, D). The tokens' gradient is each patch's sum of the cells'
    gradient, taken as a sum pool over the channels-last gradient (autograd's reduction of the
    broadcast over the patch axes is several times slower on CPU: bench/bench_bev_backward.py).
    In graph mode, the plain broadcast."""
    if in_graph_mode():
        return _broadcast_to_patches(cells, tokens, patch)
    return _AddToPatches.apply(cells, tokens, patch)


def _broadcast_to_patches(cells, tokens, patch):
    b, hh, ww, d = cells.shape
    h, w = hh // patch, ww // patch
    res = cells.view(b, h, patch, w, patch, d) + tokens.view(b, h, 1, w, 1, d)
    return res.view(b, hh, ww, d)


class _AddToPatches(torch.autograd.Function):
    @staticmethod
    def forward(ctx, cells, tokens, patch):
        ctx.patch, ctx.dtypes = patch, (cells.dtype, tokens.dtype)
        return _broadcast_to_patches(cells, tokens, patch)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        b, d = g.shape[0], g.shape[3]
        g_cells = g_tokens = None
        if ctx.needs_input_grad[0]:
            g_cells = g.to(ctx.dtypes[0])
        if ctx.needs_input_grad[1]:
            pooled = F.avg_pool2d(g.permute(0, 3, 1, 2), ctx.patch, divisor_override=1)
            g_tokens = pooled.permute(0, 2, 3, 1).reshape(b, -1, d).to(ctx.dtypes[1])
        return g_cells, g_tokens, None


class EBC(nn.Module):
    """(B, D, H, W) -> (B, D, H, W): Algorithm 1 on 2x2-patch tokens, with a residual."""

    def __init__(self, d_model: int, grid_hw: tuple[int, int], *, mode: str = "surround",
                 patch: int = 2, expand: int = 2, d_state: int = 16, d_conv: int = 4,
                 scan_chunk: int = 100) -> None:
        super().__init__()
        if mode not in ("normal", "surround"):
            raise ValueError(f"EBC mode must be 'normal' or 'surround', got {mode!r}")
        self.patch, self.scan_chunk = patch, scan_chunk
        d_inner = expand * d_model
        dt_rank = math.ceil(d_model / 16)
        self.norm = nn.LayerNorm(d_model)
        self.in_proj = nn.Linear(d_model, 2 * d_inner, bias=False)
        self.branch_names = SCAN_BRANCHES if mode == "surround" else SCAN_BRANCHES[:1]
        self.branches = nn.ModuleList(ScanBranch(d_inner, d_state, d_conv, dt_rank)
                                      for _ in self.branch_names)
        self.out_proj = nn.Linear(d_inner, d_model, bias=False)
        h, w = grid_hw[0] // patch, grid_hw[1] // patch
        orders = scan_orders(h, w)
        # Token i of branch g is raster token orders[g][i].
        G = len(self.branch_names)
        order = torch.stack([orders[n] for n in self.branch_names], 1)  # (L, G)
        self.register_buffer("order", order.flatten()[None], persistent=False)  # (1, L * G)
        self.register_buffer("orders", order.t().contiguous(), persistent=False)  # (G, L)
        self.register_buffer("raster_rows", raster_rows(self.orders), persistent=False)
        # The input gather's adjoint (its backward, as a gather too).
        argsorts = torch.stack([torch.argsort(orders[n]) for n in self.branch_names])  # (G, L)
        self.register_buffer("order_adjoint", argsorts * G + torch.arange(G)[:, None],
                             persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Any memory layout in; channels-last out (no copy when x is channels-last)."""
        b, d, hh, ww = x.shape
        P = self.patch
        h, w = hh // P, ww // P
        x = x.contiguous(memory_format=torch.channels_last)  # no copy when it already is
        xt = x.permute(0, 2, 3, 1)  # (B, H, W, D), contiguous
        # 2x2 patches without parameters (average pool), as raster tokens (B, L, D). Pooling
        # channels-last input measured 3x faster than summing strided views.
        tokens = F.avg_pool2d(x, P).permute(0, 2, 3, 1).reshape(b, h * w, d)
        xs, z = self.in_proj(self.norm(tokens)).chunk(2, dim=-1)  # (B, L, d_inner) each
        y = self._scan_branches(xs)  # (B, L, d_inner), summed over branches, raster order
        out = self.out_proj(y * F.silu(z))  # gating is linear, so sum first, then gate once
        # Undo the patching without parameters: every cell of a patch gets its token.
        return add_to_patches(xt, out, P).permute(0, 3, 1, 2)

    def _scan_branches(self, xs: torch.Tensor) -> torch.Tensor:
        """Every branch at once, token-major: branch g scans xs (B, L, d) in order g; the
        results come back to raster order and are summed."""
        b, length, di = xs.shape
        g = len(self.branches)
        br = self.branches
        # Token i of every branch: (B, L, G, d).
        xg = gather_sum(xs, self.order, self.order_adjoint).view(b, length, g, di)
        xc = causal_conv_silu(
            xg.view(b, length, g * di),
            torch.stack([m.conv1d.weight[:, 0] for m in br]).flatten(0, 1),  # (G * d, k)
            torch.stack([m.conv1d.bias for m in br]).flatten()).view(b, length, g, di)
        wx = torch.stack([m.x_proj.weight for m in br])  # (G, R + 2n, d)
        if in_graph_mode():  # the same contraction as a batched matmul (runtimes' Einsum is slow)
            dbc = torch.matmul(xc.transpose(1, 2), wx.transpose(1, 2))  # (B, G, L, R + 2n)
        else:
            dbc = torch.einsum("blgd,god->bglo", xc, wx)  # (B, G, L, R + 2n)
        r, n = br[0].dt_rank, br[0].d_state
        wdt = torch.stack([m.dt_proj.weight for m in br])  # (G, d, R)
        delta = torch.matmul(dbc[..., :r], wdt.transpose(1, 2))  # (B, G, L, d)
        A = -torch.exp(torch.stack([m.A_log for m in br]).float())  # (G, d, n)
        D = torch.stack([m.D for m in br]).float()
        bias = torch.stack([m.dt_proj.bias for m in br]).float()
        flat = lambda t: t.reshape(b * g, *t.shape[2:])  # noqa: E731
        # Scanned, back in raster order and summed over the branches (B, L, d).
        y = selective_scan_merged(
            flat(xc.transpose(1, 2)), flat(delta), flat(A.expand(b, -1, -1, -1)),
            flat(dbc[..., r:r + n]), flat(dbc[..., r + n:]), flat(D.expand(b, -1, -1)),
            flat(bias.expand(b, -1, -1)), self.orders, chunk=self.scan_chunk,
            inverse=self.raster_rows)
        return y.to(xs.dtype)
