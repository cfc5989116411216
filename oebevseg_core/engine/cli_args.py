"""Arguments of `oebevseg train | eval | visualize`: every TrainConfig field and the model
preset, modality and ablation switches, validated at parse time."""

from __future__ import annotations

import argparse
import math
from dataclasses import MISSING, fields, replace

from oebevseg_core.data.targets import RASTERIZATIONS
from oebevseg_core.engine.config import SCHEDULES, TrainConfig
from oebevseg_core.grid import BevGrid
from oebevseg_core.models.config import EBC_MODES, MODALITIES, PRESETS, ModelConfig, preset


def hw_size(text: str) -> tuple[int, int]:
    """'HxW' (e.g. 224x480) -> (H, W), positive multiples of 16."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 224x480 (HxW), got {text!r}") \
            from None
    if h <= 0 or w <= 0 or h % 16 or w % 16:
        raise argparse.ArgumentTypeError(f"size {text!r}: height and width must be positive "
                                         "multiples of 16")
    return h, w


def _bool(text: str) -> bool:
    t = text.lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def _finite(kind):
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") \
                from None
        if isinstance(v, float) and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
        return v
    parse.__name__ = kind.__name__
    return parse


HELP = {
    "steps": "optimizer steps (paper: 20000)", "batch_size": "samples per forward, per process",
    "accumulate": "forwards accumulated per optimizer step (paper: 8 x 5 = 40)",
    "lr": "AdamW peak learning rate (one-cycle)", "workers": "DataLoader processes",
    "bf16": "bf16 autocast (CUDA, or CPUs with AMX)",
    "visibility_filter": "ignore cells of visibility-1 vehicles in the training target",
    "rasterization": "ground truth: center (cell centre in footprint) or simplebev (fillPoly)",
    "schedule": "learning rate after the warm-up: onecycle (anneals, the paper's) or constant",
    "cache_frames": "decode each keyframe once and keep it in memory (small datasets)",
    "max_minutes": "stop with a checkpoint after this wall time (0: no limit)",
    "val_every": "steps between validations (0: only at the end)",
}


CHOICES = {"rasterization": RASTERIZATIONS, "schedule": SCHEDULES}


def add_train_config(p: argparse.ArgumentParser) -> None:
    for f in fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        kind = type(f.default) if f.default is not MISSING else str
        if kind is bool:
            p.add_argument(flag, type=_bool, default=None, metavar="BOOL", help=HELP.get(f.name))
        else:
            conv = _finite(kind) if kind in (int, float) else kind
            p.add_argument(flag, type=conv, default=None, help=HELP.get(f.name),
                           choices=CHOICES.get(f.name))


def add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="paper", choices=sorted(PRESETS))
    p.add_argument("--modality", default=None, choices=MODALITIES)
    p.add_argument("--ebc", default=None, choices=EBC_MODES)
    p.add_argument("--cioe-bev", type=_bool, default=None, metavar="BOOL")
    p.add_argument("--cioe-pv", type=_bool, default=None, metavar="BOOL")
    p.add_argument("--image-size", type=hw_size, default=None, metavar="HxW",
                   help="override the preset's input (e.g. 224x480, paper Table IV)")
    p.add_argument("--bev-range", type=_finite(float), default=None, metavar="M",
                   help="half-width of the square BEV grid in metres (default 50)")
    p.add_argument("--bev-resolution", type=_finite(float), default=None, metavar="M",
                   help="BEV cell size in metres (default 0.5)")


def train_config_from(args: argparse.Namespace, base: TrainConfig = TrainConfig()
                      ) -> TrainConfig:
    given = {f.name: getattr(args, f.name) for f in fields(TrainConfig)
             if getattr(args, f.name, None) is not None}
    return replace(base, **given)


def model_config_from(args: argparse.Namespace) -> ModelConfig:
    over = {k: getattr(args, k) for k in ("modality", "ebc", "cioe_bev", "cioe_pv")
            if getattr(args, k) is not None}
    if args.image_size is not None:
        over["image_hw"] = args.image_size
    if args.bev_range is not None or args.bev_resolution is not None:
        r = args.bev_range if args.bev_range is not None else 50.0
        res = args.bev_resolution if args.bev_resolution is not None else 0.5
        if not (r > 0 and res > 0):
            raise ValueError(f"--bev-range and --bev-resolution must be positive, got {r}, {res}")
        over["grid"] = BevGrid(xmin=-r, xmax=r, ymin=-r, ymax=r, resolution=res)
    return preset(args.preset, **over)
