"""The `oebevseg` command line. Each subcommand imports what it needs when it runs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from oebevseg_core.argtypes import (
    file_path,
    float_in,
    image_size,
    int_at_least,
    non_negative_int,
    positive_int,
)

# models.config.PRESETS, spelled out so that building the parser imports no torch
# (tests/core/test_cli.py checks that the two agree).
SUMMARY_PRESETS = ("cpu", "lite", "paper", "tiny")

DEMO_CHECKPOINT = Path(__file__).resolve().parents[1] / "models" / "demo_cl.pt"


def _cmd_synth(args: argparse.Namespace) -> int:
    from oebevseg_core.synth.config import SynthConfig
    from oebevseg_core.synth.generate import generate

    w, h = args.image_size
    cfg = SynthConfig(scenes=args.scenes, samples_per_scene=args.samples_per_scene,
                      seed=args.seed, image_width=w, image_height=h, version=args.version,
                      val_fraction=args.val_fraction, vehicles_per_lane=args.vehicles_per_lane,
                      parked_per_side=args.parked_per_side, pedestrians=args.pedestrians,
                      write_masks=args.masks, workers=args.workers)
    out = generate(cfg, Path(args.out), force=args.force, progress=not args.quiet)
    print(f"wrote {cfg.scenes} scenes x {cfg.samples_per_scene} keyframes to {out}")
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    from oebevseg_core.data.check import check_dataset

    report = check_dataset(Path(args.dataroot), args.version, samples=args.samples)
    print(report.summary())
    return 0 if report.ok else 1


def _cmd_render(args: argparse.Namespace) -> int:
    from oebevseg_core.data.picture import render_sample_picture

    path = render_sample_picture(Path(args.dataroot), args.version, Path(args.out),
                                 split=args.split, index=args.index)
    print(f"wrote {path}")
    return 0


def _cmd_summary(args: argparse.Namespace) -> int:
    from oebevseg_core.models.summary import format_table, table_ii, to_json

    rows = table_ii(args.preset, args.modality)
    print(to_json(rows) if args.json else format_table(rows, args.preset))
    return 0


def _cmd_convert(args: argparse.Namespace) -> int:
    from bags.convert import convert

    reports = convert(Path(args.dataroot), args.version, Path(args.out), scenes=args.scenes,
                      force=args.force, workers=args.workers, progress=not args.quiet)
    for r in reports:
        print(f"{r.bag}: {r.keyframes} keyframes, {r.messages} messages, "
              f"{r.bytes / 2**20:.1f} MiB in {r.seconds:.1f} s")
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from bags.replay import replay

    stats = replay([Path(b) for b in args.bag], rate=args.rate, loop=args.loop, start_s=args.start,
                   delay_s=args.delay, wait_for_node=args.wait_for_node,
                   wait_timeout_s=args.wait_timeout)
    print(stats.summary())
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    from bags.record import record

    rec = record(args.out, args.topic, duration_s=args.duration, force=args.force)
    print(rec.summary())
    print(f"wrote {args.out}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from bags.demo import DemoError, DemoOptions, run_demo

    opts = DemoOptions(out=args.out, checkpoint=Path(args.checkpoint), scenes=args.scenes,
                       samples_per_scene=args.samples_per_scene, seed=args.seed,
                       image_size=args.image_size, rate=args.rate, pictures=args.pictures,
                       domain_id=args.ros_domain_id, progress=not args.quiet)
    try:
        result = run_demo(opts)
    except DemoError as e:
        print(f"oebevseg demo: failed: {e}", file=sys.stderr)
        return 1
    if not result.equal_to_eval_bag:
        print("oebevseg demo: failed: the recorded live grids differ from eval-bag's",
              file=sys.stderr)
        return 1
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from oebevseg_core.engine.cli_args import model_config_from, train_config_from
    from oebevseg_core.engine.trainer import Trainer

    cfg = train_config_from(args)
    model_cfg = model_config_from(args)
    trainer = Trainer(model_cfg, cfg, args.out, device=args.device, resume=args.resume,
                      progress=not args.quiet)
    st = trainer.fit()  # SIGINT/SIGTERM: InterruptedTraining, one line from main()
    if trainer.ctx.main:
        print(f"trained {st.step} steps; best {cfg.val_protocol} IoU {st.best:.4f} at step "
              f"{st.best_step}; checkpoints in {args.out}")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from oebevseg_core.engine.evaluate import (
        evaluate_checkpoints,
        format_iou_table,
        results_json,
    )

    results = evaluate_checkpoints(args.checkpoint, args.dataroot, args.version, args.split,
                                   rasterization=args.rasterization, device=args.device,
                                   batch_size=args.batch_size, workers=args.workers,
                                   bf16=args.bf16, progress=not args.quiet)
    print(f"split {args.split} of {args.dataroot} ({args.version})")
    print(format_iou_table(results, args.rasterization))
    if args.json:
        from oebevseg_core.files import write_text_atomic

        write_text_atomic(Path(args.json), results_json(results, args.rasterization,
                                                        split=args.split))
        print(f"wrote {args.json}")
    return 0


def _cmd_eval_bag(args: argparse.Namespace) -> int:
    from bags.eval_bag import evaluate_bags
    from oebevseg_core.engine.evaluate import format_iou_table, results_json

    result, _ = evaluate_bags(args.checkpoint, args.bag, args.out, device=args.device,
                              force=args.force, workers=args.workers, bf16=args.bf16,
                              slop_ms=args.slop_ms, rigs=args.rig, progress=not args.quiet)
    print(f"bags {', '.join(map(str, args.bag))}")
    print(format_iou_table({str(args.checkpoint): result.counts}, "center"))
    print(result.summary())
    print(f"wrote {args.out}")
    if args.json:
        from oebevseg_core.files import write_text_atomic

        text = results_json({str(args.checkpoint): result.counts}, "center",
                            bags=[str(b) for b in args.bag], **result.to_dict())
        write_text_atomic(Path(args.json), text)
        print(f"wrote {args.json}")
    return 0


def _cmd_visualize(args: argparse.Namespace) -> int:
    from oebevseg_core.engine.pictures import visualize

    paths = visualize(Path(args.checkpoint), args.dataroot, args.version, args.split,
                      Path(args.out), samples=args.samples, device=args.device)
    print(f"wrote {len(paths)} pictures to {args.out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="oebevseg", description="OE-BevSeg for ROS 2: tools.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("synth", help="write a synthetic world in the nuScenes format")
    s.add_argument("--out", required=True, help="dataroot to create")
    s.add_argument("--scenes", type=positive_int, default=4)
    s.add_argument("--samples-per-scene", type=int_at_least(2), default=10,
                   help="keyframes per scene")
    s.add_argument("--seed", type=non_negative_int, default=0)
    s.add_argument("--image-size", type=image_size, default=(1600, 900), metavar="WxH")
    s.add_argument("--version", default="v1.0-mini")
    s.add_argument("--val-fraction", type=float_in(0.0, 0.99), default=0.25)
    s.add_argument("--vehicles-per-lane", type=non_negative_int, default=6)
    s.add_argument("--parked-per-side", type=non_negative_int, default=5)
    s.add_argument("--pedestrians", type=non_negative_int, default=10)
    s.add_argument("--masks", action="store_true",
                   help="also write instance-id PNGs under synth_debug/")
    s.add_argument("--workers", type=non_negative_int, default=0,
                   help="processes (0: one per core)")
    s.add_argument("--force", action="store_true", help="replace an existing output")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_synth)

    c = sub.add_parser("check-dataset", help="load a nuScenes dataroot with the devkit and "
                                             "verify every table link and sensor file")
    c.add_argument("--dataroot", required=True)
    c.add_argument("--version", default="v1.0-mini")
    c.add_argument("--samples", type=non_negative_int, default=2,
                   help="samples to push through the training loader")
    c.set_defaults(func=_cmd_check)

    r = sub.add_parser("render-sample", help="picture of one sample: six cameras + BEV target")
    r.add_argument("--dataroot", required=True)
    r.add_argument("--version", default="v1.0-mini")
    r.add_argument("--split", default="train")
    r.add_argument("--index", type=non_negative_int, default=0)
    r.add_argument("--out", required=True, help="PNG path")
    r.set_defaults(func=_cmd_render)

    m = sub.add_parser("model-summary", help="parameter count of every paper Table II row")
    m.add_argument("--preset", default="paper", choices=SUMMARY_PRESETS)
    m.add_argument("--modality", default="c", choices=("c", "cr", "cl"))
    m.add_argument("--json", action="store_true", help="a JSON list instead of a table")
    m.set_defaults(func=_cmd_summary)

    v = sub.add_parser("convert", help="nuScenes -> one rosbag2 MCAP bag per scene (+ rig YAML)")
    v.add_argument("--dataroot", required=True)
    v.add_argument("--version", default="v1.0-mini")
    v.add_argument("--out", required=True, help="directory for the bags")
    v.add_argument("--scenes", nargs="+", default=None, help="scene names (default: all)")
    v.add_argument("--workers", type=non_negative_int, default=0,
                   help="processes (0: one per core)")
    v.add_argument("--force", action="store_true", help="replace existing bags")
    v.add_argument("--quiet", action="store_true", help="no progress bar")
    v.set_defaults(func=_cmd_convert)

    y = sub.add_parser("replay", help="publish bags' topics at their recorded timing (several "
                                      "play back to back)")
    y.add_argument("bag", nargs="+")
    y.add_argument("--rate", type=float_in(0.0, lo_open=True), default=1.0,
                   help="speed factor")
    y.add_argument("--loop", action="store_true")
    y.add_argument("--start", type=float_in(0.0), default=0.0, help="seconds into the bag")
    y.add_argument("--delay", type=float_in(0.0), default=0.5,
                   help="seconds to wait for subscribers before the first message")
    y.add_argument("--wait-for-node", metavar="NAME",
                   help="first wait until this node (e.g. bev_node) is discovered and its "
                        "subscriptions to the bags' topics are matched")
    y.add_argument("--wait-timeout", type=float_in(0.0, lo_open=True), default=30.0,
                   help="seconds --wait-for-node may take before replay gives up")
    y.set_defaults(func=_cmd_replay)

    d = sub.add_parser("demo", help="the main job: synthetic world -> bags -> bev_node (live) -> "
                                    "recorded outputs -> IoU table and pictures")
    d.add_argument("--out", default="out/demo", help="directory for everything it writes")
    d.add_argument("--checkpoint", default=str(DEMO_CHECKPOINT),
                   help="default: the committed demo checkpoint")
    d.add_argument("--scenes", type=positive_int, default=4)
    d.add_argument("--samples-per-scene", type=int_at_least(2), default=10)
    d.add_argument("--seed", type=non_negative_int, default=0,
                   help="world seed (the demo checkpoint trained on 101)")
    d.add_argument("--image-size", type=image_size, default=(1600, 900), help="WxH")
    d.add_argument("--rate", type=float_in(0.0, 100.0, lo_open=True), default=0.5,
                   help="replay speed factor (0.5: keyframes at 1 Hz)")
    d.add_argument("--pictures", type=non_negative_int, default=4)
    d.add_argument("--ros-domain-id", type=int_at_least(0), default=None,
                   help="ROS_DOMAIN_ID for its processes (default: one of its own)")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=_cmd_demo)

    rec = sub.add_parser("record", help="record live topics into an MCAP bag until Ctrl-C "
                                        "(our ros2 bag record)")
    rec.add_argument("topic", nargs="+", help="/name, or /name:pkg/msg/Type to insist on a "
                                              "type")
    rec.add_argument("--out", required=True, help="output rosbag2 directory (MCAP)")
    rec.add_argument("--duration", type=float_in(0.0, lo_open=True), default=None,
                     help="stop after this many seconds (default: at Ctrl-C / SIGTERM)")
    rec.add_argument("--force", action="store_true", help="replace a bag at --out")
    rec.set_defaults(func=_cmd_record)

    from oebevseg_core.engine.cli_args import add_model_args, add_train_config

    t = sub.add_parser("train", help="train a model (the paper's recipe by default; torchrun "
                                     "for several GPUs or nodes)")
    add_model_args(t)
    add_train_config(t)
    t.add_argument("--out", required=True, help="run directory (last.pt, best.pt, logs)")
    t.add_argument("--resume", default=None, help="continue from this last.pt")
    t.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_cmd_train)

    e = sub.add_parser("eval", help="IoU over a split (both protocols, distance zones)")
    e.add_argument("--checkpoint", nargs="+", action="extend", required=True,
                   help="one or more checkpoints (--checkpoint A B, or the flag repeated)")
    e.add_argument("--dataroot", required=True)
    e.add_argument("--version", default="v1.0-trainval")
    e.add_argument("--split", default="val")
    e.add_argument("--rasterization", default="center", choices=("center", "simplebev"),
                   help="ground truth by cell centre (ours) or fillPoly (SimpleBEV, the paper)")
    e.add_argument("--device", default="auto")
    e.add_argument("--batch-size", type=positive_int, default=1)
    e.add_argument("--workers", type=non_negative_int, default=0)
    e.add_argument("--bf16", action="store_true", help="bf16 autocast")
    e.add_argument("--json", type=file_path, default=None,
                   help="also write the table as JSON here")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_cmd_eval)

    b = sub.add_parser("eval-bag", help="score converted bags offline through the node's path "
                                        "and write the predictions as a bag")
    b.add_argument("--checkpoint", required=True)
    b.add_argument("--bag", nargs="+", required=True, help="rosbag2 directories (with "
                                                            "/gt/vehicle_grid)")
    b.add_argument("--out", required=True, help="output rosbag2 directory (MCAP)")
    b.add_argument("--rig", nargs="+", default=None,
                   help="rig calibration per bag (default: <bag>.rig.yaml beside each)")
    b.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    b.add_argument("--workers", type=non_negative_int, default=None,
                   help="decoding threads, which run while the model does (0: decode in the "
                        "main thread; default: 2 on a GPU or with spare cores, else 0)")
    b.add_argument("--slop-ms", type=float_in(0.0), default=60.0,
                   help="sync window around each LIDAR_TOP keyframe")
    b.add_argument("--bf16", action="store_true", help="bf16 autocast")
    b.add_argument("--force", action="store_true", help="replace an existing output bag")
    b.add_argument("--json", type=file_path, default=None,
                   help="also write the table as JSON here")
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=_cmd_eval_bag)

    z = sub.add_parser("visualize", help="PNG per sample: cameras, BEV prediction vs truth, "
                                         "center heatmap, errors")
    z.add_argument("--checkpoint", required=True)
    z.add_argument("--dataroot", required=True)
    z.add_argument("--version", default="v1.0-trainval")
    z.add_argument("--split", default="val")
    z.add_argument("--samples", type=positive_int, default=4)
    z.add_argument("--out", required=True, help="directory for the PNGs")
    z.add_argument("--device", default="auto")
    z.set_defaults(func=_cmd_visualize)
    return p


def main(argv: list[str] | None = None) -> int:
    from oebevseg_core.interrupt import Interrupted

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as e:  # bad input, a full disk, a path we may not write
        print(f"oebevseg {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Interrupted as e:
        print(f"oebevseg {args.command}: {e}", file=sys.stderr)
        return 128 + e.signum
    except KeyboardInterrupt:
        print(f"oebevseg {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. piped into `head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
