"""The model's one typed config, saved inside every checkpoint, and its presets."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum

from oebevseg_core.grid import BevGrid
from oebevseg_core.sweeps import RadarReading
from oebevseg_core.types import RADAR_FEATURES

EBC_MODES = ("none", "normal", "surround")
# The network families: OE-BevSeg (this paper) and SimpleBEV (aharley/simple_bev's Segnet, the
# paper's Table I baseline, whose released nuScenes checkpoints ``import-simplebev`` converts).
ARCHS = ("oebevseg", "simplebev")


class Modality(StrEnum):
    """Which sensors feed the model (paper Table V). Its value is the short name the command
    line and checkpoints use."""

    CAMERA = "c"
    CAMERA_RADAR = "cr"
    CAMERA_LIDAR = "cl"

    @property
    def uses_lidar(self) -> bool:
        return self is Modality.CAMERA_LIDAR

    @property
    def uses_radar(self) -> bool:
        return self is Modality.CAMERA_RADAR

    @property
    def label(self) -> str:
        return {"c": "camera-only", "cr": "camera + radar", "cl": "camera + LiDAR"}[self.value]


MODALITIES = tuple(m.value for m in Modality)


@dataclass(frozen=True)
class ModelConfig:
    arch: str = "oebevseg"
    grid: BevGrid = field(default_factory=BevGrid)
    image_hw: tuple[int, int] = (448, 800)
    # VoVNetV2 encoder (stages 2-4 of V2-99) and its stride-8 neck.
    stem_channels: tuple[int, int, int] = (64, 64, 128)
    stage_conv: tuple[int, ...] = (128, 160, 192)
    stage_out: tuple[int, ...] = (256, 512, 768)
    stage_blocks: tuple[int, ...] = (1, 3, 9)
    layers_per_block: int = 5
    # eSE after every OSA block (VoVNet-detectron2 / PETR's V2-99, and what the paper's 62.27 M
    # baseline counts); False gives timm's ese_vovnet99b layout (eSE on each stage's last block).
    ese_every_block: bool = True
    neck_channels: int = 512
    feat_channels: int = 128  # image features lifted to BEV
    bev_channels: int = 128
    decoder_channels: tuple[int, int, int] = (64, 128, 256)  # ResNet-18 layer1-3
    # Ablation switches (paper Table II) and the fusion modality (Table V).
    modality: Modality = Modality.CAMERA
    ebc: str = "surround"  # none | normal (forward branch) | surround (all three branches)
    cioe_bev: bool = True
    cioe_pv: bool = True
    # EBC (Mamba) sizes.
    ebc_patch: int = 2
    ebc_expand: int = 2
    ebc_d_state: int = 16
    ebc_d_conv: int = 4
    ebc_scan_chunk: int = 100
    # CIOE PV enhance (multi-view deformable cross-attention).
    pv_dim: int = 256
    pv_heads: int = 8
    pv_anchors: int = 4  # heights of the pillar each BEV query projects into the cameras
    pv_points: int = 2  # sampling points per anchor, per head
    # Point sweeps stacked into one frame's BEV input (the keyframe's and the ones before it).
    lidar_sweeps: int = 1
    radar_sweeps: int = 3
    # SimpleBEV only (arch "simplebev"). Its voxels live in a reference camera's frame: the
    # camera in slot ``ref_camera`` (1: CAM_FRONT, as its evaluation uses), the grid shifted by
    # ``scene_centroid`` in that camera's optical axes (x right, y down, z forward), with
    # ``grid``'s extents read as x (right), z (forward) and y (down) bounds and its cells and
    # height bins as SimpleBEV's X, Z and Y (simple_bev eval_nuscenes.py: bounds +-50, +-5,
    # centroid (0, 1, 0), 200 x 8 x 200). ``resnet_blocks``: its ResNet-101 layer1-3 depths.
    ref_camera: int = 1
    scene_centroid: tuple[float, float, float] = (0.0, 1.0, 0.0)
    resnet_blocks: tuple[int, int, int] = (3, 4, 23)

    def __post_init__(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"ModelConfig.arch must be one of {ARCHS}, got {self.arch!r}")
        try:
            object.__setattr__(self, "modality", Modality(self.modality))
        except ValueError:
            raise ValueError(f"ModelConfig.modality must be one of {MODALITIES}, "
                             f"got {self.modality!r}") from None
        for name in ("lidar_sweeps", "radar_sweeps"):
            if getattr(self, name) < 1:
                raise ValueError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.ebc not in EBC_MODES:
            raise ValueError(f"ModelConfig.ebc must be one of {EBC_MODES}, got {self.ebc!r}")
        ny, nx = self.grid.shape
        if ny % (4 * self.ebc_patch) or nx % 8:
            raise ValueError(f"grid {ny}x{nx} must be divisible by 8 (decoder) and by the "
                             f"EBC patch {self.ebc_patch}")
        if self.image_hw[0] % 16 or self.image_hw[1] % 16:
            raise ValueError(f"image_hw {self.image_hw} must be multiples of 16")
        if len(self.stage_conv) != 3 or len(self.stage_out) != 3 or len(self.stage_blocks) != 3:
            raise ValueError("the encoder has exactly three stages (VoVNet stages 2-4)")

    @property
    def decode_hw(self) -> tuple[int, int] | None:
        """The input size JPEG decoding may reduce towards (``preprocess.decode_reduction``),
        or None to decode whole: SimpleBEV resizes the full-size image (nearest neighbour), so
        its models see the full decode, as in its dataset code."""
        return None if self.arch == "simplebev" else self.image_hw

    @property
    def radar_reading(self) -> RadarReading:
        """How radar sweeps are read for this model: ours (the devkit's state filters,
        velocities rotated into base_link), or for the SimpleBEV presets SimpleBEV's dataset
        code (``RadarReading.simplebev``), as their weights were trained on."""
        return RadarReading.simplebev() if self.arch == "simplebev" else RadarReading()

    @property
    def point_channels(self) -> int:
        """BEV channels contributed by radar or LiDAR rasterisation."""
        if self.modality.uses_radar:
            return len(RADAR_FEATURES) * self.grid.z_bins
        if self.modality.uses_lidar:
            return self.grid.z_bins
        return 0

    @property
    def fused_channels(self) -> int:
        """Channels of the fused, height-folded BEV features (EBC's d_model)."""
        return self.feat_channels * self.grid.z_bins + self.point_channels

    def to_dict(self) -> dict:
        d = asdict(self)
        d["grid"] = self.grid.to_dict()
        d["modality"] = self.modality.value  # plain data: checkpoints load with weights_only
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"ModelConfig: unknown keys {sorted(unknown)}")
        d["grid"] = BevGrid.from_dict(d["grid"]) if "grid" in d else BevGrid()
        for k, v in d.items():
            if isinstance(v, list):
                d[k] = tuple(v)
        return cls(**d)


