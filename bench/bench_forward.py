"""A checkpoint's inference forward, stage by stage: the time of each top-level module (and
of the encoder's parts) from forward hooks, on random six-camera inputs of the checkpoint's
size, in ``torch.inference_mode`` as the node runs it. ``--preset`` times a network of that
preset at its own input size with random weights instead (what a checkpoint of it would cost).

    python bench/bench_forward.py [--checkpoint models/demo_cl.pt] [--threads 2] [--bf16]
    python bench/bench_forward.py --preset cpu --modality cl [--image-size 480x224]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "models" / "demo_cl.pt")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--preset", default=None,
                    help="a preset with random weights instead of the checkpoint")
    ap.add_argument("--modality", default=None, choices=("c", "cr", "cl"),
                    help="with --preset (default: cl, or the SimpleBEV preset's own)")
    ap.add_argument("--image-size", default=None, metavar="WxH", help="with --preset")
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--rounds", type=int, default=8, help="forwards timed (after 2 warm-ups)")
    args = ap.parse_args()
    from oebevseg_core.models.config import PRESETS, preset
    from oebevseg_ros.cli.train_args import model_image_size

    if args.threads < 1 or args.rounds < 1:
        ap.error("--threads and --rounds must be >= 1")
    if args.preset is not None:  # the arguments are checked before PyTorch loads
        if args.preset not in PRESETS:
            ap.error(f"--preset {args.preset!r}: choose from {sorted(PRESETS)}")
        try:
            size = {} if args.image_size is None else {
                "image_hw": model_image_size(args.image_size)[::-1]}
        except argparse.ArgumentTypeError as e:
            ap.error(f"--image-size: {e}")
    import torch

    from oebevseg_core.engine.batch import autocast_context
    from oebevseg_core.engine.checkpoint import CheckpointError, load_checkpoint
    from oebevseg_core.engine.examples import random_inputs as inputs
    from oebevseg_core.models import build_model
    from oebevseg_core.util.heap import keep_freed_memory

    keep_freed_memory()  # as the node's model processes run
    torch.set_num_threads(args.threads)
    if args.preset is not None:
        modality = args.modality or ("cl" if not args.preset.startswith("simplebev") else None)
        overrides = size | ({"modality": modality} if modality else {})
        model = build_model(preset(args.preset, **overrides))
        label = f"preset {args.preset}, random weights"
    else:
        try:
            model, _ = load_checkpoint(args.checkpoint)
        except CheckpointError as e:
            ap.error(str(e))
        label = args.checkpoint.name
    model.eval()
    x = inputs(model.cfg)
    spent: dict[str, float] = defaultdict(float)
    started: dict[str, float] = {}

    def hook(name: str, mod) -> None:
        mod.register_forward_pre_hook(lambda m, i: started.__setitem__(name, time.perf_counter()))
        mod.register_forward_hook(
            lambda m, i, o: spent.__setitem__(name, spent[name] + time.perf_counter()
                                              - started[name]))

    for name, mod in model.named_children():
        hook(name, mod)
    for name, mod in model.encoder.named_children():
        hook(f"encoder.{name}", mod)
    with torch.inference_mode(), autocast_context(torch.device("cpu"), args.bf16):
        for _ in range(2):
            model(*x)
        spent.clear()
        t0 = time.perf_counter()
        for _ in range(args.rounds):
            model(*x)
        total = (time.perf_counter() - t0) / args.rounds
    print(f"{label} ({model.cfg.modality}, {model.cfg.image_hw[0]}x"
          f"{model.cfg.image_hw[1]}), {torch.get_num_threads()} threads, "
          f"{'bf16' if args.bf16 else 'float32'}: forward {1000 * total:.1f} ms "
          f"(mean of {args.rounds})")
    for name, t in sorted(spent.items(), key=lambda kv: -kv[1]):
        print(f"  {name:24s} {1000 * t / args.rounds:7.1f} ms")
    if hasattr(model, "native_plane"):  # SimpleBev: its grid's outputs put into base_link
        print(f"  {'resample into base_link':24s} {1000 * resample_s(model, x, args.rounds):7.1f}"
              " ms (part of the forward)")
    return 0


def resample_s(model, x, rounds: int) -> float:
    """Seconds per ``bev_resample.resample_outputs`` of the model's native outputs."""
    import torch

    from oebevseg_core.models.bev_resample import ego_plane_T, resample_outputs

    g = model.cfg.grid
    with torch.inference_mode():
        out = model.forward_native(*x)
        src, dst = model.native_plane(x[2]), ego_plane_T(x[2].shape[0])
        resample_outputs(out, g, src, g, dst)
        t0 = time.perf_counter()
        for _ in range(rounds):
            resample_outputs(out, g, src, g, dst)
    return (time.perf_counter() - t0) / rounds


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # read-only: nothing to clean up
        print(f"{Path(__file__).name}: interrupted", file=sys.stderr)
        sys.exit(130)
