"""Arguments of `oebevseg train`: every TrainConfig field and the model's preset, modality,
ablation switches and input, validated at parse time; and the configs of a run, new or
resumed (``--resume`` alone continues a run with the configs its checkpoint carries)."""

from __future__ import annotations

import argparse
import math
from dataclasses import MISSING, fields, replace
from enum import Enum
from pathlib import Path

from oebevseg_core.data.targets import RASTERIZATIONS
from oebevseg_core.engine.config import (
    CLIP_OF,
    CROPS,
    REFERENCE_FRAMES,
    RESUMABLE_FIELDS,
    SCHEDULES,
    TrainConfig,
    upgrade_saved,
)
from oebevseg_core.grid import BevGrid
from oebevseg_core.models.config import (
    EBC_MODES,
    MODALITIES,
    TRAINED_PRESETS,
    ModelConfig,
    preset,
)
from oebevseg_core.util.argtypes import image_size, positive_int
from oebevseg_ros.cli.common import IMAGE_SIZE_HELP


def model_image_size(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H), both positive multiples of 16 (the encoder's stride)."""
    w, h = image_size(text)
    if w <= 0 or h <= 0 or w % 16 or h % 16:
        raise argparse.ArgumentTypeError(f"size {text!r}: width and height must be positive "
                                         "multiples of 16")
    return w, h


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
    "dataroot": "nuScenes dataroot", "version": "nuScenes version (default: the one the "
                                                "dataroot holds)",
    "train_split": "split trained on", "val_split": "split validated on",
    "steps": "optimizer steps (paper: 20000); on --resume, more steps extend the run",
    "batch_size": "samples per forward, per process",
    "accumulate": "forwards accumulated per optimizer step (paper: 8 x 5 = 40)",
    "lr": "AdamW peak learning rate (one-cycle)", "weight_decay": "AdamW weight decay",
    "pct_start": "share of the steps the learning rate warms up over",
    "schedule": "learning rate after the warm-up: onecycle (anneals, the paper's) or constant",
    "grad_clip": "gradient norm clip (0: none)",
    "grad_clip_of": "what is clipped: the sum of the accumulated gradients (the released "
                    "code's) or their mean",
    "seed": "seed of weights, data order and augmentation",
    "encoder_weights": "start the encoder from a V2-99 weights file: timm's ese_vovnet99b or "
                       "DD3D's (a .pt/.pth state dict or checkpoint, or .safetensors), or "
                       "from an oebevseg checkpoint of the same preset",
    "workers": "DataLoader processes", "bf16": "bf16 autocast (CUDA, or CPUs with AMX)",
    "visibility_filter": "ignore cells of visibility-1 vehicles in the training target",
    "rasterization": "ground truth: center (cell centre in footprint) or simplebev (fillPoly)",
    "reference_frame": "the plane each sample is laid out in: ego (base_link), front-camera "
                       "(CAM_FRONT's BEV plane) or random-camera (a camera's drawn per sample, "
                       "as the released code; validation then on CAM_FRONT's)",
    "aug_zoom_min": "resize jitter: zoom of the smallest cover drawn from [min, max]; below 1 "
                    "the rest is black",
    "aug_zoom_max": "resize jitter's largest zoom",
    "aug_crop": "crop window: offset (evaluation's place moved by up to --aug-crop-offset), "
                "slack (anywhere the resized image allows) or none (evaluation's place)",
    "aug_crop_offset": "the crop offset's reach, a share of the input height, each axis",
    "aug_image_flip": "chance that a camera's image is mirrored (its intrinsics follow)",
    "aug_bev_flip": "chance of mirroring the scene about x, and independently about y "
                    "(mountings, points and targets follow)",
    "cache_frames": "decode each keyframe once and keep it in memory (small datasets)",
    "val_every": "steps between validations (0: only at the end)",
    "val_samples": "keyframes validated (0: the whole split)",
    "log_every": "steps between log lines", "checkpoint_every": "steps between last.pt writes",
    "max_minutes": "stop with a checkpoint after this wall time (0: no limit)",
}
CHOICES = {"rasterization": RASTERIZATIONS, "schedule": SCHEDULES, "aug_crop": CROPS,
           "grad_clip_of": CLIP_OF, "reference_frame": REFERENCE_FRAMES}
# Model flags -> the ModelConfig fields they set.
MODEL_FLAGS = ("modality", "ebc", "cioe_bev", "cioe_pv", "lidar_sweeps", "radar_sweeps")


