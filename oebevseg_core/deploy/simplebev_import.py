"""SimpleBEV's own checkpoints (aharley/simple_bev ``saverloader.py``: ``model-<step>.pth``
holding ``model_state_dict``, from a ``torch.nn.DataParallel`` model) -> ours, with its config.

Every SimpleBEV key maps to one key of ``models.simplebev.SimpleBev``; a file that leaves one
of ours empty, carries a key we do not know or has another shape is refused, naming the first
such key. Everything loads with ``weights_only=True``.
"""

from __future__ import annotations

import re
import zlib
from pathlib import Path

import torch

from oebevseg_core.engine.checkpoint import (
    CheckpointError,
    describe_unreadable,
    save_checkpoint,
)
from oebevseg_core.models.config import ModelConfig

# SimpleBEV's key prefixes -> ours (the rest of a key is the same on both sides). Its decoder's
# stem is two loose modules, its upsample-adds and heads Sequentials with other indices.
_PREFIXES = (
    ("bev_compressor.0.", "compressor.0."),
    ("decoder.first_conv.", "decoder.stem.0."),
    ("decoder.bn1.", "decoder.stem.1."),
    *((f"decoder.up{i}_skip.upsample_layer.1.", f"decoder.up{i}.proj.0.") for i in (1, 2, 3)),
    *(pair for theirs, ours in (("feat_head", "feat_head"), ("segmentation_head", "seg_head"),
                                ("instance_center_head", "center_head"),
                                ("instance_offset_head", "offset_head"))
      for pair in ((f"decoder.{theirs}.0.", f"{ours}.0.0."),
                   (f"decoder.{theirs}.3.", f"{ours}.1."))),
    ("decoder.layer", "decoder.layer"),
    ("encoder.", "encoder."),
)
# Its three learnable loss weights, scalars, -> our (3,) parameter.
LOSS_WEIGHTS = ("ce_weight", "center_weight", "offset_weight")


def ours_key(key: str) -> str | None:
    """Our name for one of SimpleBEV's keys (``module.`` stripped), or None if unknown."""
    key = key.removeprefix("module.")
    for theirs, ours in _PREFIXES:
        if key.startswith(theirs):
            return ours + key[len(theirs):]
    return None


def simplebev_key(key: str) -> str | None:
    """SimpleBEV's name for one of our keys (the inverse of ``ours_key``), or None."""
    for theirs, ours in _PREFIXES:
        if key.startswith(ours):
            return theirs + key[len(ours):]
    return None


def simplebev_shapes(model: torch.nn.Module) -> dict[str, tuple[int, ...]]:
    """The keys and shapes of the state dict SimpleBEV's Segnet would have for ``model``'s
    config (without DataParallel's ``module.`` prefix and BatchNorm's num_batches_tracked)."""
    shapes = {}
    for k, v in model.state_dict().items():
        if k == "loss_weights":
            shapes.update({name: () for name in LOSS_WEIGHTS})
        elif not k.endswith("num_batches_tracked"):
            shapes[simplebev_key(k)] = tuple(v.shape)
    return shapes


def seeded_state_dict(shapes: dict[str, tuple[int, ...]]) -> dict[str, torch.Tensor]:
    """Weights anyone can repeat from the key names alone: each key's values from its own
    generator seeded with the CRC-32 of its name. Convolutions ~ N(0, 1 / fan_in), biases and
    BatchNorm shifts ~ 0.1 N(0, 1), BatchNorm scales 0.5 + 0.1 N(0, 1), running means
    0.1 N(0, 1) and running variances 0.5 + U(0, 1) (not the defaults), the loss weights
    0.1 N(0, 1). This is how the SimpleBEV equality fixture's weights are made."""
    out = {}
    for key, shape in shapes.items():
        g = torch.Generator().manual_seed(zlib.crc32(key.encode()))
        n = torch.randn(shape, generator=g)
        if key.endswith("running_var"):
            out[key] = 0.5 + torch.rand(shape, generator=g)
        elif len(shape) == 4:
            out[key] = n / (shape[1] * shape[2] * shape[3]) ** 0.5
        elif key.endswith("weight") and len(shape) == 1:
            out[key] = 0.5 + 0.1 * n
        else:
            out[key] = 0.1 * n
    return out


