"""A world with an even number of training keyframes (DDP splits it evenly) and a small
model that trains in well under a second per step on two cores."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.grid import BevGrid
from oebevseg_core.models import preset
from oebevseg_core.synth.config import SynthConfig
from oebevseg_core.synth.generate import generate
from tests.helpers.once import made_once

WORLD = SynthConfig(scenes=2, samples_per_scene=4, seed=11, image_width=480, image_height=270,
                    val_fraction=0.5, workers=1)
SMALL_GRID = BevGrid(xmin=-24, xmax=24, ymin=-24, ymax=24, resolution=1.0)
# Model flags for the CLI that build SMALL_MODEL.
MODEL_ARGS = ["--preset", "tiny", "--modality", "cl", "--image-size", "112x64",
              "--bev-range", "24", "--bev-resolution", "1.0"]
SMALL_MODEL = preset("tiny", modality="cl", image_hw=(64, 112), grid=SMALL_GRID)


@pytest.fixture(scope="session")
def train_world(tmp_path_factory) -> Path:
    made = made_once(tmp_path_factory, "train_world",
                     lambda out: generate(WORLD, out / "nuscenes", progress=False))
    return made / "nuscenes"


@pytest.fixture
def train_cfg(train_world) -> TrainConfig:
    return replace(TrainConfig(), dataroot=str(train_world), version=WORLD.version, steps=4,
                   batch_size=1, accumulate=1, workers=0, val_every=0, log_every=1,
                   checkpoint_every=100, lr=1e-3)


@pytest.fixture(scope="session")
def trained_run(train_world, tmp_path_factory) -> Path:
    """A run directory with last.pt and best.pt of SMALL_MODEL after a few steps."""
    from oebevseg_core.engine.trainer import Trainer

    out = tmp_path_factory.mktemp("trained")
    cfg = replace(TrainConfig(), dataroot=str(train_world), version=WORLD.version, steps=3,
                  batch_size=1, accumulate=1, workers=0, val_every=0, log_every=1, lr=1e-3)
    Trainer(SMALL_MODEL, cfg, out, device="cpu", progress=False).fit()
    return out