def add_train_config(p: argparse.ArgumentParser) -> None:
    """One flag per TrainConfig field; not given, each is None (the config's default, or on
    --resume the checkpoint's), and the help shows the config's default."""
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name) if f.default is not MISSING else None
        text = f"{HELP[f.name]} (default: {default})" if f.name != "version" else HELP[f.name]
        if isinstance(f.default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            kind = type(f.default)
            conv = _finite(kind) if kind in (int, float) else kind
            p.add_argument(flag, type=conv, default=None, help=text,
                           choices=CHOICES.get(f.name))


def add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default=None, choices=TRAINED_PRESETS,
                   help="model preset (default: paper)")
    p.add_argument("--modality", default=None, choices=MODALITIES,
                   help="c (camera), cr (+ radar) or cl (+ LiDAR) (default: the preset's, c)")
    p.add_argument("--ebc", default=None, choices=EBC_MODES,
                   help="EBC branches (paper Table II; default: surround)")
    p.add_argument("--cioe-bev", action=argparse.BooleanOptionalAction, default=None,
                   help="CIOE's BEV enhance (default: on)")
    p.add_argument("--cioe-pv", action=argparse.BooleanOptionalAction, default=None,
                   help="CIOE's PV enhance (default: on)")
    p.add_argument("--image-size", type=model_image_size, default=None, metavar="WxH",
                   help=f"the network's input, {IMAGE_SIZE_HELP} (default: the preset's; "
                        "paper 800x448, cpu and lite 480x224)")
    p.add_argument("--bev-range", type=_finite(float), default=None, metavar="M",
                   help="half-width of the square BEV grid in metres (default: 50)")
    p.add_argument("--bev-resolution", type=_finite(float), default=None, metavar="M",
                   help="BEV cell size in metres (default: 0.5)")
    p.add_argument("--lidar-sweeps", type=positive_int, default=None,
                   help="LiDAR sweeps stacked per frame (default: 1)")
    p.add_argument("--radar-sweeps", type=positive_int, default=None,
                   help="radar sweeps stacked per frame (default: 3)")


def _model_overrides(args: argparse.Namespace) -> dict:
    over = {k: getattr(args, k) for k in MODEL_FLAGS if getattr(args, k) is not None}
    if args.image_size is not None:
        w, h = args.image_size
        over["image_hw"] = (h, w)
    if args.bev_range is not None or args.bev_resolution is not None:
        r = args.bev_range if args.bev_range is not None else 50.0
        res = args.bev_resolution if args.bev_resolution is not None else 0.5
        if not (r > 0 and res > 0):
            raise ValueError(f"--bev-range and --bev-resolution must be positive, got {r}, {res}")
        over["grid"] = BevGrid(xmin=-r, xmax=r, ymin=-r, ymax=r, resolution=res)
    return over


def _given_train_fields(args: argparse.Namespace) -> dict:
    return {f.name: getattr(args, f.name) for f in fields(TrainConfig)
            if getattr(args, f.name, None) is not None}


def train_config_from(args: argparse.Namespace, base: TrainConfig = TrainConfig()
                      ) -> TrainConfig:
    return replace(base, **_given_train_fields(args))


def model_config_from(args: argparse.Namespace) -> ModelConfig:
    return preset(args.preset or "paper", **_model_overrides(args))


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _show(value) -> str:
    return repr(value.value if isinstance(value, Enum) else value)


def resumed_configs(args: argparse.Namespace, model_cfg: ModelConfig, train: dict
                    ) -> tuple[ModelConfig, TrainConfig]:
    """The checkpoint's configs with the flags given on top: those that may change on a
    resumed run (where it runs, for how long, its logging) are taken; any other that differs
    from the run's is refused with the field named."""
    saved = TrainConfig.from_dict(upgrade_saved(train))
    refused = []
    for name, value in _model_overrides(args).items():
        if getattr(model_cfg, name) != value:
            refused.append(f"model {name} (the run has {_show(getattr(model_cfg, name))})")
    if args.preset is not None:
        diffs = [f.name for f in fields(ModelConfig) if f.name not in _model_overrides(args)
                 and getattr(preset(args.preset), f.name) != getattr(model_cfg, f.name)]
        if diffs:
            refused.append(f"--preset {args.preset} (the run's model differs in "
                           f"{', '.join(diffs)})")
    changes = {}
    for name, value in _given_train_fields(args).items():
        if name in RESUMABLE_FIELDS:
            changes[name] = value
        elif getattr(saved, name) != value:
            refused.append(f"{_flag(name)} (the run has {_show(getattr(saved, name))})")
    if refused:
        raise ValueError(f"--resume continues the run as it was; these cannot change: "
                         f"{'; '.join(refused)}")
    return model_cfg, replace(saved, **changes)


def run_configs(args: argparse.Namespace) -> tuple[ModelConfig, TrainConfig, str]:
    """(model config, train config, run directory as given) of `oebevseg train ARGS` (the
    directory stays a string: ``Path("")`` would be the working directory)."""
    from oebevseg_core.data.nuscenes_dataset import dataset_version

    if args.resume is not None:
        from oebevseg_core.engine.checkpoint import read_configs

        model_cfg, extra = read_configs(args.resume)
        if "train_config" not in extra:
            raise ValueError(f"checkpoint {args.resume} holds no training state (weights "
                             "only); it can be evaluated but not resumed")
        model_cfg, cfg = resumed_configs(args, model_cfg, extra["train_config"])
        out = args.out if args.out is not None else str(Path(args.resume).parent)
        return model_cfg, cfg, out
    if args.out is None:
        raise ValueError("--out is required (a run directory), unless --resume names a run's "
                         "checkpoint")
    if args.encoder_weights is not None and not args.encoder_weights.strip():
        raise ValueError("--encoder-weights is empty; name a weights file or leave the flag "
                         "out")
    cfg = train_config_from(args)
    cfg = replace(cfg, version=dataset_version(cfg.dataroot, args.version))
    return model_config_from(args), cfg, args.out
