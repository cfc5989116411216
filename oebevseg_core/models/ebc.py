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

from oebevseg_core.ops import selective_scan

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
    """One Mamba scan direction: conv1d + SiLU, x -> (dt, B, C), selective scan, own D."""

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

    def forward(self, x: torch.Tensor, chunk: int) -> torch.Tensor:
        """x: (B, L, d_inner) in this branch's order -> y: (B, d_inner, L), same order."""
        length = x.shape[1]
        xc = F.silu(self.conv1d(x.transpose(1, 2))[..., :length])  # causal: drop the tail
        dbc = self.x_proj(xc.transpose(1, 2))  # (B, L, dt_rank + 2n)
        dt, Bm, Cm = torch.split(dbc, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        delta = F.linear(dt, self.dt_proj.weight).transpose(1, 2)  # bias goes in the scan
        return selective_scan(xc, delta, -torch.exp(self.A_log.float()),
                              Bm.transpose(1, 2), Cm.transpose(1, 2), D=self.D.float(),
                              delta_bias=self.dt_proj.bias.float(), delta_softplus=True,
                              chunk=chunk)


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
        for name, order in scan_orders(h, w).items():
            if name in self.branch_names:
                self.register_buffer(f"order_{name}", order, persistent=False)
                self.register_buffer(f"inverse_{name}", torch.argsort(order), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, d, hh, ww = x.shape
        p = F.avg_pool2d(x, self.patch)  # (B, D, h, w): 2x2 patches, no parameters
        h, w = p.shape[-2:]
        tokens = p.flatten(2).transpose(1, 2)  # (B, L, D), raster order
        xs, z = self.in_proj(self.norm(tokens)).chunk(2, dim=-1)  # (B, L, d_inner) each
        gate = F.silu(z)
        y = 0
        for name, branch in zip(self.branch_names, self.branches):
            order, inverse = getattr(self, f"order_{name}"), getattr(self, f"inverse_{name}")
            ys = branch(xs[:, order], self.scan_chunk)[:, :, inverse]  # back to raster
            y = y + ys.transpose(1, 2).to(gate.dtype) * gate
        out = self.out_proj(y).transpose(1, 2).reshape(b, d, h, w)
        return x + F.interpolate(out, size=(hh, ww), mode="nearest")
