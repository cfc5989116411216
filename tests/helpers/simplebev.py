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


def small_config(name: str) -> ModelConfig:
    """The preset on its own 200 x 8 x 200 grid (the converted bags' ground truth is on it),
    at 64 x 128 pixels with one bottleneck per ResNet stage and narrow BEV layers: the same
    code, quicker, for the pipeline tests (eval-bag, the node), which need no equality with
    SimpleBEV."""
    return replace(preset(name), image_hw=(64, 128), resnet_blocks=(1, 1, 1), feat_channels=8,
                   bev_channels=16, decoder_channels=(16, 16, 32))


def write_imported_checkpoint(name: str, directory: Path) -> Path:
    """Our checkpoint of ``small_config(name)``, made as a user makes one: a file as
    SimpleBEV's saverloader writes it (weights seeded per key), through the importer."""
    from oebevseg_core.deploy.simplebev_import import (
        import_simplebev,
        seeded_state_dict,
        simplebev_shapes,
    )
    from oebevseg_core.models import build_model

    cfg = small_config(name)
    directory.mkdir(parents=True, exist_ok=True)
    src = directory / "model-000000001.pth"
    torch.save({"model_state_dict": full_state(seeded_state_dict(simplebev_shapes(
        build_model(cfg))))}, src)
    out = directory / f"{name}.pt"
    import_simplebev(src, cfg, out)
    return out
