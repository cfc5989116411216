"""The metrics (IoU and instances) of a model over a split: training's validation and
`oebevseg eval` (``deploy.scoring.evaluate_checkpoints``, which loads checkpoints and exported
models alike) both call ``evaluate_model``."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import torch
from torch.utils.data import DataLoader

from oebevseg_core.data.targets import boxes_from_rows
from oebevseg_core.engine.batch import run_batch, to_device
from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.engine.data import BevTrainingData, open_split
from oebevseg_core.engine.instance_metric import InstanceCounts, format_instance_table
from oebevseg_core.engine.metric import IoUCounts, format_iou_table
from oebevseg_core.grid import BevGrid
from oebevseg_core.instances import InstanceConfig, vehicles
from oebevseg_core.models.oebevseg import OEBevSeg
from oebevseg_core.preprocess import collate
from oebevseg_core.types import BevPrediction


@dataclass
class Scores:
    """Both metrics of one checkpoint over frames: the IoU counts and the instance counts."""

    iou: IoUCounts
    instances: InstanceCounts

    @classmethod
    def empty(cls, grid: BevGrid) -> "Scores":
        return cls(IoUCounts(grid), InstanceCounts(grid))

    @property
    def frames(self) -> int:
        return self.iou.frames

    def merge(self, other: "Scores") -> "Scores":
        self.iou.merge(other.iou)
        self.instances.merge(other.instances)
        return self

    def add_instances(self, pred: BevPrediction, boxes, true_instance, true_visibility,
                      cfg: InstanceConfig = InstanceConfig()) -> None:
        """Group one prediction into vehicles and score them against the frame's boxes."""
        found, labels = vehicles(pred.vehicle_prob, pred.center, pred.offset, self.iou.grid,
                                 cfg)
        self.instances.update(found, labels, boxes, true_instance, true_visibility)

    def to_dict(self) -> dict:
        return self.iou.to_dict() | {"instances": self.instances.to_dict()}


@torch.no_grad()
def evaluate_model(model: OEBevSeg, loader, device: torch.device, bf16: bool = False,
                   limit: int = 0, progress: bool = False,
                   instances: InstanceConfig = InstanceConfig()) -> Scores:
    """Both metrics of ``model`` (put in eval mode, restored after) over ``loader``'s batches
    (``eval_loader``'s, which carry the instance ground truth); ``limit`` > 0 stops after
    that many keyframes."""
    from tqdm import tqdm

    was_training = model.training
    model.eval()
    scores = Scores.empty(model.cfg.grid)
    try:
        for batch in tqdm(loader, desc="evaluating", disable=not progress, leave=False):
            res = run_batch(model, to_device(batch, device), bf16=bf16)
            scores.iou.merge(res.metrics)
            prob = torch.sigmoid(res.outputs["seg"][:, 0]).cpu().numpy()
            center = res.outputs["center"][:, 0].cpu().numpy()
            offset = res.outputs["offset"].cpu().numpy()
            for b in range(len(prob)):
                scores.add_instances(BevPrediction(prob[b], center[b], offset[b]),
                                     boxes_from_rows(batch["boxes"][b].numpy()),
                                     batch["instance"][b].numpy(),
                                     batch["visibility"][b].numpy(), instances)
            if limit and scores.frames >= limit:
                break
    finally:
        model.train(was_training)
    return scores


def eval_config(dataroot: str, version: str, rasterization: str = "center") -> TrainConfig:
    """What evaluating a checkpoint reads: ``dataroot``/``version`` and the ground truth's
    rasterisation (what the input needs, the sweeps included, is in the model's config)."""
    return replace(TrainConfig(), dataroot=dataroot, version=version,
                   rasterization=rasterization)


def eval_loader(model: OEBevSeg, cfg: TrainConfig, split: str, batch_size: int = 1,
                workers: int = 0, nusc=None, bev_frame: str = "ego",
                inputs_in_plane: bool = False) -> DataLoader:
    """Keyframes of ``split`` in order, without augmentation, prepared as the model needs,
    their ground truth in ``bev_frame`` (data.targets.BEV_FRAMES); with ``inputs_in_plane``
    the inputs are in that plane too (``BevTrainingData``)."""
    data = BevTrainingData(open_split(cfg, model.cfg, split, nusc=nusc, bev_frame=bev_frame),
                           model.cfg, cfg, augment=False, instances=True,
                           inputs_in_plane=inputs_in_plane)
    return DataLoader(data, batch_size=batch_size, shuffle=False, num_workers=workers,
                      collate_fn=collate)


def format_tables(results: dict[str, Scores], rasterization: str) -> str:
    """The IoU table, then the instance table."""
    return (format_iou_table({k: v.iou for k, v in results.items()}, rasterization) + "\n\n"
            + format_instance_table({k: v.instances for k, v in results.items()}))


def results_json(results: dict, rasterization: str, **context) -> str:
    """`eval --json` and `eval-bag --json`: what was scored (``context``: the split and BEV
    frame, or the bags), the rasterisation, and per checkpoint its ``to_dict()`` (``Scores``:
    the IoU layout with an ``instances`` section)."""
    return json.dumps(context | {"rasterization": rasterization,
                                 "checkpoints": {k: v.to_dict() for k, v in results.items()}},
                      indent=1)


__all__ = ["Scores", "evaluate_model", "eval_config", "eval_loader", "format_iou_table",
           "format_tables", "results_json"]
