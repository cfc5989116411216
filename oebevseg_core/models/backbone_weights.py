"""Map a timm ``ese_vovnet99b`` state dict onto our encoder (weights cannot be downloaded here).

timm's naming (timm/models/vovnet.py): ``stem.{i}.conv`` / ``stem.{i}.bn`` for the three stem
ConvNormAct; ``stages.{s}.blocks.{b}.conv_mid.{l}.conv|bn`` for the OSA layers,
``stages.{s}.blocks.{b}.conv_concat.conv|bn`` for the 1x1 aggregation and
``stages.{s}.blocks.{b}.attn.fc`` for eSE (on the last block of each stage only); stage 3
(the 1024-channel stage 5 of the paper's numbering) and ``head.*`` have no counterpart here.
Ours: ``stem.{i}.0|1``, ``stages.{s}.blocks.{b}.layers.{l}.0|1``, ``...concat.0|1``,
``...ese.fc``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import torch
from torch import nn

_RULES = (
    (re.compile(r"^stem\.(\d)\.conv\.(.+)$"), r"stem.\1.0.\2"),
    (re.compile(r"^stem\.(\d)\.bn\.(.+)$"), r"stem.\1.1.\2"),
    (re.compile(r"^stages\.([0-2])\.blocks\.(\d+)\.conv_mid\.(\d+)\.conv\.(.+)$"),
     r"stages.\1.blocks.\2.layers.\3.0.\4"),
    (re.compile(r"^stages\.([0-2])\.blocks\.(\d+)\.conv_mid\.(\d+)\.bn\.(.+)$"),
     r"stages.\1.blocks.\2.layers.\3.1.\4"),
    (re.compile(r"^stages\.([0-2])\.blocks\.(\d+)\.conv_concat\.conv\.(.+)$"),
     r"stages.\1.blocks.\2.concat.0.\3"),
    (re.compile(r"^stages\.([0-2])\.blocks\.(\d+)\.conv_concat\.bn\.(.+)$"),
     r"stages.\1.blocks.\2.concat.1.\3"),
    (re.compile(r"^stages\.([0-2])\.blocks\.(\d+)\.attn\.fc\.(.+)$"),
     r"stages.\1.blocks.\2.ese.fc.\3"),
)


@dataclass
class LoadReport:
    loaded: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # timm keys with no counterpart
    missing: list[str] = field(default_factory=list)  # our keys the state dict did not fill


def map_timm_key(key: str) -> str | None:
    for pattern, repl in _RULES:
        if pattern.match(key):
            return pattern.sub(repl, key)
    return None


def load_timm_vovnet(encoder: nn.Module, state_dict: dict[str, torch.Tensor]) -> LoadReport:
    """Copy matching tensors into ``encoder`` (a VoVNetEncoder); shapes must agree."""
    ours = encoder.state_dict()
    report = LoadReport()
    new = {}
    for key, value in state_dict.items():
        target = map_timm_key(key)
        if target is None or target not in ours:
            report.skipped.append(key)
            continue
        if tuple(ours[target].shape) != tuple(value.shape):
            raise ValueError(f"backbone weight {key} has shape {tuple(value.shape)} but "
                             f"{target} needs {tuple(ours[target].shape)}")
        new[target] = value
        report.loaded.append(target)
    encoder.load_state_dict(new, strict=False)
    backbone = ("stem.", "stages.")
    report.missing = [k for k in ours if k.startswith(backbone) and k not in new]
    return report
