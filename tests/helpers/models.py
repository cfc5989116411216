"""Model inputs and state dicts that several test modules build."""

from __future__ import annotations

import torch

from oebevseg_core.engine.examples import rig_arrays
from oebevseg_core.grid import BevGrid
from oebevseg_core.models.config import ModelConfig, preset

# The exported-model tests' grid: small enough to export and run in seconds.
EXPORT_GRID = BevGrid(-16.0, 16.0, -16.0, 16.0, resolution=1.0, z_bins=4)


def rig_tensors(cfg: ModelConfig, cams=6):
    return tuple(torch.from_numpy(a)[None] for a in rig_arrays(cfg, cams))


def random_conv_norm(sd: dict, g: torch.Generator, conv: str, norm: str, c_in: int,
                     c_out: int, k: int, counter: bool = True) -> None:
    """Random weights of one conv (``conv``.weight) and its BatchNorm (``norm``.*) into sd."""
    sd[f"{conv}.weight"] = torch.randn(c_out, c_in, k, k, generator=g)
    for name in ("weight", "bias", "running_mean"):
        sd[f"{norm}.{name}"] = torch.randn(c_out, generator=g)
    sd[f"{norm}.running_var"] = torch.randn(c_out, generator=g).abs() + 0.1
    if counter:
        sd[f"{norm}.num_batches_tracked"] = torch.tensor(7)


def timm_state_dict(cfg: ModelConfig, seed=0) -> dict:
    """A state dict named as timm's VovNet names it (timm/models/vovnet.py), random values.

    Stem: stem.{i}.conv / stem.{i}.bn. OSA layers: stages.{s}.blocks.{b}.conv_mid.{l}.conv|bn;
    aggregation: ...conv_concat.conv|bn; eSE only on each stage's last block: ...attn.fc. A
    fourth stage (1024 channels) and head.fc exist in timm but not in our encoder.
    """
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    sd = {}

    def conv_bn(prefix, c_in, c_out, k):
        random_conv_norm(sd, g, f"{prefix}.conv", f"{prefix}.bn", c_in, c_out, k)

    s = cfg.stem_channels
    for i, (a, b) in enumerate(zip((3,) + s[:2], s)):
        conv_bn(f"stem.{i}", a, b, 3)
    c_in = s[-1]
    stages = list(zip(cfg.stage_conv, cfg.stage_out, cfg.stage_blocks)) + [(224, 1024, 1)]
    for si, (mid, out, blocks) in enumerate(stages):
        for b in range(blocks):
            cin = c_in if b == 0 else out
            for li in range(cfg.layers_per_block):
                conv_bn(f"stages.{si}.blocks.{b}.conv_mid.{li}", cin if li == 0 else mid, mid, 3)
            conv_bn(f"stages.{si}.blocks.{b}.conv_concat",
                    cin + cfg.layers_per_block * mid, out, 1)
            if b == blocks - 1:
                sd[f"stages.{si}.blocks.{b}.attn.fc.weight"] = rnd(out, out, 1, 1)
                sd[f"stages.{si}.blocks.{b}.attn.fc.bias"] = rnd(out)
        c_in = out
    sd["head.fc.weight"] = rnd(1000, 1024)
    return sd


def small_config(modality: str):
    """The lite preset on a 32 x 32 grid and 96 x 160 images with one OSA block of two layers
    per stage: every part of the paper model, small enough to export in seconds."""
    return preset("lite", grid=EXPORT_GRID, image_hw=(96, 160), modality=modality,
                  ebc_patch=2, pv_anchors=2, stage_blocks=(1, 1, 1), layers_per_block=2)
