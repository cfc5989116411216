"""Example network inputs on the nominal rig (``oebevseg_core.rig``) at a config's input size:
for smoke tests, benchmarks and the model's warm-up forward alike."""

from __future__ import annotations

import numpy as np
import torch

from oebevseg_core.models.config import ModelConfig
from oebevseg_core.rig import build_rig


def rig_arrays(cfg: ModelConfig, cams: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """(pix_T_cams (cams, 3, 3), ego_T_cams (cams, 4, 4)), float32, of the nominal rig's
    first ``cams`` cameras at ``cfg.image_hw``."""
    h, w = cfg.image_hw
    mounts = build_rig(w, h)[:cams]
    return (np.stack([m.intrinsic for m in mounts]).astype(np.float32),
            np.stack([m.ego_T_sensor for m in mounts]).astype(np.float32))


def blank_frame(cfg: ModelConfig) -> dict[str, np.ndarray]:
    """A prepared frame (``prepare_frame``'s arrays) of grey images and no points."""
    h, w = cfg.image_hw
    K, E = rig_arrays(cfg)
    frame = {"images": np.full((len(K), 3, h, w), 0.5, dtype=np.float32),
             "pix_T_cams": K, "ego_T_cams": E}
    if cfg.point_channels:
        frame["points_bev"] = np.zeros((cfg.point_channels, *cfg.grid.shape), np.float32)
    return frame


def random_inputs(cfg: ModelConfig, batch: int = 1, seed: int = 0, cams: int = 6,
                  point_density: float = 0.02):
    """The network's positional inputs (images (B, S, 3, H, W) in [0, 1), pix_T_cams (B, S, 3,
    3), ego_T_cams (B, S, 4, 4), points_bev (B, C, Y, X) or None), reproducible by ``seed``;
    ``point_density`` of the BEV point cells are 1."""
    g = torch.Generator().manual_seed(seed)
    h, w = cfg.image_hw
    K, E = (torch.from_numpy(a)[None].repeat(batch, *([1] * a.ndim))
            for a in rig_arrays(cfg, cams))
    pts = None
    if cfg.point_channels:
        pts = (torch.rand(batch, cfg.point_channels, *cfg.grid.shape, generator=g)
               > 1.0 - point_density).float()
    return torch.rand(batch, cams, 3, h, w, generator=g), K, E, pts
