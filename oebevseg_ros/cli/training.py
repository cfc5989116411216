"""`oebevseg train | eval | visualize`: the model on nuScenes-format data."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from oebevseg_core.util.argtypes import non_negative_int, positive_int
from oebevseg_ros.cli.common import (
    add_backend,
    add_bool,
    add_dataset,
    add_instance_args,
    add_json,
    add_parser,
    add_quiet,
    instance_config,
    out_dir,
    version_of,
    write_json,
)

RASTERIZATION_HELP = "ground truth by cell centre (ours) or fillPoly (SimpleBEV, the paper)"
# eval --bev-frame: oebevseg_core.data.targets.BEV_FRAMES, said in words (kept here so that a
# bad flag is refused before the core loads).
BEV_FRAME_WORDS = {"ego": "base_link",
                   "front-camera": "CAM_FRONT's frame (SimpleBEV's protocol)"}


def _cmd_train(args: argparse.Namespace) -> int:
    from oebevseg_ros.cli.train_args import run_configs

    model_cfg, cfg, out = run_configs(args)  # a bad flag or dataroot is said before PyTorch loads
    from oebevseg_core.engine.trainer import Trainer
    from oebevseg_core.util.heap import keep_freed_memory

    keep_freed_memory()  # each step's tensors come again from the heap (util.heap)

    trainer = Trainer(model_cfg, cfg, out, device=args.device, resume=args.resume,
                      progress=not args.quiet)
    st = trainer.fit()  # SIGINT/SIGTERM: InterruptedTraining, one line from main()
    if trainer.ctx.main:
        print(f"trained {st.step} steps; best {cfg.val_protocol} IoU {st.best:.4f} at step "
              f"{st.best_step}; checkpoints in {out}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from oebevseg_core.deploy.scoring import evaluate_checkpoints
    from oebevseg_core.engine.evaluate import format_tables, results_json
    from oebevseg_core.util.heap import keep_freed_memory

    version = version_of(args)
    keep_freed_memory()
    results = evaluate_checkpoints(args.checkpoint, args.dataroot, version, args.split,
                                   rasterization=args.rasterization, device=args.device,
                                   batch_size=args.batch_size, workers=args.workers,
                                   bf16=args.bf16, progress=not args.quiet,
                                   instances=instance_config(args), backend=args.backend,
                                   bev_frame=args.bev_frame, say=print)
    print(f"split {args.split} of {args.dataroot} ({version}), BEV grid in "
          f"{BEV_FRAME_WORDS[args.bev_frame]}")
    print(format_tables(results, args.rasterization))
    write_json(args.json, results_json(results, args.rasterization, split=args.split,
                                       bev_frame=args.bev_frame))
    return 0


def _cmd_visualize(args: argparse.Namespace) -> int:
    from oebevseg_core.engine.pictures import visualize

    paths = visualize(Path(args.checkpoint), args.dataroot, version_of(args), args.split,
                      Path(args.out), samples=args.samples, device=args.device)
    print(f"wrote {len(paths)} pictures to {args.out}")
    return 0


def _run_dir(args: argparse.Namespace):
    """The run directory train writes; only the first process of a torchrun writes there."""
    if int(os.environ.get("RANK", "0")) != 0:
        return None
    if args.out is None and args.resume:
        return Path(args.resume).parent
    return args.out


def register(sub) -> None:
    from oebevseg_ros.cli.train_args import add_model_args, add_train_config

    t = add_parser(sub, "train", "train a model (the paper's recipe by default; torchrun for "
                                 "several GPUs or nodes)", _cmd_train, writes=_run_dir)
    add_model_args(t)
    add_train_config(t)
    t.add_argument("--out", default=None,
                   help="run directory (last.pt, best.pt, logs); with --resume, default: the "
                        "checkpoint's directory")
    t.add_argument("--resume", default=None,
                   help="continue the run of this last.pt with the configs it carries")
    t.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    add_quiet(t)

    e = add_parser(sub, "eval", "IoU and vehicle instances (AP, PQ) over a split, both "
                                "protocols", _cmd_eval)
    e.add_argument("--checkpoint", nargs="+", action="extend", required=True,
                   help="one or more checkpoints or exported models (--checkpoint A B, or the "
                        "flag repeated)")
    add_dataset(e)
    e.add_argument("--split", default="val", help="split to score")
    e.add_argument("--rasterization", default="center", choices=("center", "simplebev"),
                   help=RASTERIZATION_HELP)
    e.add_argument("--bev-frame", default="ego", choices=tuple(BEV_FRAME_WORDS),
                   help="the grid scored on: ego (base_link, as every output) or front-camera "
                        "(SimpleBEV's and the paper's protocol: CAM_FRONT's grid, with "
                        "--rasterization simplebev)")
    e.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    e.add_argument("--batch-size", type=positive_int, default=1, help="keyframes per forward")
    e.add_argument("--workers", type=non_negative_int, default=0, help="DataLoader processes")
    add_bool(e, "--bf16", "bf16 autocast")
    add_backend(e)
    add_instance_args(e)
    add_json(e)
    add_quiet(e)

    z = add_parser(sub, "visualize", "PNG per sample: cameras, BEV prediction vs truth, center "
                                     "heatmap, errors", _cmd_visualize, writes=out_dir)
    z.add_argument("--checkpoint", required=True,
                   help="checkpoint written by `oebevseg train` or `import-simplebev`")
    add_dataset(z)
    z.add_argument("--split", default="val", help="split the samples are taken from")
    z.add_argument("--samples", type=positive_int, default=4, help="pictures to draw")
    z.add_argument("--out", required=True, help="directory for the PNGs")
    z.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
