"""eval-bag throughput beside the model alone, same checkpoint, preset and input size.

    .venv/bin/python bench/bench_eval_bag.py [--dataroot DIR] [--checkpoint models/demo_cl.pt]

Without --dataroot it generates a synthetic world (six 1600x900 JPEG cameras, LiDAR, radars) and
converts it first. Model only = ``predict_prepared`` over the keyframes, prepared beforehand
(no decoding, no bag reading); eval-bag = the whole command's work (read, sync, decode,
prepare, infer, score, write the output bag), with decoding threads (``--workers``) and
without (0). Timed round-robin, medians; the ratio is eval-bag / model-only throughput.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import torch

from bags.convert import convert
from bags.eval_bag import BagEvaluator
from oebevseg_core.data.nuscenes_dataset import NuScenesBevDataset
from oebevseg_core.engine.batch import predict_prepared
from oebevseg_core.engine.checkpoint import load_checkpoint
from oebevseg_core.preprocess import prepare_frame
from oebevseg_core.synth.config import SynthConfig
from oebevseg_core.synth.generate import generate

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--dataroot", type=Path, help="a v1.0-mini nuScenes-format world (default: "
                                                 "generate one)")
    p.add_argument("--checkpoint", type=Path, default=ROOT / "models" / "demo_cl.pt")
    p.add_argument("--scenes", type=int, default=1)
    p.add_argument("--samples-per-scene", type=int, default=20)
    p.add_argument("--image-size", default="1600x900")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args()
    model, _ = load_checkpoint(args.checkpoint)
    model.eval()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = args.dataroot
        if root is None:
            w, h = (int(v) for v in args.image_size.split("x"))
            root = generate(SynthConfig(scenes=args.scenes,
                                        samples_per_scene=args.samples_per_scene, seed=404,
                                        image_width=w, image_height=h), tmp / "ns",
                            progress=False)
        bags_dir = tmp / "bags"
        convert(root, "v1.0-mini", bags_dir, workers=1, progress=False)
        bags = sorted(b for b in bags_dir.iterdir() if (b / "metadata.yaml").is_file())
        ds = NuScenesBevDataset(root, "v1.0-mini", None, use_radar=model.cfg.modality == "cr",
                                use_lidar=model.cfg.modality.uses_lidar,
                                image_hw=model.cfg.image_hw)
        frames = [ds.frame_and_boxes(s["token"])[0] for s in ds.nusc.sample]
        prepared = [prepare_frame(f, model.cfg) for f in frames]
        n = len(prepared)

        def model_only():
            for prep, f in zip(prepared, frames):
                predict_prepared(model, [prep], [f.stamp_ns])

        def eval_bag(workers):
            def run():
                out = tmp / f"out{workers}"
                shutil.rmtree(out, ignore_errors=True)
                ev = BagEvaluator(model, workers=workers, progress=False)
                res = ev.run(bags, out)
                assert len(res.scored) == n, res.summary()
            return run

        fns = {"model only": model_only, f"eval-bag, {args.workers} decoding threads":
               eval_bag(args.workers), "eval-bag, decoding inline": eval_bag(0)}
        model_only()  # warm-up
        times = {k: [] for k in fns}
        for _ in range(args.rounds):
            for k, fn in fns.items():
                t = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t)
        med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
        cfg = model.cfg
        w, h = (int(v) for v in args.image_size.split("x"))
        print(f"checkpoint {args.checkpoint.name}: modality {cfg.modality}, ebc {cfg.ebc}, "
              f"input {cfg.image_hw[0]}x{cfg.image_hw[1]}; {n} keyframes of six {w}x{h} "
              f"JPEGs; {torch.get_num_threads()} torch threads; medians of {args.rounds} "
              "rounds")
        base = n / med["model only"]
        for k, sec in med.items():
            rate = n / sec
            print(f"  {k:<34} {rate:6.2f} keyframes/s  ({100 * rate / base:5.1f} % of model "
                  "only)")


if __name__ == "__main__":
    main()