def newest_checkpoint(path: str | Path) -> Path:
    """``path`` itself, or in a directory the ``model-<step>.pth`` with the largest step (as
    saverloader.load takes it)."""
    if str(path).strip() == "":
        raise CheckpointError("--checkpoint is empty; name SimpleBEV's model-*.pth or its "
                              "directory")
    p = Path(path).expanduser()
    if p.is_dir():
        steps = {}
        for f in p.glob("model-*.pth"):
            m = re.fullmatch(r"model-(\d+)\.pth", f.name)
            if m:
                steps[int(m.group(1))] = f
        if not steps:
            raise CheckpointError(f"{path} holds no model-<step>.pth (SimpleBEV's "
                                  "saverloader names)")
        return steps[max(steps)]
    if not p.is_file():
        raise CheckpointError(f"{path} does not exist")
    return p


def read_simplebev(path: str | Path) -> dict[str, torch.Tensor]:
    """The ``model_state_dict`` of SimpleBEV's checkpoint file (weights only)."""
    p = newest_checkpoint(path)
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a bad file
        raise CheckpointError(f"{p} cannot be read as a weights-only torch checkpoint: "
                              f"{describe_unreadable(p, e)}") from None
    state = payload.get("model_state_dict") if isinstance(payload, dict) else None
    if not isinstance(state, dict):
        keys = sorted(payload)[:5] if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{p} has no model_state_dict (SimpleBEV's saverloader writes "
                              f"one); found {keys}")
    return state


def convert_state(state: dict[str, torch.Tensor], model: torch.nn.Module, source: str
                  ) -> dict[str, torch.Tensor]:
    """SimpleBEV's state dict -> ``model``'s, every key checked. CheckpointError names the
    first unknown, missing or mismatched key."""
    want = model.state_dict()
    out: dict[str, torch.Tensor] = {}
    weights = {}
    for key, value in state.items():
        bare = key.removeprefix("module.")
        if bare in LOSS_WEIGHTS:
            weights[bare] = value
            continue
        ours = ours_key(bare)
        if ours is None or ours not in want:
            raise CheckpointError(f"{source}: key {key!r} has no place in the "
                                  f"{model.cfg.modality.label} SimpleBEV model (another "
                                  "preset, or not SimpleBEV's Segnet?)")
        if tuple(value.shape) != tuple(want[ours].shape):
            raise CheckpointError(f"{source}: {key!r} is {tuple(value.shape)}, the model wants "
                                  f"{tuple(want[ours].shape)} (another preset or size?)")
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise CheckpointError(f"{source}: {key!r} holds NaN or infinite values")
        out[ours] = value
    missing = [name for name in LOSS_WEIGHTS if name not in weights]
    if not missing:
        out["loss_weights"] = torch.stack([weights[n].reshape(()).float() for n in LOSS_WEIGHTS])
    for key in want:
        if key not in out:
            theirs = simplebev_key(key) if key != "loss_weights" else missing[0]
            raise CheckpointError(f"{source}: no {theirs!r}, so the model's {key!r} would stay "
                                  "unset (a truncated file, or another preset?)")
    return out


def import_simplebev(path: str | Path, cfg: ModelConfig, out: str | Path | None = None):
    """Read SimpleBEV's checkpoint into a ``SimpleBev`` of ``cfg`` (eval mode) and, with
    ``out``, write it as our checkpoint (config + weights). Returns (model, the file read,
    its state dict as SimpleBEV's keys name it)."""
    from oebevseg_core.models.simplebev import SimpleBev

    src = newest_checkpoint(path)
    state = read_simplebev(src)
    model = SimpleBev(cfg)
    model.load_state_dict(convert_state(state, model, str(src)))
    model.eval()
    if out is not None:
        save_checkpoint(out, model, source={"simplebev_checkpoint": src.name})
    return model, src, state
