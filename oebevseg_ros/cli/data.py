"""`oebevseg synth | check-dataset | render-sample | model-summary`: worlds and datasets."""

from __future__ import annotations

import argparse
from pathlib import Path

from oebevseg_core.util.argtypes import float_in, non_negative_int
from oebevseg_ros.cli.common import (
    add_dataset,
    add_force,
    add_parser,
    add_quiet,
    add_world,
    out_dir,
    version_of,
)

# models.config.PRESETS and MODALITIES, spelled out so that building the parser imports no
# torch (tests/ros/test_cli_consistency.py checks that they agree).
SUMMARY_PRESETS = ("cpu", "lite", "paper", "tiny")
MODALITY_CHOICES = ("c", "cr", "cl")


def _cmd_synth(args: argparse.Namespace) -> int:
    from oebevseg_core.synth.config import SynthConfig
    from oebevseg_core.synth.generate import generate

    w, h = args.image_size
    cfg = SynthConfig(scenes=args.scenes, samples_per_scene=args.samples_per_scene,
                      seed=args.seed, image_width=w, image_height=h, version=args.version,
                      val_fraction=args.val_fraction, vehicles_per_lane=args.vehicles_per_lane,
                      parked_per_side=args.parked_per_side, pedestrians=args.pedestrians,
                      write_masks=args.masks, workers=args.workers, camera_hz=args.camera_hz)
    out = generate(cfg, Path(args.out), force=args.force, progress=not args.quiet)
    print(f"wrote {cfg.scenes} scenes x {cfg.samples_per_scene} keyframes to {out}")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    from oebevseg_core.data.check import check_dataset

    report = check_dataset(Path(args.dataroot), version_of(args), samples=args.samples)
    print(report.summary())
    return 0 if report.ok else 1


def _cmd_render(args: argparse.Namespace) -> int:
    from oebevseg_core.data.picture import render_sample_picture

    path = render_sample_picture(Path(args.dataroot), version_of(args), Path(args.out),
                                 split=args.split, index=args.index)
    print(f"wrote {path}")
    return 0


def _cmd_summary(args: argparse.Namespace) -> int:
    from oebevseg_core.models.summary import format_table, table_ii, to_json

    rows = table_ii(args.preset, args.modality)
    print(to_json(rows) if args.json else format_table(rows, args.preset))
    return 0


def register(sub) -> None:
    s = add_parser(sub, "synth", "write a synthetic world in the nuScenes format", _cmd_synth,
                   writes=out_dir)
    s.add_argument("--out", required=True, help="dataroot to create")
    add_world(s, "world seed (same seed, same bytes)")
    s.add_argument("--version", default="v1.0-mini", help="nuScenes version to write")
    s.add_argument("--val-fraction", type=float_in(0.0, 0.99), default=0.25,
                   help="share of the scenes in the val split")
    s.add_argument("--vehicles-per-lane", type=non_negative_int, default=6,
                   help="moving vehicles per lane")
    s.add_argument("--parked-per-side", type=non_negative_int, default=5,
                   help="parked vehicles per road side")
    s.add_argument("--pedestrians", type=non_negative_int, default=10, help="pedestrians")
    s.add_argument("--camera-hz", type=float_in(0.0, 60.0), default=0.0,
                   help="camera frames between keyframes at this rate, as nuScenes has them "
                        "(12); 0: at keyframes only")
    s.add_argument("--masks", action="store_true",
                   help="also write instance-id PNGs under synth_debug/")
    s.add_argument("--workers", type=non_negative_int, default=0,
                   help="processes (0: one per core)")
    add_force(s, "a world")
    add_quiet(s)

    c = add_parser(sub, "check-dataset", "load a nuScenes dataroot with the devkit and verify "
                                         "every table link and sensor file", _cmd_check)
    add_dataset(c)
    c.add_argument("--samples", type=non_negative_int, default=2,
                   help="samples to push through the training loader")

    r = add_parser(sub, "render-sample", "picture of one sample: six cameras + BEV target",
                   _cmd_render)
    add_dataset(r)
    r.add_argument("--split", default="train", help="split the sample is taken from")
    r.add_argument("--index", type=non_negative_int, default=0, help="sample in the split")
    r.add_argument("--out", required=True, help="PNG path")

    m = add_parser(sub, "model-summary", "parameter count of every paper Table II row",
                   _cmd_summary)
    m.add_argument("--preset", default="paper", choices=SUMMARY_PRESETS, help="model preset")
    m.add_argument("--modality", default="c", choices=MODALITY_CHOICES,
                   help="c (camera), cr (+ radar) or cl (+ LiDAR)")
    m.add_argument("--json", action="store_true", help="a JSON list instead of a table")
