"""A /tf_static of many frames into the node's TF tree: one message of N transforms through
``TfBuffer.add_message`` (the static table copied once per message) beside the same
transforms one ``set_static`` each (a copy per transform, as add_message stored them before),
interleaved, with the ratio. The node holds its pipeline lock while it stores a message.

    python bench/bench_tf_static.py [--frames 5000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import sys

from common import host_line, interleaved_medians

from msg_adapters.msg_types import (
    T_HEADER,
    T_QUATERNION,
    T_TF_MESSAGE,
    T_TIME,
    T_TRANSFORM,
    T_TRANSFORM_STAMPED,
    T_VECTOR3,
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    from bags.typestore import lookup
    from live_runtime.tf_buffer import TfBuffer

    T = lookup(T_TRANSFORM_STAMPED)
    transforms = []
    for i in range(args.frames):  # a chain of frames, each 1 cm from its parent
        t = T(header=lookup(T_HEADER)(
            stamp=lookup(T_TIME)(sec=0, nanosec=0),
            frame_id="base_link" if i == 0 else f"f{i - 1}"), child_frame_id=f"f{i}",
            transform=lookup(T_TRANSFORM)(
                translation=lookup(T_VECTOR3)(x=0.01, y=0.0, z=0.0),
                rotation=lookup(T_QUATERNION)(x=0.0, y=0.0, z=0.0, w=1.0)))
        transforms.append(t)
    msg = lookup(T_TF_MESSAGE)(transforms=transforms)

    def per_message():
        TfBuffer().add_message(msg, static=True)

    def per_transform():
        buf = TfBuffer()
        for t in msg.transforms:
            tr, q = t.transform.translation, t.transform.rotation
            buf.set_static(t.header.frame_id, t.child_frame_id, (tr.x, tr.y, tr.z),
                           (q.w, q.x, q.y, q.z))

    times = interleaved_medians({"add_message": per_message, "set_static each": per_transform},
                                rounds=args.rounds)
    print(host_line())
    print(f"/tf_static of {args.frames} frames, median of {args.rounds}:")
    for name, s in times.items():
        print(f"  {name:<16} {s * 1e3:9.1f} ms")
    ratio = times["set_static each"] / times["add_message"]
    print(f"  set_static each / add_message: {ratio:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
