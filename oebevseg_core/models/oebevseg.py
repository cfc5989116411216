"""OE-BevSeg: encoder -> lifting -> (+ radar / LiDAR) -> EBC -> BEV compressor -> decoder
-> CIOE -> heads."""

from __future__ import annotations

import torch
from torch import nn

from oebevseg_core.models.cioe import BEVEnhance, PVEnhance
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.models.decoder import BevDecoder
from oebevseg_core.models.ebc import EBC
from oebevseg_core.models.layers import ConvNormAct, Head, instance_norm
from oebevseg_core.models.lifting import BilinearLifting
from oebevseg_core.models.vovnet import VoVNetEncoder
from oebevseg_core.ops.graph_mode import in_graph_mode


def fuse_channels_last(parts: list[torch.Tensor]) -> torch.Tensor:
    """Concatenate (B, Ci, Y, X) maps along channels into one channels-last tensor in one
    pass, in the first part's dtype (``torch.cat`` then ``.contiguous(channels_last)`` reads
    and writes the whole BEV twice: 2 x 22 MB on the demo grid). In graph mode, a
    concatenation."""
    if in_graph_mode():
        return torch.cat(parts, 1)
    first = parts[0]
    b, _, ny, nx = first.shape
    out = torch.empty(b, sum(p.shape[1] for p in parts), ny, nx, dtype=first.dtype,
                      device=first.device, memory_format=torch.channels_last)
    c0 = 0
    for p in parts:
        out[:, c0:c0 + p.shape[1]].copy_(p)
        c0 += p.shape[1]
    return out


def check_inputs(cfg: ModelConfig, images: torch.Tensor, points_bev: torch.Tensor | None
                 ) -> None:
    """ValueError unless the images are at the model's input size and ``points_bev`` is
    there, with the modality's channels, exactly when the model takes points."""
    h, w = images.shape[-2:]
    if (h, w) != tuple(cfg.image_hw):
        raise ValueError(f"images are {h}x{w} but the model was built for "
                         f"{cfg.image_hw[0]}x{cfg.image_hw[1]}; preprocess them first")
    if cfg.point_channels and (points_bev is None or points_bev.shape[1] != cfg.point_channels):
        got = None if points_bev is None else tuple(points_bev.shape)
        raise ValueError(f"modality {cfg.modality!r} needs points_bev with "
                         f"{cfg.point_channels} channels, got {got}")


class OEBevSeg(nn.Module):
    """The whole network; every switch of paper Table II and the modality are in ``cfg``.

    forward(images (B, S, 3, H, W) float in [0, 1], pix_T_cams (B, S, 3, 3) for those pixels,
    ego_T_cams (B, S, 4, 4) camera optical -> base_link, points_bev (B, P, Y, X) or None)
    returns ``seg`` logits (B, 1, Y, X), ``center`` in [0, 1] (B, 1, Y, X) and ``offset``
    (B, 2, Y, X) in cells, all in the BEV grid order.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.bev_channels
        self.encoder = VoVNetEncoder(cfg)
        self.lifting = BilinearLifting(cfg.grid)
        d_model = cfg.fused_channels
        self.ebc = None if cfg.ebc == "none" else EBC(
            d_model, cfg.grid.shape, mode=cfg.ebc, patch=cfg.ebc_patch, expand=cfg.ebc_expand,
            d_state=cfg.ebc_d_state, d_conv=cfg.ebc_d_conv, scan_chunk=cfg.ebc_scan_chunk)
        self.compressor = nn.Sequential(nn.Conv2d(d_model, c, 3, padding=1, bias=False),
                                        instance_norm(c), nn.GELU())
        self.decoder = BevDecoder(c, cfg.decoder_channels)
        self.seg_head = Head(c, 1)
        # The paper's "ConvBlock after the Decoder and before the center head": its output is
        # the center feature C_F, which the center head reads and BEV enhance attends over.
        self.center_block = nn.Sequential(ConvNormAct(c, c, norm=instance_norm),
                                          nn.Conv2d(c, c, 1))
        self.center_head = Head(c, 1)
        self.offset_head = Head(c, 2)
        self.bev_enhance = BEVEnhance(c) if cfg.cioe_bev else None
        self.pv_enhance = PVEnhance(
            cfg.grid, cfg.feat_channels, c, dim=cfg.pv_dim, heads=cfg.pv_heads,
            anchors=cfg.pv_anchors, points=cfg.pv_points) if cfg.cioe_pv else None

    def forward(self, images: torch.Tensor, pix_T_cams: torch.Tensor, ego_T_cams: torch.Tensor,
                points_bev: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        b, s, _, h, w = images.shape
        check_inputs(cfg, images, points_bev)
        feats = self.encoder(images.flatten(0, 1))
        feats = feats.view(b, s, *feats.shape[1:])  # (B, S, C, H/8, W/8)
        bev = self.lifting(feats, pix_T_cams, ego_T_cams, (h, w))  # (B, C*Z, Y, X)
        parts = [bev]
        if cfg.point_channels:
            parts.append(points_bev)
        bev = fuse_channels_last(parts)  # EBC and the compressor want channels-last
        if self.ebc is not None:
            bev = self.ebc(bev)
        x = self.decoder(self.compressor(bev))

        center_feat = self.center_block(x)
        center_logit = self.center_head(center_feat)
        if self.pv_enhance is not None:
            x = x + self.pv_enhance(torch.sigmoid(center_logit), feats, pix_T_cams, ego_T_cams,
                                    (h, w))
            center_feat = self.center_block(x)
            center_logit = self.center_head(center_feat)
        seg_in = self.bev_enhance(x, center_feat) if self.bev_enhance is not None else x
        return {"seg": self.seg_head(seg_in), "center": torch.sigmoid(center_logit),
                "offset": self.offset_head(x)}
