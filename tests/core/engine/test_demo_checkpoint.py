"""The committed demo checkpoint (models/demo_cl.pt, made by `oebevseg train`, see
models/README.md) loads safely and segments vehicles in a world it never saw."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from oebevseg_core.deploy.scoring import evaluate_checkpoints
from oebevseg_core.engine.batch import predict
from oebevseg_core.engine.checkpoint import load_checkpoint
from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.engine.data import open_split
from oebevseg_core.engine.instance_metric import InstanceCounts
from oebevseg_core.engine.metric import IoUCounts, predicted_cells
from oebevseg_core.instances import vehicles

DEMO = Path(__file__).resolve().parents[3] / "models" / "demo_cl.pt"


def test_demo_checkpoint_is_small_loads_with_weights_only_and_records_its_run():
    assert DEMO.stat().st_size < 25 * 2**20
    model, extra = load_checkpoint(DEMO)
    assert model.cfg.modality == "cl" and model.cfg.image_hw == (224, 480)
    assert model.cfg.stage_blocks == (1, 1, 2)  # the `cpu` preset's shallow encoder
    # and the `lite` preset's BEV side (the node's two one-thread forwards fit two cores)
    assert (model.cfg.feat_channels, model.cfg.bev_channels, model.cfg.ebc_patch) == (8, 16, 5)
    assert "optimizer" not in extra  # weights and configs only
    t = extra["train_config"]
    assert t["seed"] == 0 and t["steps"] == 1100 and extra["val"]["frames"] == 32
    assert extra["val"]["iou_unfiltered"] >= 0.40


def test_demo_checkpoint_segments_an_unseen_world(synth_root):
    """The session's test world (seed 3, 480 x 270 images) was never trained on."""
    model, _ = load_checkpoint(DEMO)
    model.eval()
    counts = IoUCounts(model.cfg.grid)
    instances = InstanceCounts(model.cfg.grid)
    for split in ("train", "val"):
        ds = open_split(TrainConfig(dataroot=str(synth_root), version="v1.0-mini"), model.cfg,
                        split)
        for i in range(len(ds)):
            s = ds[i]
            pred = predict(model, [s.frame])[0]
            assert np.isfinite(pred.vehicle_prob).all() and np.isfinite(pred.offset).all()
            counts.update(predicted_cells(pred.vehicle_prob), s.target.vehicle,
                          s.target.visibility)
            found, labels = vehicles(pred.vehicle_prob, pred.center, pred.offset,
                                     model.cfg.grid)
            instances.update(found, labels, s.boxes, s.target.instance, s.target.visibility)
        if split == "val":  # `oebevseg eval`'s batched path scores the same vehicles
            ev = evaluate_checkpoints([DEMO], str(synth_root), "v1.0-mini", "val",
                                      device="cpu", progress=False)[str(DEMO)]
            alone = InstanceCounts(model.cfg.grid)
            for i in range(len(ds)):
                s = ds[i]
                pred = predict(model, [s.frame])[0]
                alone.update(*vehicles(pred.vehicle_prob, pred.center, pred.offset,
                                       model.cfg.grid), s.boxes, s.target.instance,
                             s.target.visibility)
            assert ev.instances.to_dict() == alone.to_dict()
    # Measured 0.61 per split when committed (the `cpu` checkpoint before it: 0.57-0.58);
    # an untrained model gives about 0.02.
    assert counts.iou()["unfiltered"]["all"] > 0.35, counts.iou()
    res = instances.result()["unfiltered"]
    assert res["detections"] > 0 and res["map"] > 0.2 and res["pq"] > 0.1, res


def test_the_recorded_command_gives_the_checkpoints_train_config():
    """models/README.md's training command, parsed as `oebevseg train` parses it, asks for
    the recipe the checkpoint says it was trained with (read as older configs are read)."""
    import re
    import shlex

    from oebevseg_core.engine.config import RESUMABLE_FIELDS, upgrade_saved
    from oebevseg_ros.cli import build_parser
    from oebevseg_ros.cli.train_args import train_config_from

    text = (DEMO.parent / "README.md").read_text()
    cmd = re.search(r"oebevseg train (.*?)\ncp ", text, re.S).group(1).replace("\\\n", " ")
    args = build_parser().parse_args(["train", *shlex.split(cmd)])
    want = train_config_from(args).to_dict()
    _, extra = load_checkpoint(DEMO)
    got = upgrade_saved(extra["train_config"])
    diffs = {k: (got[k], want[k]) for k in want
             if k not in RESUMABLE_FIELDS | {"version"} and got[k] != want[k]}
    assert not diffs
