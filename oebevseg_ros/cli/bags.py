"""`oebevseg convert | eval-bag`: nuScenes -> MCAP bags, and bags scored offline."""

from __future__ import annotations

import argparse
from pathlib import Path

from live_runtime.topics import IMAGE_TOPIC, INFO_TOPIC, LIDAR_TOPIC
from oebevseg_core.types import CAMERA_ORDER
from oebevseg_core.util.argtypes import float_in, non_negative_int
from oebevseg_ros.cli.common import (
    add_backend,
    add_bool,
    add_dataset,
    add_force,
    add_instance_args,
    add_json,
    add_parser,
    add_quiet,
    instance_config,
    out_dir,
    version_of,
    write_json,
)


def _cmd_convert(args: argparse.Namespace) -> int:
    from bags.convert import convert

    reports = convert(Path(args.dataroot), version_of(args), Path(args.out),
                      scenes=args.scenes, force=args.force, workers=args.workers,
                      progress=not args.quiet)
    for r in reports:
        print(f"{r.bag}: {r.keyframes} keyframes, {r.messages} messages, "
              f"{r.bytes / 2**20:.1f} MiB in {r.seconds:.1f} s")
    return 0


def _cmd_eval_bag(args: argparse.Namespace) -> int:
    from bags.eval_bag import evaluate_bags
    from live_runtime.topics import GT_OBJECTS_TOPIC, BagLayout
    from oebevseg_core.engine.evaluate import format_iou_table, results_json
    from oebevseg_core.engine.instance_metric import format_instance_table
    from oebevseg_core.util.heap import keep_freed_memory

    keep_freed_memory()  # the model runs in this process (util.heap)
    try:
        layout = BagLayout(tuple(args.cameras), args.camera_topic, args.camera_info_topic,
                           args.lidar_topic)
    except ValueError as e:
        raise SystemExit(f"oebevseg eval-bag: error: {e}") from None
    result, _ = evaluate_bags(args.checkpoint, args.bag, args.out, device=args.device,
                              force=args.force, workers=args.workers, bf16=args.bf16,
                              slop_ms=args.slop_ms, rigs=args.rig, progress=not args.quiet,
                              calibration=args.calibration,
                              allow_count_mismatch=args.allow_count_mismatch,
                              instances=instance_config(args), backend=args.backend,
                              layout=layout)
    print(f"bags {', '.join(map(str, args.bag))}")
    print(format_iou_table({str(args.checkpoint): result.counts}, "center"))
    if result.instances.frames:
        print()
        print(format_instance_table({str(args.checkpoint): result.instances}))
    else:
        print(f"no {GT_OBJECTS_TOPIC} in the bags: vehicle instances not scored (bags "
              "converted before it was written; convert them again to score them)")
    print(result.summary())
    print(f"wrote {args.out}")
    if args.json:
        write_json(args.json, results_json({str(args.checkpoint): result.scores()}, "center",
                                           bags=[str(b) for b in args.bag],
                                           **result.to_dict()))
    return 0


def register(sub) -> None:
    v = add_parser(sub, "convert", "nuScenes -> one rosbag2 MCAP bag per scene (+ rig YAML)",
                   _cmd_convert, writes=out_dir)
    add_dataset(v)
    v.add_argument("--out", required=True, help="directory for the bags")
    v.add_argument("--scenes", nargs="+", default=None, help="scene names (default: all)")
    v.add_argument("--workers", type=non_negative_int, default=0,
                   help="processes (0: one per core)")
    add_force(v, "bags")
    add_quiet(v)

    b = add_parser(sub, "eval-bag", "score converted bags offline through the node's path and "
                                    "write the predictions as a bag", _cmd_eval_bag,
                                    writes=out_dir)
    b.add_argument("--checkpoint", required=True, help="checkpoint written by `oebevseg train` "
                                                       "or model by `oebevseg export`")
    b.add_argument("--bag", nargs="+", required=True,
                   help="rosbag2 directories (with /gt/vehicle_grid)")
    b.add_argument("--out", required=True, help="output rosbag2 directory (MCAP)")
    b.add_argument("--calibration", choices=("tf", "rig"), default=None,
                   help="tf: each bag's /tf_static mountings and /tf ego motion; rig: a rig "
                        "YAML and /odom (default: rig with --rig, else tf)")
    b.add_argument("--rig", nargs="+", default=None,
                   help="rig calibration per bag, for --calibration rig (default: "
                        "<bag>.rig.yaml beside each)")
    b.add_argument("--cameras", nargs="+", default=list(CAMERA_ORDER), metavar="NAME",
                   help="the cameras, in the order the model's slots take them (default: "
                        "nuScenes' six)")
    b.add_argument("--camera-topic", default=IMAGE_TOPIC, metavar="PATTERN",
                   help="each camera's CompressedImage topic, {camera} its name (default: "
                        "%(default)s, as convert writes)")
    b.add_argument("--camera-info-topic", default=INFO_TOPIC, metavar="PATTERN",
                   help="each camera's CameraInfo topic (default: %(default)s)")
    b.add_argument("--lidar-topic", default=LIDAR_TOPIC, metavar="TOPIC",
                   help="the LiDAR's PointCloud2, whose sweeps are the keyframes' reference "
                        "(default: %(default)s)")
    b.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    b.add_argument("--workers", type=non_negative_int, default=None,
                   help="decoding threads, which run while the model does (0: decode in the "
                        "main thread; default: 2 on a GPU or with spare cores, else 0)")
    b.add_argument("--slop-ms", type=float_in(0.0), default=60.0,
                   help="sync window around each LiDAR keyframe")
    add_bool(b, "--bf16", "bf16 autocast")
    add_backend(b)
    add_instance_args(b)
    b.add_argument("--allow-count-mismatch", action="store_true",
                   help="score a bag whose MCAP files hold another number of messages than "
                        "its metadata.yaml lists (refused otherwise)")
    add_force(b, "an output bag")
    add_json(b)
    add_quiet(b)
