"""The SimpleBEV equality fixture's configuration, shared by its maker
(tests/fixtures/make_simplebev_fixture.py) and its test."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import torch

from oebevseg_core.grid import BevGrid
from oebevseg_core.models.config import ModelConfig, preset

PRESETS = ("simplebev_rgb", "simplebev_rad")
FIXTURES = Path(__file__).parents[1] / "fixtures"


def fixture_config(name: str) -> ModelConfig:
    """The preset at 64 x 128 pixels on a 32 x 4 x 32 grid (the full ResNet-101 depth)."""
    return replace(preset(name), image_hw=(64, 128), grid=BevGrid(resolution=3.125, z_bins=4))


def fixture_path(name: str) -> Path:
    return FIXTURES / f"{name}.npz"


def full_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``state`` with BatchNorm's num_batches_tracked, as SimpleBEV's own state dicts have it,
    under DataParallel's ``module.`` prefix, as its saverloader writes them."""
    out = {}
    for k, v in state.items():
        out[f"module.{k}"] = v
        if k.endswith("running_var"):
            out[f"module.{k.removesuffix('running_var')}num_batches_tracked"] = torch.tensor(7)
    return out
