"""A prepared frame to a child process and an answer back: through the pipe (pickled) against
through a shared-memory block (``live_runtime.shared_arrays``), interleaved.

    .venv/bin/python bench/bench_frame_transport.py [--rounds 20] [--image-size 480x224]

The frame is what ``prepare_frame`` gives the demo checkpoint: six float32 images and the
LiDAR grid (8 x 200 x 200). The child touches every byte it gets (a sum), as the model would,
and answers with a few bytes. Prints per-frame wall time and the sender's CPU time.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import signal
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from live_runtime.shared_arrays import ArrayBlock, BlockReader
from oebevseg_core.util.argtypes import image_size, positive_int

ROOT = Path(__file__).resolve().parents[1]


def _child(conn) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    reader = BlockReader()
    try:
        while (job := conn.recv()) is not None:
            block, arrays = job
            items = arrays if block is None else reader.read(block, arrays)
            conn.send(float(sum(a.sum(dtype=np.float64) for item in items
                                for a in item.values())))
    except (EOFError, OSError):
        pass  # the parent went away, perhaps in the middle of a frame
    finally:
        reader.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=positive_int, default=20)
    ap.add_argument("--image-size", type=image_size, default="480x224",
                    help="WxH of the model's input")
    args = ap.parse_args()
    w, h = args.image_size
    if h < 1 or w < 1:
        ap.error(f"--image-size must be positive, got {h}x{w}")
    rng = np.random.default_rng(0)
    frame = [{"images": rng.random((6, 3, h, w), dtype=np.float32),
              "pix_T_cams": rng.random((6, 3, 3), dtype=np.float32),
              "ego_T_cams": rng.random((6, 4, 4), dtype=np.float32),
              "points_bev": rng.random((8, 200, 200), dtype=np.float32)}]
    mb = sum(a.nbytes for a in frame[0].values()) / 1e6
    ctx = mp.get_context("spawn")
    conn, end = ctx.Pipe()
    proc = ctx.Process(target=_child, args=(end,))
    proc.start()
    block = ArrayBlock()
    want = float(sum(a.sum(dtype=np.float64) for a in frame[0].values()))
    times: dict[str, list[tuple[float, float]]] = {"pipe": [], "shared memory": []}
    try:
        for i in range(args.rounds + 2):  # two warm-up rounds
            for name in times:
                c0, t0 = time.process_time(), time.perf_counter()
                conn.send((None, frame) if name == "pipe" else block.write(frame))
                got = conn.recv()
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                if abs(got - want) > 1e-6 * abs(want):
                    raise SystemExit(f"{name}: the child summed {got}, not {want}")
                if i >= 2:
                    times[name].append((wall, cpu))
    finally:
        conn.send(None)
        proc.join(10)
        block.close()
    print(f"one {mb:.1f} MB frame ({h}x{w} images + LiDAR grid) to a child and back, "
          f"medians of {args.rounds}, interleaved:")
    for name, t in times.items():
        print(f"  {name:>13}: wall {1000 * statistics.median(a for a, _ in t):6.1f} ms, sender "
              f"CPU {1000 * statistics.median(b for _, b in t):6.1f} ms")


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:  # the child was told to stop and the block unlinked on the way out
        sys.exit("bench_frame_transport.py: interrupted")
