"""`oebevseg eval`: the one metric over a split, for one or several checkpoints; training's
validation calls ``evaluate_model`` too."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from oebevseg_core.engine.batch import run_batch, to_device
from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.engine.data import BevTrainingData, collate_numpy, open_split
from oebevseg_core.engine.metric import IoUCounts, format_iou_table
from oebevseg_core.models.oebevseg import OEBevSeg


@torch.no_grad()
def evaluate_model(model: OEBevSeg, loader, device: torch.device, bf16: bool = False,
                   limit: int = 0, progress: bool = False) -> IoUCounts:
    """IoU counts of ``model`` (put in eval mode, restored after) over ``loader``'s batches;
    ``limit`` > 0 stops after that many keyframes."""
    from tqdm import tqdm

    was_training = model.training
    model.eval()
    counts = IoUCounts(model.cfg.grid)
    try:
        for batch in tqdm(loader, desc="evaluating", disable=not progress, leave=False):
            counts.merge(run_batch(model, to_device(batch, device), bf16=bf16).metrics)
            if limit and counts.frames >= limit:
                break
    finally:
        model.train(was_training)
    return counts


def eval_config(dataroot: str, version: str, rasterization: str = "center") -> TrainConfig:
    """What evaluating a checkpoint reads: ``dataroot``/``version`` and the ground truth's
    rasterisation (what the input needs, the sweeps included, is in the model's config)."""
    return replace(TrainConfig(), dataroot=dataroot, version=version,
                   rasterization=rasterization)


def eval_loader(model: OEBevSeg, cfg: TrainConfig, split: str, batch_size: int = 1,
                workers: int = 0, nusc=None) -> DataLoader:
    """Keyframes of ``split`` in order, without augmentation, prepared as the model needs."""
    data = BevTrainingData(open_split(cfg, model.cfg, split, nusc=nusc), model.cfg, cfg,
                           augment=False)
    return DataLoader(data, batch_size=batch_size, shuffle=False, num_workers=workers,
                      collate_fn=collate_numpy)


def evaluate_checkpoints(checkpoints: list[Path], dataroot: str, version: str, split: str,
                         rasterization: str = "center", device: str = "auto",
                         batch_size: int = 1, workers: int = 0, bf16: bool = False,
                         progress: bool = True) -> dict[str, IoUCounts]:
    """IoU counts of each checkpoint over ``split``; the devkit is loaded once."""
    from oebevseg_core.data.nuscenes_dataset import load_nuscenes
    from oebevseg_core.engine.checkpoint import load_checkpoint
    from oebevseg_core.engine.device import resolve_device

    dev = resolve_device(device)
    nusc = load_nuscenes(dataroot, version)
    results = {}
    for path in checkpoints:
        model, _ = load_checkpoint(path, map_location=dev)
        cfg = eval_config(dataroot, version, rasterization)
        loader = eval_loader(model, cfg, split, batch_size, workers, nusc=nusc)
        if len(loader.dataset) == 0:
            raise ValueError(f"split {split!r} of {dataroot} has no keyframes")
        name = str(path) if str(path) not in results else f"{path}#{len(results)}"
        results[name] = evaluate_model(model, loader, dev, bf16=bf16, progress=progress)
    return results


def results_json(results: dict[str, IoUCounts], rasterization: str, **context) -> str:
    """`eval --json` and `eval-bag --json`: what was scored (``context``: the split, or the
    bags), the rasterisation, and per checkpoint ``IoUCounts.to_dict()``."""
    return json.dumps(context | {"rasterization": rasterization,
                                 "checkpoints": {k: v.to_dict() for k, v in results.items()}},
                      indent=1)


__all__ = ["evaluate_model", "eval_config", "eval_loader", "evaluate_checkpoints",
           "format_iou_table", "results_json"]
