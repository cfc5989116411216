"""The training run's typed config, stored in every checkpoint beside the model config."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from oebevseg_core.data.targets import RASTERIZATIONS

SCHEDULES = ("onecycle", "constant")
CROPS = ("offset", "slack", "none")
CLIP_OF = ("sum", "mean")
# The plane each training sample's scene is laid out in (``engine.augment``): base_link
# (ours), CAM_FRONT's BEV plane, or a random camera's each sample (the released code's:
# SimpleBEV's dataset, refcam drawn per sample; its evaluation uses CAM_FRONT's).
REFERENCE_FRAMES = ("ego", "front-camera", "random-camera")
# Fields that older checkpoints kept in the train config; they shape the model's input and
# live in ModelConfig now (``oebevseg_core.engine.checkpoint`` moves them on load).
MOVED_TO_MODEL_CONFIG = ("lidar_sweeps", "radar_sweeps")


@dataclass(frozen=True)
class TrainConfig:
    """Defaults are the paper's recipe (Sec. IV-B): AdamW at 5e-4, one-cycle schedule, 20k
    iterations of batch 8 accumulated over 5 (= 40). Where the paper is silent they follow
    the released code (SimpleBEV's train_nuscenes.py): weight decay 1e-7, the sum of the
    accumulated gradients clipped at 5, OneCycleLR's shape, the visibility-filtered target,
    resize 0.8-1.2 with a crop offset, image and BEV flips, and each sample laid out in a
    random camera's BEV plane (``oebevseg_core.engine.augment``)."""

    dataroot: str = "data/nuscenes"
    version: str = "v1.0-trainval"
    train_split: str = "train"
    val_split: str = "val"
    steps: int = 20_000  # optimizer steps ("iterations")
    batch_size: int = 8  # samples per forward, per process
    accumulate: int = 5  # forwards per optimizer step
    lr: float = 5e-4
    weight_decay: float = 1e-7
    pct_start: float = 0.05  # one-cycle warm-up share of the steps
    schedule: str = "onecycle"  # onecycle (the paper's) | constant (after the same warm-up)
    grad_clip: float = 5.0  # 0: no clipping
    grad_clip_of: str = "sum"  # sum (the released code's) or mean of the accumulated gradients
    seed: int = 0
    encoder_weights: str = ""  # a timm / DD3D V2-99 weights file the encoder starts from
    workers: int = 4  # DataLoader processes per training process
    bf16: bool = False  # bf16 autocast (CUDA, or CPUs with AMX)
    visibility_filter: bool = True  # the filtered protocol in the training target
    rasterization: str = "center"
    reference_frame: str = "random-camera"  # REFERENCE_FRAMES: the plane a sample is laid out in
    aug_zoom_min: float = 0.8  # resize jitter: zoom of the smallest cover, uniform in [min, max]
    aug_zoom_max: float = 1.2
    aug_crop: str = "offset"  # offset: evaluation's place moved; slack: anywhere; none
    aug_crop_offset: float = 0.2  # the offset's reach, a share of the input height, each axis
    aug_image_flip: float = 0.5  # chance that a camera's image is mirrored
    aug_bev_flip: float = 0.5  # chance of a mirror about x, and (independently) about y
    cache_frames: bool = False  # decode each keyframe once and keep it in memory
    val_every: int = 500  # steps between validations (0: only at the end)
    val_samples: int = 0  # keyframes validated (0: the whole split)
    log_every: int = 10
    checkpoint_every: int = 500
    max_minutes: float = 0.0  # stop (with a checkpoint) after this wall time; 0: no limit

    def __post_init__(self) -> None:
        positive = ("steps", "batch_size", "accumulate", "log_every", "checkpoint_every")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("workers", "val_every", "val_samples"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("lr", "weight_decay", "grad_clip", "aug_crop_offset", "max_minutes"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"TrainConfig.{name} must be finite and >= 0, got {v}")
        if self.lr == 0:
            raise ValueError("TrainConfig.lr must be > 0")
        if not (math.isfinite(self.aug_zoom_min) and math.isfinite(self.aug_zoom_max)
                and 0 < self.aug_zoom_min <= self.aug_zoom_max):
            raise ValueError(f"TrainConfig.aug_zoom_min and aug_zoom_max must satisfy "
                             f"0 < min <= max, got {self.aug_zoom_min}, {self.aug_zoom_max}")
        for name in ("aug_image_flip", "aug_bev_flip"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"TrainConfig.{name} is a probability in [0, 1], "
                                 f"got {getattr(self, name)}")
        for name, allowed in (("aug_crop", CROPS), ("grad_clip_of", CLIP_OF),
                              ("reference_frame", REFERENCE_FRAMES)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"TrainConfig.{name} must be one of {allowed}, "
                                 f"got {getattr(self, name)!r}")
        if not 0 < self.pct_start < 1:
            raise ValueError(f"TrainConfig.pct_start must be in (0, 1), got {self.pct_start}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"TrainConfig.schedule must be one of {SCHEDULES}, "
                             f"got {self.schedule!r}")
        if self.rasterization not in RASTERIZATIONS:
            raise ValueError(f"TrainConfig.rasterization must be one of {RASTERIZATIONS}, "
                             f"got {self.rasterization!r}")

    @property
    def val_protocol(self) -> str:
        """The protocol that picks the best checkpoint: the one the target trains for."""
        return "filtered" if self.visibility_filter else "unfiltered"

    @property
    def val_frame(self) -> str:
        """The grid validation scores on (data.targets.BEV_FRAMES): base_link for a run laid
        out in base_link; CAM_FRONT's plane for one laid out in camera planes, the inputs in
        it too, as the released code validates (SimpleBEV's dataset, refcam_id 1)."""
        return "ego" if self.reference_frame == "ego" else "front-camera"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """The config a saved dict describes; see ``upgrade_saved`` for older layouts."""
        d = {k: v for k, v in d.items() if k not in MOVED_TO_MODEL_CONFIG}
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"TrainConfig: unknown keys {sorted(unknown)}")
        return cls(**d)


# What a run did before the augmentation and clip followed the released code: a dict with
# ``aug_zoom`` (zoom in [1, 1 + aug_zoom]) and ``aug_crop`` a bool, no flips, the mean clipped.
_BEFORE_RELEASED_RECIPE = {"grad_clip_of": "mean", "visibility_filter": False,
                           "aug_image_flip": 0.0, "aug_bev_flip": 0.0}


def upgrade_saved(d: dict) -> dict:
    """A train-config dict as a checkpoint stored it -> today's layout, every field filled
    with what that run really did: a field added since was at its default then, except those
    of the released recipe, which an older run did not have."""
    d = dict(d)
    d.setdefault("reference_frame", "ego")  # every run before the field was laid out in base_link
    if "aug_zoom" in d:
        zoom = d.pop("aug_zoom")
        d.setdefault("aug_zoom_min", 1.0)
        d.setdefault("aug_zoom_max", 1.0 + zoom)
        if isinstance(d.get("aug_crop"), bool):
            d["aug_crop"] = "slack" if d["aug_crop"] else "none"
        d = _BEFORE_RELEASED_RECIPE | d
    return TrainConfig().to_dict() | d


def trained_reference_frame(extra: dict) -> str:
    """The plane the run behind a checkpoint's ``extra`` payload laid its samples out in:
    its train config's; base_link for a run from before the field or a model trained
    elsewhere (an import)."""
    train = extra.get("train_config") if isinstance(extra, dict) else None
    return upgrade_saved(train)["reference_frame"] if isinstance(train, dict) else "ego"


# Fields that may differ between a run and the checkpoint it resumes: where it runs and for
# how long, not what it learns (more steps extend a run; a one-cycle schedule then stretches
# its annealing over the new length).
RESUMABLE_FIELDS = frozenset({"dataroot", "workers", "val_every", "val_samples", "log_every",
                              "checkpoint_every", "max_minutes", "cache_frames", "steps"})


def config_mismatch(a: dict, b: dict, ignore: frozenset = frozenset()) -> list[str]:
    """'key: a != b' for every field where two config dicts differ (nested dicts flattened)."""
    out = []
    for k in sorted(set(a) | set(b)):
        if k in ignore:
            continue
        va, vb = a.get(k, "<missing>"), b.get(k, "<missing>")
        if isinstance(va, dict) and isinstance(vb, dict):
            out += [f"{k}.{m}" for m in config_mismatch(va, vb)]
        elif (list(va) if isinstance(va, (list, tuple)) else va) != \
                (list(vb) if isinstance(vb, (list, tuple)) else vb):
            out.append(f"{k}: {va!r} != {vb!r}")
    return out
