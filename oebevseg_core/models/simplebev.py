"""SimpleBEV (Harley et al., aharley/simple_bev ``nets/segnet.py``: ``Segnet``), the paper's
Table I baseline, computed as its released code computes it, so that its released nuScenes
checkpoints run here (``oebevseg import-simplebev``).

Its voxels live in a reference camera's frame (``ModelConfig.ref_camera``, CAM_FRONT), so the
network runs on that grid (``forward_native``: rows forward, columns right, as SimpleBEV's
BEV tensors) and ``forward`` resamples its outputs into the base_link grid every consumer of
a model reads (``bev_resample``). The parts shared with OE-BevSeg (the ResNet-18 BEV decoder,
the heads) are ours; the ones it computes differently (its ResNet-101 encoder, its
unprojection and its mean over cameras) are written here after its code.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from oebevseg_core.models.bev_resample import (
    camera_plane_T,
    ego_plane_T,
    resample_outputs,
    rigid_inverse,
)
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.models.decoder import BevDecoder
from oebevseg_core.models.layers import Head
from oebevseg_core.models.resnet import EXPANSION, bottleneck_stage, resnet_stem
from oebevseg_core.simplebev_inputs import camera_grid_bounds
from oebevseg_core.types import RADAR_FEATURES

# ImageNet statistics its Segnet normalises with (segnet.py: self.mean, self.std).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# SimpleBEV's epsilons: the projection's depth clamp (vox.py unproject_image_to_mem) and the
# masked mean's denominator (basic.py EPS).
DEPTH_EPS = 1e-6
MEAN_EPS = 1e-6


def plain_instance_norm(c: int) -> nn.Module:
    """nn.InstanceNorm2d without affine or running statistics, as every SimpleBEV BEV block."""
    return nn.InstanceNorm2d(c)


class UpsamplingConcat(nn.Module):
    """segnet.py's UpsamplingConcat: x2 bilinear, concatenate after the skip, two conv-IN-ReLU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.upsample = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)
        self.conv = nn.Sequential(
            nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.InstanceNorm2d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), nn.InstanceNorm2d(c_out),
            nn.ReLU(inplace=True))

    def forward(self, x_to_upsample: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return self.conv(torch.cat([x, self.upsample(x_to_upsample)], 1))


class ResNetEncoder(nn.Module):
    """segnet.py's Encoder_res101: torchvision's ResNet stem + layer1-2 (``backbone``, stride
    8, 512 channels) and layer3 (stride 16, 1024), upsampled and concatenated back at stride
    8, then a 1x1 conv to ``c_out`` channels. (B, 3, H, W) normalised -> (B, c_out, H/8, W/8)."""

    def __init__(self, c_out: int, blocks: tuple[int, int, int] = (3, 4, 23)) -> None:
        super().__init__()
        b1, b2, b3 = blocks
        self.backbone = nn.Sequential(*resnet_stem(), bottleneck_stage(64, 64, b1, 1),
                                      bottleneck_stage(64 * EXPANSION, 128, b2, 2))
        self.layer3 = bottleneck_stage(128 * EXPANSION, 256, b3, 2)
        self.upsampling_layer = UpsamplingConcat(256 * EXPANSION + 128 * EXPANSION, 512)
        self.depth_layer = nn.Conv2d(512, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.backbone(x)
        return self.depth_layer(self.upsampling_layer(self.layer3(x1), x1))


def voxel_centres(cfg: ModelConfig) -> torch.Tensor:
    """(Z * Y * X, 3) voxel centres in the reference camera's frame, SimpleBEV's memory order
    (Z forward, Y down, X right; x fastest), as vox.py's Mem2Ref of gridcloud3d."""
    (x0, dx, nx), (y0, dy, ny), (z0, dz, nz) = camera_grid_bounds(cfg.grid, cfg.scene_centroid)

    def centres(lo: float, size: float, n: int) -> torch.Tensor:
        return (torch.arange(n, dtype=torch.float64) + 0.5) * size + lo

    z, y, x = torch.meshgrid(centres(z0, dz, nz), centres(y0, dy, ny), centres(x0, dx, nx),
                             indexing="ij")
    return torch.stack([x, y, z], -1).reshape(-1, 3).float()


def unproject_mean(feats: torch.Tensor, featpix_T_cams: torch.Tensor,
                   cams_T_cam0: torch.Tensor, xyz_cam0: torch.Tensor,
                   zyx: tuple[int, int, int]) -> torch.Tensor:
    """vox.py's unproject_image_to_mem for every camera, then segnet.py's mean over cameras.

    feats (B, S, C, Hf, Wf); featpix_T_cams (B, S, 4, 4) for the feature map; cams_T_cam0
    (B, S, 4, 4); xyz_cam0 (N, 3). Returns (B, C, Z, Y, X). As SimpleBEV: a voxel's pixel is
    valid when it lies in (-0.5, W - 0.5) x (-0.5, H - 0.5) in front of the camera, it is
    sampled bilinearly at the coordinate normalised by (W - 1, H - 1) but read by grid_sample
    with align_corners=False (its code's mix, kept for its weights), and the mean over cameras
    counts, per channel, the cameras whose sample is not exactly zero. The products are
    formed in its order (pixel matrix times pose, applied to the points), one camera at a
    time, so that memory holds two voxel grids of features instead of one per camera."""
    b, s, c, hf, wf = feats.shape
    nz, ny, nx = zyx
    xyz1 = torch.cat([xyz_cam0, torch.ones_like(xyz_cam0[:, :1])], 1).t()  # (4, N)
    pix_T_cam0 = featpix_T_cams @ cams_T_cam0  # (B, S, 4, 4)
    numer = feats.new_zeros(b, c, xyz_cam0.shape[0])
    denom = feats.new_zeros(b, c, xyz_cam0.shape[0])
    for i in range(s):
        z = (cams_T_cam0[:, i] @ xyz1)[:, 2]  # (B, N)
        pix = pix_T_cam0[:, i] @ xyz1  # (B, 4, N)
        depth = pix[:, 2].clamp(min=DEPTH_EPS)
        u, v = pix[:, 0] / depth, pix[:, 1] / depth
        valid = ((u > -0.5) & (u < wf - 0.5) & (v > -0.5) & (v < hf - 0.5)
                 & (z > 0.0)).to(feats.dtype)  # (B, N)
        gx = (2.0 * (u / float(wf - 1)) - 1.0).clamp(-2.0, 2.0)
        gy = (2.0 * (v / float(hf - 1)) - 1.0).clamp(-2.0, 2.0)
        grid = torch.stack([gx, gy], -1).unsqueeze(1)  # (B, 1, N, 2)
        values = F.grid_sample(feats[:, i], grid, align_corners=False)[:, :, 0]  # (B, C, N)
        values = values * valid.unsqueeze(1)
        seen = (values.abs() > 0).to(feats.dtype)
        numer = numer + values * seen
        denom = denom + seen
    return (numer / (MEAN_EPS + denom)).view(b, c, nz, ny, nx)


def fold_heights(mem: torch.Tensor) -> torch.Tensor:
    """(B, C, Z, Y, X) -> (B, C * Y, Z, X), channel c * Y + y (segnet.py's permute/reshape)."""
    b, c, nz, ny, nx = mem.shape
    return mem.permute(0, 1, 3, 2, 4).reshape(b, c * ny, nz, nx)


class SimpleBev(nn.Module):
    """SimpleBEV's Segnet (ResNet-101, ``do_rgbcompress``, optionally ``use_radar`` +
    ``use_metaradar``) with OE-BevSeg's interface.

    forward(images (B, S, 3, H, W) in [0, 1], pix_T_cams (B, S, 3, 3) for those pixels,
    ego_T_cams (B, S, 4, 4), points_bev (B, 16 * Y, Z, X) radar voxels in the reference
    camera's grid or None) returns seg logits, center in [0, 1] and offset (cells) on the
    base_link grid, like OEBevSeg. ``forward_native`` returns them on SimpleBEV's grid.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.arch != "simplebev":
            raise ValueError(f"SimpleBev needs a ModelConfig with arch 'simplebev', got "
                             f"{cfg.arch!r}")
        if cfg.modality.uses_lidar:
            raise ValueError("the SimpleBEV presets are camera-only or camera + radar")
        self.cfg = cfg
        c, y = cfg.feat_channels, cfg.grid.z_bins
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("xyz_cam0", voxel_centres(cfg), persistent=False)
        self.encoder = ResNetEncoder(c, cfg.resnet_blocks)
        points = len(RADAR_FEATURES) * y if cfg.modality.uses_radar else 0
        self.compressor = nn.Sequential(nn.Conv2d(c * y + points, cfg.bev_channels, 3, padding=1,
                                                  bias=False),
                                        nn.InstanceNorm2d(cfg.bev_channels), nn.GELU())
        self.decoder = BevDecoder(cfg.bev_channels, cfg.decoder_channels,
                                  norm=plain_instance_norm)
        heads = dict(norm=plain_instance_norm)
        self.feat_head = Head(cfg.bev_channels, cfg.bev_channels, **heads)  # unused output
        self.seg_head = Head(cfg.bev_channels, 1, **heads)
        self.center_head = Head(cfg.bev_channels, 1, **heads)
        self.offset_head = Head(cfg.bev_channels, 2, **heads)
        # Its learnable loss weights (ce, center, offset); training-time only, kept so that an
        # imported checkpoint holds everything SimpleBEV's did.
        self.loss_weights = nn.Parameter(torch.zeros(3))

    def reference_first(self, x: torch.Tensor) -> torch.Tensor:
        """The camera axis (dim 1) with the reference camera moved to slot 0 and slot 0's to
        its place (nuscenesdataset.py get_single_item)."""
        r = self.cfg.ref_camera
        if r == 0:
            return x
        order = list(range(x.shape[1]))
        order[0], order[r] = r, 0
        return x[:, order]

    def forward_native(self, images: torch.Tensor, pix_T_cams: torch.Tensor,
                       ego_T_cams: torch.Tensor, points_bev: torch.Tensor | None = None
                       ) -> dict[str, torch.Tensor]:
        """Outputs on SimpleBEV's grid (B, C, Z, X): seg logits, center in [0, 1] and its offset
        in cells, channel 0 along X and 1 along Z, from the cell to its centre (SimpleBEV's
        target is cell minus centre; the sign is ours, as OE-BevSeg's)."""
        cfg = self.cfg
        b, s, _, h, w = images.shape
        if (h, w) != tuple(cfg.image_hw):
            raise ValueError(f"images are {h}x{w} but the model was built for "
                             f"{cfg.image_hw[0]}x{cfg.image_hw[1]}; preprocess them first")
        if s <= cfg.ref_camera:
            raise ValueError(f"the reference camera is slot {cfg.ref_camera}, but there are "
                             f"only {s} cameras")
        images, pix_T_cams, ego_T_cams = (self.reference_first(t) for t in
                                          (images, pix_T_cams, ego_T_cams))
        # Its loader's rgb - 0.5 and its forward's + 0.5, kept: in float32 they are not a no-op
        x = ((images.flatten(0, 1) - 0.5) + 0.5 - self.mean) / self.std
        feats = self.encoder(x)
        feats = feats.view(b, s, *feats.shape[1:])
        hf, wf = feats.shape[-2:]
        with torch.autocast(images.device.type, enabled=False):
            ego_T_cams = ego_T_cams.float()
            cam0_T_cams = rigid_inverse(ego_T_cams[:, :1]) @ ego_T_cams
            # geom.py scale_intrinsics: fx, fy, cx, cy scaled into a 4 x 4, nothing else kept
            K, sx, sy = pix_T_cams.float(), wf / float(w), hf / float(h)
            zero, one = torch.zeros_like(K[..., 0, 0]), torch.ones_like(K[..., 0, 0])
            featpix = torch.stack([K[..., 0, 0] * sx, zero, K[..., 0, 2] * sx, zero,
                                   zero, K[..., 1, 1] * sy, K[..., 1, 2] * sy, zero,
                                   zero, zero, one, zero, zero, zero, zero, one],
                                  -1).view(b, s, 4, 4)
            mem = unproject_mean(feats.float(), featpix, rigid_inverse(cam0_T_cams),
                                 self.xyz_cam0, (*cfg.grid.shape[:1], cfg.grid.z_bins,
                                                 cfg.grid.shape[1]))
        bev = fold_heights(mem.to(feats.dtype))
        if cfg.modality.uses_radar:
            want = len(RADAR_FEATURES) * cfg.grid.z_bins
            if points_bev is None or points_bev.shape[1] != want:
                got = None if points_bev is None else tuple(points_bev.shape)
                raise ValueError(f"modality 'cr' needs points_bev with {want} channels, "
                                 f"got {got}")
            bev = torch.cat([bev, points_bev.to(bev.dtype)], 1)
        x = self.decoder(self.compressor(bev))
        return {"seg": self.seg_head(x), "center": torch.sigmoid(self.center_head(x)),
                "offset": -self.offset_head(x)}

    def native_plane(self, ego_T_cams: torch.Tensor) -> torch.Tensor:
        """(B, 4, 4) ego_T_plane of the grid ``forward_native`` works on."""
        return camera_plane_T(ego_T_cams[:, self.cfg.ref_camera].float(),
                              self.cfg.scene_centroid)

    def forward(self, images: torch.Tensor, pix_T_cams: torch.Tensor, ego_T_cams: torch.Tensor,
                points_bev: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        out = self.forward_native(images, pix_T_cams, ego_T_cams, points_bev)
        dst = ego_plane_T(ego_T_cams.shape[0], ego_T_cams.device)
        return resample_outputs(out, self.cfg.grid, self.native_plane(ego_T_cams),
                                self.cfg.grid, dst)
