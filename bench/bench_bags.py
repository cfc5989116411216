"""Bag tools on this machine: conversion speed and replay timing at 1x.

    .venv/bin/python bench/bench_bags.py [--dataroot out/demo/nuscenes]

Without --dataroot it generates a 2-scene x 10-keyframe synthetic world at 1600x900 first.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from bags.convert import convert
from oebevseg_core.synth.config import SynthConfig
from oebevseg_core.synth.generate import generate
from oebevseg_ros.replay import replay


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--dataroot", type=Path)
    p.add_argument("--version", default="v1.0-mini")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataroot
        if root is None:
            root = generate(SynthConfig(scenes=2, samples_per_scene=10), Path(tmp) / "ns",
                            progress=False)
        out = Path(tmp) / "bags"
        convert(root, args.version, out, force=True, workers=1, progress=False)  # warm caches
        for workers in (1, min(2, os.cpu_count() or 1)):
            t = time.perf_counter()
            reps = convert(root, args.version, out, force=True, workers=workers, progress=False)
            sec = time.perf_counter() - t
            kf = sum(r.keyframes for r in reps)
            msgs = sum(r.messages for r in reps)
            mib = sum(r.bytes for r in reps) / 2**20
            print(f"convert, {workers} worker(s): {len(reps)} scenes, {kf} keyframes, {msgs} "
                  f"messages, {mib:.0f} MiB in {sec:.1f} s = {kf / sec:.1f} keyframes/s "
                  "(sweeps included)")
        os.environ.setdefault("ROS_DOMAIN_ID", "77")
        os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        stats = replay(reps[0].bag, rate=1.0, delay_s=0.2, log=lambda *a, **k: None)
        print(f"replay {reps[0].bag.name} at 1x: {stats.summary()}")


if __name__ == "__main__":
    main()
