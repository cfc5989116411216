"""Checkpoints that carry their config, load with ``weights_only=True`` and are never half
written (temporary file, fsync, atomic rename). PyTorch loads when a checkpoint is read or
written, so that CheckpointError can be caught where nothing else needs it."""

from __future__ import annotations

import pickle
import re
from pathlib import Path
from typing import TYPE_CHECKING

from oebevseg_core.engine.config import MOVED_TO_MODEL_CONFIG
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.util.files import atomic_output

if TYPE_CHECKING:
    import torch

    from oebevseg_core.models.oebevseg import OEBevSeg

FORMAT = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file."""


def save_checkpoint(path: str | Path, model: OEBevSeg, **extra) -> Path:
    """Write ``model`` (config + weights) and plain-data ``extra`` atomically to ``path``."""
    import torch

    payload = {"format": FORMAT, "model_config": model.cfg.to_dict(),
               "state_dict": model.state_dict(), **extra}
    with atomic_output(path) as f:
        torch.save(payload, f)
    return Path(path)


def _migrated_model_config(payload: dict) -> dict:
    """The payload's model config, with what older checkpoints kept in the train config and
    now belongs to the model (the sweep counts) moved over; the train config loses them."""
    model = dict(payload.pop("model_config"))
    train = payload.get("train_config")
    if isinstance(train, dict):
        train = dict(train)
        for key in MOVED_TO_MODEL_CONFIG:
            if key in train:
                value = train.pop(key)
                model.setdefault(key, value)
        payload["train_config"] = train
    return model


def _is_onnx(path: Path) -> bool:
    """Whether ``path`` parses as an ONNX model (only asked of a file torch refused)."""
    try:
        import onnx

        return bool(onnx.load(str(path), load_external_data=False).graph.node)
    except Exception:  # noqa: BLE001 - protobuf raises several types for other files
        return False


def describe_unreadable(path: Path, error: Exception) -> str:
    """What is wrong with a file torch.load refused, in words: torch's checkpoints are zip
    archives, and its message for anything else is a bare byte value."""
    with open(path, "rb") as f:
        head = f.read(512)
    size = path.stat().st_size
    if not head:
        return "the file is empty"
    if not head.startswith(b"PK\x03\x04"):
        if _is_onnx(path):
            return ("an ONNX model (as `oebevseg export` writes), not a checkpoint: name it "
                    ".onnx, or pass the onnxruntime backend")
        try:
            head.decode("utf-8")
            kind = "text"
        except UnicodeDecodeError:
            kind = "binary data"
        return f"{size} bytes of {kind}, not a zip archive as torch.save writes"
    if isinstance(error, pickle.UnpicklingError) and "Weights only load failed" in str(error):
        found = re.findall(r"GLOBAL [\w.]+", str(error))
        what = f" ({found[0]})" if found else ""
        return (f"it holds a Python object{what} that a weights-only load does not run: "
                "refused as unsafe (this project's checkpoints hold tensors and plain data "
                "only)")
    lines = str(error).strip().splitlines() or [type(error).__name__]
    return f"a zip archive of {size} bytes that torch cannot load (truncated or damaged?): " \
        f"{lines[0].split('. ')[0][:120]}"


def _read_payload(path: str | Path, map_location, mmap: bool = False) -> dict:
    """The checkpoint file's payload, checked to be one of ours, model config migrated."""
    if str(path) == "":
        raise CheckpointError("checkpoint path is empty")
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a directory, not a checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    import torch

    try:
        payload = torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a bad file
        raise CheckpointError(f"checkpoint {path} cannot be read (not a complete checkpoint "
                              f"written by this project): {describe_unreadable(path, e)}") from e
    if not isinstance(payload, dict) or "model_config" not in payload or \
            "state_dict" not in payload:
        raise CheckpointError(f"checkpoint {path} has no model_config/state_dict")
    if payload.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} has format {payload.get('format')!r}, "
                              f"this code reads {FORMAT}")
    payload.pop("format")
    payload["model_config"] = _migrated_model_config(payload)
    return payload


def read_configs(path: str | Path) -> tuple[ModelConfig, dict]:
    """(the model's config, the rest of the payload but the weights) without building the
    model; the weights are mapped, not read."""
    payload = _read_payload(path, "cpu", mmap=True)
    payload.pop("state_dict")
    return ModelConfig.from_dict(payload.pop("model_config")), payload


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu"
                    ) -> tuple[OEBevSeg, dict]:
    """Rebuild the model from the checkpoint alone (OE-BevSeg or an imported SimpleBEV).
    Returns (model, the rest of the payload), the model in eval mode: a caller who predicts
    with it gets BatchNorm's running statistics, not the batch's (the trainer, which takes
    only its weights, sets train mode itself)."""
    from oebevseg_core.models import build_model

    payload = _read_payload(path, map_location)
    model = build_model(ModelConfig.from_dict(payload.pop("model_config")))
    try:
        model.load_state_dict(payload.pop("state_dict"))
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {path} does not fit its own config: {e}") from e
    return model.to(map_location).eval(), payload