def paper() -> ModelConfig:
    """The paper's model: 448x800 input, V2-99 stages 2-4, 200x200x8 grid, 128 channels."""
    return ModelConfig()


def tiny() -> ModelConfig:
    """The paper's network with small widths: the same 448x800 input, V2-99 depth (1, 3, 9 OSA
    blocks of 5 layers), grid and stride-8 features (56x100), so the same preprocessing feeds
    both presets and every shape the paper's model sees is exercised. Only channel widths,
    EBC's expansion and state size and PV enhance's heads and points are smaller."""
    return ModelConfig(
        stem_channels=(16, 16, 24), stage_conv=(16, 24, 32), stage_out=(32, 48, 64),
        neck_channels=64, feat_channels=16, bev_channels=32, decoder_channels=(16, 32, 64),
        ebc_expand=1, ebc_d_state=4, pv_dim=32, pv_heads=2, pv_anchors=2, pv_points=2)


def cpu() -> ModelConfig:
    """Sized to train on a few CPU cores: tiny's widths with a shallow encoder (1, 1, 2 OSA
    blocks of 3 layers instead of V2-99's 1, 3, 9 of 5) at 224x480, the input of the paper's
    Table IV. Everything after the encoder is tiny's. Trained from scratch on a small world,
    V2-99's depth at tiny's widths barely learns camera features in half an hour of a few
    cores; this encoder does (docs/training.md)."""
    return replace(tiny(), image_hw=(224, 480), stage_blocks=(1, 1, 2), layers_per_block=3)


def lite() -> ModelConfig:
    """The ``cpu`` preset cut for bev_node on a 2-core CPU, where each of its two model
    processes runs a one-thread forward: 8 lifted channels per height bin instead of 16 (the
    fused BEV has 72 channels with LiDAR, not 136), 16 BEV channels instead of 32 (half the
    width of every 3x3 conv on the 200 x 200 grid) and the EBC on 5x5 patches (1,600 tokens
    instead of 10,000). Everything else, the input (224x480) and the encoder included, is the
    ``cpu`` preset's; its one-thread forward is about half the ``cpu`` preset's
    (bench/bench_forward.py)."""
    return replace(cpu(), feat_channels=8, bev_channels=16, ebc_patch=5)


def simplebev_rgb() -> ModelConfig:
    """SimpleBEV's released camera-only model (simple_bev README: ResNet-101, 448 x 800
    (``res_scale`` 2), latent 128, 200 x 8 x 200, 47.6 IoU on nuScenes val; get_rgb_model.sh)."""
    return ModelConfig(arch="simplebev", stem_channels=(64, 64, 64), feat_channels=128,
                       bev_channels=128, decoder_channels=(64, 128, 256), ebc="none",
                       cioe_bev=False, cioe_pv=False)


def simplebev_rad() -> ModelConfig:
    """SimpleBEV's released camera + radar model (``--use_radar --use_metaradar --nsweeps 5``,
    no radar filters; 55.8 IoU on nuScenes val; get_rad_model.sh): the 16 radar features of
    each voxel stacked over the height bins beside the camera features."""
    return replace(simplebev_rgb(), modality=Modality.CAMERA_RADAR, radar_sweeps=5)


PRESETS = {"paper": paper, "tiny": tiny, "cpu": cpu, "lite": lite,
           "simplebev_rgb": simplebev_rgb, "simplebev_rad": simplebev_rad}
# The presets `oebevseg train` builds; the SimpleBEV ones come in through import-simplebev.
TRAINED_PRESETS = ("cpu", "lite", "paper", "tiny")


def preset(name: str, **overrides) -> ModelConfig:
    """A named preset with field overrides, e.g. ``preset("tiny", ebc="none", modality="cr")``."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {sorted(PRESETS)}")
    return replace(PRESETS[name](), **overrides)


# Paper Table II rows: (row name, ebc, cioe_bev, cioe_pv).
TABLE_II_ROWS = (
    ("baseline", "none", False, False),
    ("normal", "normal", False, False),
    ("normal+bev", "normal", True, False),
    ("surround", "surround", False, False),
    ("surround+bev", "surround", True, False),
    ("surround+bev+pv", "surround", True, True),
)
