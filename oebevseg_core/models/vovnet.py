"""VoVNetV2 image encoder (stages 2-4 of V2-99, eSE attention) with a stride-8 neck.

Stem: three conv3x3 (strides 2, 1, 2) to stride 4. Stage 2 keeps stride 4, stages 3 and 4
each start with a 3x3/2 max-pool. An OSA block runs ``layers`` conv3x3 in sequence,
concatenates its input with every layer's output and fuses with a 1x1 conv; eSE (global
average pool, 1x1 conv, hard sigmoid) re-weights the channels, and every block after the first
adds its input (V2's identity mapping). With ``ese_every_block`` every block has eSE, as in
VoVNet-detectron2 and PETR's V2-99 (the paper's parameter count); without it only each stage's
last block does, as in timm's ``ese_vovnet99b``. Module names follow timm's closely enough that
``backbone_weights.py`` maps its state dict onto this encoder.

The neck upsamples stage 4 (stride 16) to stage 3 (stride 8), concatenates
(512 + 768 = 1280 channels in the paper preset), and reduces to the lifted feature width with
two conv3x3 + instance norm (per-image statistics, as in SimpleBEV and the paper's code).
"""

from __future__ import annotations

import torch
from torch import nn

from oebevseg_core.models.config import ModelConfig
from oebevseg_core.models.layers import ConvNormAct, instance_norm, upsample_like

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ESE(nn.Module):
    """Effective squeeze-excitation: one 1x1 conv on the pooled features, hard sigmoid."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.fc = nn.Conv2d(channels, channels, 1)
        self.gate = nn.Hardsigmoid()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gate(self.fc(x.mean((2, 3), keepdim=True)))


class OSABlock(nn.Module):
    def __init__(self, c_in: int, c_stage: int, c_out: int, layers: int, residual: bool,
                 ese: bool) -> None:
        super().__init__()
        self.layers = nn.ModuleList(
            ConvNormAct(c_in if i == 0 else c_stage, c_stage) for i in range(layers))
        self.concat = ConvNormAct(c_in + layers * c_stage, c_out, kernel=1)
        self.ese = ESE(c_out) if ese else None
        self.residual = residual
        if residual and c_in != c_out:
            raise ValueError(f"OSA residual needs c_in == c_out, got {c_in} and {c_out}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs, y = [x], x
        for layer in self.layers:
            y = layer(y)
            outs.append(y)
        y = self.concat(torch.cat(outs, dim=1))
        if self.ese is not None:
            y = self.ese(y)
        return y + x if self.residual else y


class OSAStage(nn.Module):
    def __init__(self, c_in: int, c_stage: int, c_out: int, blocks: int, layers: int,
                 downsample: bool, ese_every_block: bool = True) -> None:
        super().__init__()
        self.pool = nn.MaxPool2d(3, 2, ceil_mode=True) if downsample else None
        self.blocks = nn.Sequential(*(
            OSABlock(c_in if i == 0 else c_out, c_stage, c_out, layers, residual=i > 0,
                     ese=ese_every_block or i == blocks - 1) for i in range(blocks)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.pool(x) if self.pool is not None else x)


class VoVNetEncoder(nn.Module):
    """(N, 3, H, W) images in [0, 1] -> (N, feat_channels, H/8, W/8) features."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        s1, s2, s3 = cfg.stem_channels
        self.stem = nn.Sequential(ConvNormAct(3, s1, stride=2), ConvNormAct(s1, s2),
                                  ConvNormAct(s2, s3, stride=2))
        c_in = s3
        stages = []
        for i, (c_stage, c_out, blocks) in enumerate(zip(cfg.stage_conv, cfg.stage_out,
                                                         cfg.stage_blocks)):
            stages.append(OSAStage(c_in, c_stage, c_out, blocks, cfg.layers_per_block,
                                   downsample=i > 0, ese_every_block=cfg.ese_every_block))
            c_in = c_out
        self.stages = nn.ModuleList(stages)
        c3, c4 = cfg.stage_out[1], cfg.stage_out[2]
        # Instance norm in the neck, as the paper's public code and SimpleBEV have it.
        self.neck = nn.Sequential(
            ConvNormAct(c3 + c4, cfg.neck_channels, norm=instance_norm),
            ConvNormAct(cfg.neck_channels, cfg.neck_channels, norm=instance_norm))
        self.out = nn.Conv2d(cfg.neck_channels, cfg.feat_channels, 1)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        # Channels-last: the encoder measured 9-23% faster in it on CPU (paper and tiny sizes).
        x = self.stem(((images - self.mean) / self.std).contiguous(
            memory_format=torch.channels_last))
        x2 = self.stages[0](x)
        x3 = self.stages[1](x2)
        x4 = self.stages[2](x3)
        y = self.neck(torch.cat([x3, upsample_like(x4, x3)], dim=1))
        # Channels-first out: lifting's and PV's grid_sample read it faster.
        return self.out(y).contiguous()
