"""Checkpoints that carry their config, load with ``weights_only=True`` and are never half
written (temporary file, fsync, atomic rename)."""

from __future__ import annotations

from pathlib import Path

import torch

from oebevseg_core.files import atomic_output
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.models.oebevseg import OEBevSeg

FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file."""


def save_checkpoint(path: str | Path, model: OEBevSeg, **extra) -> Path:
    """Write ``model`` (config + weights) and plain-data ``extra`` atomically to ``path``."""
    payload = {"format": FORMAT, "model_config": model.cfg.to_dict(),
               "state_dict": model.state_dict(), **extra}
    with atomic_output(path) as f:
        torch.save(payload, f)
    return Path(path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu"
                    ) -> tuple[OEBevSeg, dict]:
    """Rebuild the model from the checkpoint alone. Returns (model, the rest of the payload)."""
    if str(path) == "":
        raise CheckpointError("checkpoint path is empty")
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a directory, not a checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a bad file
        lines = str(e).strip().splitlines() or [type(e).__name__]
        raise CheckpointError(f"checkpoint {path} cannot be read (not a complete checkpoint "
                              f"written by this project): {lines[0].split('. ')[0][:160]}") from e
    if not isinstance(payload, dict) or "model_config" not in payload or \
            "state_dict" not in payload:
        raise CheckpointError(f"checkpoint {path} has no model_config/state_dict")
    if payload.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} has format {payload.get('format')!r}, "
                              f"this code reads {FORMAT}")
    cfg = ModelConfig.from_dict(payload.pop("model_config"))
    model = OEBevSeg(cfg)
    try:
        model.load_state_dict(payload.pop("state_dict"))
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path} does not fit its own config: {e}") from e
    payload.pop("format")
    return model.to(map_location), payload
