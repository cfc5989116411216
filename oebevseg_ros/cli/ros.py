"""`oebevseg replay | record | demo`: the commands that run on a ROS 2 graph."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from oebevseg_core.util.argtypes import float_in, int_at_least, non_negative_int
from oebevseg_ros.cli.common import (
    add_backend,
    add_force,
    add_parser,
    add_quiet,
    add_world,
    out_dir,
)
from oebevseg_ros.package_files import DEMO_CHECKPOINT


def _cmd_replay(args: argparse.Namespace) -> int:
    from oebevseg_ros.replay import replay

    stats = replay([Path(b) for b in args.bag], rate=args.rate, loop=args.loop, start_s=args.start,
                   delay_s=args.delay, wait_for_node=args.wait_for_node,
                   wait_timeout_s=args.wait_timeout, clock_hz=args.clock,
                   remap=args.remap, to_node=args.to_node)
    print(stats.summary())
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    from oebevseg_ros.record import record

    rec = record(args.out, args.topic, duration_s=args.duration, force=args.force)
    print(rec.summary())
    print(f"wrote {args.out}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from oebevseg_ros.demo import DemoError, DemoOptions, run_demo

    opts = DemoOptions(out=args.out, checkpoint=Path(args.checkpoint), scenes=args.scenes,
                       samples_per_scene=args.samples_per_scene, seed=args.seed,
                       image_size=args.image_size, rate=args.rate, pictures=args.pictures,
                       domain_id=args.ros_domain_id, progress=not args.quiet,
                       backend=args.backend)
    try:
        result = run_demo(opts)
    except DemoError as e:
        print(f"oebevseg demo: failed: {e}", file=sys.stderr)
        return 1
    if not result.equal_to_eval_bag:
        print("oebevseg demo: failed: the recorded live grids differ from eval-bag's",
              file=sys.stderr)
        return 1
    if not result.objects_equal_to_eval_bag:
        print("oebevseg demo: failed: the recorded live vehicles differ from eval-bag's on "
              f"{result.differing_object_frames} keyframes", file=sys.stderr)
        return 1
    if result.backends is not None and not result.backends["agree"]:
        print("oebevseg demo: failed: onnxruntime's predictions differ from PyTorch's beyond "
              "the tolerance", file=sys.stderr)
        return 1
    return 0


def register(sub) -> None:
    y = add_parser(sub, "replay", "publish bags' topics at their recorded timing (several play "
                                  "back to back)", _cmd_replay)
    y.add_argument("bag", nargs="+", help="rosbag2 directories")
    y.add_argument("--rate", type=float_in(0.0, lo_open=True), default=1.0,
                   help="speed factor")
    y.add_argument("--loop", action="store_true", help="start again at the end")
    y.add_argument("--start", type=float_in(0.0), default=0.0, help="seconds into the bag")
    y.add_argument("--delay", type=float_in(0.0), default=0.5,
                   help="seconds to wait for subscribers before the first message")
    y.add_argument("--wait-for-node", metavar="NAME",
                   help="first wait until this node (e.g. bev_node) is discovered and its "
                        "subscriptions to the bags' topics are matched")
    y.add_argument("--to-node", metavar="NAME",
                   help="publish the sensor topics under this bev_node's inputs "
                        "(~/input/*: e.g. /CAM_FRONT/image_rect_compressed as "
                        "/bev_node/input/CAM_FRONT/image/compressed) and wait for it")
    y.add_argument("--wait-timeout", type=float_in(0.0, lo_open=True), default=30.0,
                   help="seconds --wait-for-node may take before replay gives up")
    y.add_argument("--clock", nargs="?", type=float_in(0.0, lo_open=True), const=40.0,
                   default=None, metavar="HZ",
                   help="also publish /clock from the bags' time, HZ times a second (40 when "
                        "given alone, as ros2 bag play --clock), for nodes under use_sim_time")
    y.add_argument("--remap", action="append", default=[], metavar="FROM:=TO",
                   help="publish topic FROM as TO (repeatable; as ros2 bag play --remap), to "
                        "feed a node whose inputs are remapped")

    d = add_parser(sub, "demo", "the main job: synthetic world -> bags -> bev_node (live) -> "
                                "recorded outputs -> IoU table and pictures", _cmd_demo,
                                writes=out_dir)
    d.add_argument("--out", default="out/demo", help="directory for everything it writes")
    d.add_argument("--checkpoint", default=str(DEMO_CHECKPOINT),
                   help="checkpoint (the committed demo checkpoint by default), or a model "
                        "written by `oebevseg export`")
    add_backend(d, "onnxruntime: export the checkpoint, run the node and eval-bag on the ONNX "
                   "model, and compare it with PyTorch on every keyframe")
    add_world(d, "world seed (the demo checkpoint trained on 101)")
    d.add_argument("--rate", type=float_in(0.0, 100.0, lo_open=True), default=0.5,
                   help="replay speed factor (0.5: keyframes at 1 Hz)")
    d.add_argument("--pictures", type=non_negative_int, default=4, help="pictures to draw")
    d.add_argument("--ros-domain-id", type=int_at_least(0), default=None,
                   help="ROS_DOMAIN_ID for its processes (default: one of its own)")
    add_quiet(d)

    rec = add_parser(sub, "record", "record live topics into an MCAP bag until Ctrl-C (our "
                                    "ros2 bag record)", _cmd_record, writes=out_dir)
    rec.add_argument("topic", nargs="+",
                     help="/name, or /name:pkg/msg/Type to insist on a type")
    rec.add_argument("--out", required=True, help="output rosbag2 directory (MCAP)")
    rec.add_argument("--duration", type=float_in(0.0, lo_open=True), default=None,
                     help="stop after this many seconds (default: at Ctrl-C / SIGTERM)")
    add_force(rec, "a bag at --out")
