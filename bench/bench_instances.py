"""What grouping vehicles costs beside the forward: a checkpoint's one-thread forward (as the
node's model processes run it) and the grouping of its prediction into vehicles
(``oebevseg_core.instances.vehicles``, as the node's loop runs it), interleaved on the
keyframes of a world, with the ratio.

    python bench/bench_instances.py --dataroot out/demo/nuscenes [--checkpoint C] [--frames 8]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from common import host_line

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "models" / "demo_cl.pt")
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=8, help="keyframes timed (after a warm-up)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import torch

    from oebevseg_core.engine.batch import predict_prepared
    from oebevseg_core.engine.checkpoint import load_checkpoint
    from oebevseg_core.engine.config import TrainConfig
    from oebevseg_core.engine.data import open_split
    from oebevseg_core.instances import vehicles
    from oebevseg_core.preprocess import prepare_frame

    torch.set_num_threads(args.threads)
    model, _ = load_checkpoint(args.checkpoint)
    model.eval()
    ds = open_split(TrainConfig(dataroot=args.dataroot, version=args.version), model.cfg,
                    args.split)
    if len(ds) == 0:
        print(f"split {args.split} of {args.dataroot} has no keyframes", file=sys.stderr)
        return 2
    frames = [prepare_frame(ds[i % len(ds)].frame, model.cfg) for i in range(args.frames + 1)]
    forward_ms, group_ms, found = [], [], []
    with torch.inference_mode():
        for k, prepared in enumerate(frames):
            t0 = time.perf_counter()
            pred = predict_prepared(model, [prepared], [0])[0]
            t1 = time.perf_counter()
            cars, _ = vehicles(pred.vehicle_prob, pred.center, pred.offset, model.cfg.grid)
            t2 = time.perf_counter()
            if k == 0:
                continue  # the warm-up
            forward_ms.append((t1 - t0) * 1e3)
            group_ms.append((t2 - t1) * 1e3)
            found.append(len(cars))
    f, g = statistics.median(forward_ms), statistics.median(group_ms)
    print(host_line())
    print(f"checkpoint {args.checkpoint}, {args.threads} thread(s), {len(forward_ms)} keyframes "
          f"of {args.dataroot} {args.split}, {statistics.mean(found):.1f} vehicles each")
    print(f"forward   median {f:8.1f} ms   max {max(forward_ms):8.1f} ms")
    print(f"grouping  median {g:8.2f} ms   max {max(group_ms):8.2f} ms")
    print(f"grouping / forward: {100 * g / f:.2f} % (target <= 5 %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
