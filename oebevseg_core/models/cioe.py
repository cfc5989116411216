"""Center-Informed Object Enhancement: BEV spatial attention and PV deformable cross-attention.

Choices where the paper is silent, and why:

* BEV enhance. The center mask is sigmoid(conv7x7([max_c(C_F), mean_c(C_F)])) over the center
  feature C_F (the conv block of the center head). It re-weights the decoder features entering
  the segmentation head, followed by a two-layer conv3x3 refinement and a residual, so that a
  mask near zero early in training cannot starve the segmentation head. The refinement is
  what the paper's +0.29 M parameters for this row (Table II) fits: two 128->128 conv3x3.
* PV enhance. Queries are one per BEV cell: a learned positional embedding (one vector per
  cell, as BEVFormer's BEV queries; 200 x 200 x 256 = 10.24 M parameters, which is where
  Table II's +10.39 M comes from) concatenated with the center head's confidence at that cell,
  projected by w_q. Reference points are each cell's pillar at ``pv_anchors`` heights from
  0.25 m to 2.5 m above the road (where vehicles are) projected into every camera's feature
  map; keys/values are the per-camera stride-8 image features (the ones that were lifted).
  Each head samples ``pv_points`` learned offsets around every anchor with ``grid_sample``
  (pure PyTorch); attention weights are a softmax over anchors x points, anchors that fall
  outside a camera get weight zero, and cameras are averaged over those that see the query.
  As in BEVFormer the query is added back to the attended result (a residual; it also gives
  the query projection a gradient while the offset and weight layers start at zero). The sum
  is projected to the BEV width and added to the decoder feature that feeds both
  the center and the segmentation heads (the center head is then evaluated again on the
  enriched feature, so its supervision trains the attention).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from oebevseg_core.grid import BevGrid
from oebevseg_core.models.layers import ConvNormAct, NormFn, instance_norm
from oebevseg_core.models.lifting import (
    camera_mean,
    feature_projections,
    mean_over_cameras,
    normalised,
    project_all,
    project_planes,
    visible,
)
from oebevseg_core.ops.graph_mode import in_graph_mode

# A camera's PV samples above this size are recomputed in the backward instead of kept
# (activation checkpointing): at the paper preset one camera keeps about 60 MB; at tiny (4 MB)
# recomputing cost backward time for no memory that mattered.
RECOMPUTE_BYTES = 16 * 2**20


class BEVEnhance(nn.Module):
    def __init__(self, channels: int, *, norm: NormFn = instance_norm) -> None:
        super().__init__()
        self.spatial = nn.Conv2d(2, 1, 7, padding=3)
        self.refine = nn.Sequential(ConvNormAct(channels, channels, norm=norm),
                                    ConvNormAct(channels, channels, norm=norm))

    def mask(self, center_feat: torch.Tensor) -> torch.Tensor:
        pooled = torch.cat([center_feat.amax(1, keepdim=True), center_feat.mean(1, keepdim=True)],
                           dim=1)
        return torch.sigmoid(self.spatial(pooled))

    def forward(self, seg_feat: torch.Tensor, center_feat: torch.Tensor) -> torch.Tensor:
        return seg_feat + self.refine(seg_feat * self.mask(center_feat))


class PVEnhance(nn.Module):
    """Center queries attend to the six cameras' features (BEVFormer-style, no custom op)."""

    def __init__(self, grid: BevGrid, img_channels: int, bev_channels: int, *, dim: int = 256,
                 heads: int = 8, anchors: int = 4, points: int = 2) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"pv_dim {dim} must be divisible by pv_heads {heads}")
        self.heads, self.anchors, self.points = heads, anchors, points
        ny, nx = grid.shape
        self.pos = nn.Parameter(torch.randn(ny * nx, dim) * 0.02)
        self.q_proj = nn.Linear(dim + 1, dim)
        self.offsets = nn.Linear(dim, heads * anchors * points * 2)
        self.weights = nn.Linear(dim, heads * anchors * points)
        self.value = nn.Linear(img_channels, dim)
        self.out = nn.Linear(dim, bev_channels)
        # BEVFormer-style start: zero weights, offsets spread on a small ring per head.
        nn.init.zeros_(self.offsets.weight)
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        theta = torch.arange(heads, dtype=torch.float32) * (2 * math.pi / heads)
        ring = torch.stack([theta.cos(), theta.sin()], -1)[:, None, None, :]  # (h, 1, 1, 2)
        scale = torch.arange(1, points + 1, dtype=torch.float32)[None, None, :, None]
        with torch.no_grad():
            self.offsets.bias.copy_((ring * scale).expand(heads, anchors, points, 2).flatten())
        x, y = grid.cell_centers()
        # Vehicles stand on the road (z = 0 in base_link) and are a few metres tall.
        z = torch.linspace(0.25, 2.5, anchors) if anchors > 1 else torch.tensor([1.0])
        z = z.clamp(min=grid.zmin, max=grid.zmax)
        xy = torch.stack([torch.from_numpy(x), torch.from_numpy(y)], -1).reshape(-1, 2).float()
        pillars = torch.cat([xy[:, None].expand(-1, anchors, 2),
                             z[None, :, None].expand(xy.shape[0], anchors, 1)], -1)
        self.register_buffer("pillars", pillars.reshape(-1, 3), persistent=False)  # (Q*A, 3)

    def forward(self, heat: torch.Tensor, img_feats: torch.Tensor, pix_T_cams: torch.Tensor,
                ego_T_cams: torch.Tensor, image_hw: tuple[int, int]) -> torch.Tensor:
        """heat (B, 1, Y, X) center confidence, img_feats (B, S, C, Hf, Wf) -> (B, C_bev, Y, X).

        Each camera samples only the queries it sees (``mean_over_cameras``, BEVFormer's
        rebatching).
        Offsets and weights are computed head-major, and samples are laid out (head, ch,
        point, query) so that the weighted sum over a query's points runs along contiguous
        queries (reducing over a short innermost axis measured several times slower).
        """
        b, _, ny, nx = heat.shape
        s, hf, wf = img_feats.shape[1], img_feats.shape[3], img_feats.shape[4]
        q_count, a, p, h = ny * nx, self.anchors, self.points, self.heads
        # q_proj([pos, heat]) without materialising the concatenation.
        w_q = self.q_proj.weight
        query = torch.addmm(self.q_proj.bias, self.pos, w_q[:, :-1].t())  # (Q, dim)
        query = torch.addcmul(query, heat.flatten(2).transpose(1, 2), w_q[:, -1])  # (B, Q, dim)
        P = feature_projections(pix_T_cams.float(), ego_T_cams.float(), (hf, wf), image_hw)
        # Offsets in feature pixels, scaled to normalised coordinates inside the linear layer.
        scale = torch.tensor([2 / wf, 2 / hf], dtype=query.dtype, device=query.device)
        off = _head_major(self.offsets, query, h, scale.repeat(a * p))  # (B, h, Q, A*P*2)
        # (B, h, A*P, Q): softmax over the points, along contiguous queries.
        weights = _head_major(self.weights, query, h).transpose(2, 3).softmax(2)
        value = self.value(img_feats.flatten(3).transpose(2, 3))  # (B, S, Hf*Wf, dim)
        value = value.transpose(2, 3).reshape(b, s, h, -1, hf, wf)  # (B, S, h, dim/h, Hf, Wf)
        if in_graph_mode():
            return self._dense(query, off, weights, value, P, (ny, nx))
        out = []
        for bi in range(b):
            gz = project_all(P[bi], self.pillars).view(q_count, a, s, 3)
            valid = visible(gz)  # (Q, A, S)
            off_b = off[bi].view(h, q_count, a, p, 2)

            def attend(si, idx, bi=bi, gz=gz, valid=valid, off_b=off_b):
                args = (value[bi, si], normalised(gz[idx, :, si]), valid[idx, :, si],
                        off_b[:, idx], weights[bi][..., idx])
                if torch.is_grad_enabled() and self._sampled_bytes(len(idx)) > RECOMPUTE_BYTES:
                    return checkpoint(self._attend, *args, use_reentrant=False)
                return self._attend(*args)
            attended = mean_over_cameras(valid.any(1).t(), query.shape[-1], query.dtype, attend)
            # BEVFormer's residual: the query (position + center confidence) joins the
            # result; out(attended + query) as out(query) + attended^T W, without the add.
            out.append(torch.addmm(self.out(query[bi]), attended.t(), self.out.weight.t()))
        return torch.stack(out).transpose(1, 2).reshape(b, -1, ny, nx)  # (B, C_bev, Y, X)

    def _sampled_bytes(self, n: int) -> int:
        """Bytes of one camera's float32 samples for n queries (what ``_attend`` keeps for its
        backward)."""
        return 4 * self.pos.shape[1] * self.anchors * self.points * n

    def _dense(self, query, off, weights, value, P, grid_shape) -> torch.Tensor:
        """Graph mode: every camera attends for every query, masked by what it sees."""
        b, s = value.shape[:2]
        q_count, a, p, h = query.shape[1], self.anchors, self.points, self.heads
        seen, coords = project_planes(P, self.pillars)  # (B, S, Q*A), (B, S, Q*A, 2)
        out = []
        for bi in range(b):
            off_b = off[bi].view(h, q_count, a, p, 2)
            valid = seen[bi].view(s, q_count, a)
            per_camera = [self._attend(value[bi, si], coords[bi, si].view(q_count, a, 2),
                                       valid[si], off_b, weights[bi]) for si in range(s)]
            attended = camera_mean(per_camera, valid.any(2))  # 0 where a camera sees none
            out.append(torch.addmm(self.out(query[bi]), attended.t(), self.out.weight.t()))
        return torch.stack(out).transpose(1, 2).reshape(b, -1, *grid_shape)

    def _attend(self, value, coords, valid, off, weights):
        """One camera, the n queries it sees: value (h, ch, Hf, Wf), coords (n, A, 2), valid
        (n, A), off (h, n, A, P, 2), weights (h, A*P, n) -> (h * ch, n)."""
        h, n, a, p = off.shape[:4]
        loc = (coords[None, :, :, None, :] + off).permute(0, 2, 3, 1, 4).reshape(h, a * p, n, 2)
        # Anchors outside this camera get weight zero.
        w = weights.view(h, a, p, n) * valid.t()[None, :, None, :].to(weights.dtype)
        # At least float32, coordinates included (bfloat16 would move samples by up to 1/256).
        acc = torch.promote_types(value.dtype, torch.float32)
        sampled = F.grid_sample(value.to(acc), loc.to(acc), mode="bilinear",
                                padding_mode="zeros", align_corners=False)  # (h, ch, A*P, n)
        res = (sampled * w.view(h, 1, a * p, n).to(sampled.dtype)).sum(2)  # (h, ch, n)
        return res.view(-1, n)


def _head_major(linear: nn.Linear, query: torch.Tensor, heads: int,
                scale: torch.Tensor | None = None) -> torch.Tensor:
    """linear(query) * scale for query (B, Q, dim), as (B, heads, Q, out / heads): the output
    features are head-major, so the result is one matrix product laid out per head (a
    matmul broadcast over the heads measured about twice as slow, and its backward
    materialises the query's gradient once per head). ``scale`` (out / heads,), the same for
    every head, is folded into the weights."""
    w, bias = linear.weight, linear.bias
    if scale is not None:
        scale = scale.repeat(heads)
        w, bias = w * scale[:, None], bias * scale
    b, q = query.shape[:2]
    return F.linear(query, w, bias).view(b, q, heads, -1).transpose(1, 2).contiguous()
