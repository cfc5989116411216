"""Sensor frames of the synthetic rig with smooth images, and the model's lifting with an
identity encoder: the oracles of the augmentation and reference-frame tests."""

import cv2
import numpy as np
import torch

from oebevseg_core.grid import BevGrid
from oebevseg_core.models.lifting import BilinearLifting
from oebevseg_core.rig import build_rig
from oebevseg_core.types import RADAR_COLUMNS, SensorFrame

IMG_HW = (450, 800)


def smooth_images(rng, n=6) -> np.ndarray:
    """Low-frequency colour fields: bilinear sampling a hair apart reads almost the same."""
    small = rng.integers(0, 256, size=(n, 9, 16, 3)).astype(np.uint8)
    return np.stack([cv2.resize(s, IMG_HW[::-1], interpolation=cv2.INTER_CUBIC) for s in small])


def sensor_frame(seed=0) -> SensorFrame:
    rng = np.random.default_rng(seed)
    rig = build_rig(IMG_HW[1], IMG_HW[0])[:6]
    lidar = np.concatenate([rng.uniform(-49, 49, (3000, 2)), rng.uniform(-4, 4, (3000, 1)),
                            rng.random((3000, 1))], axis=1).astype(np.float32)
    radar = rng.normal(size=(400, len(RADAR_COLUMNS))).astype(np.float32)
    radar[:, :2] = rng.uniform(-49, 49, (400, 2))
    radar[:, 2] = rng.uniform(-4, 4, 400)
    return SensorFrame(stamp_ns=0, images=smooth_images(rng),
                       intrinsics=np.stack([m.intrinsic for m in rig]),
                       ego_T_cams=np.stack([m.ego_T_sensor for m in rig]),
                       lidar=lidar, radar=radar)


def lift(prepared: dict, grid: BevGrid) -> torch.Tensor:
    """The model's lifting with the input images as the feature maps (an encoder that is
    the identity), so the oracle is exact up to float32 projection rounding."""
    feats = torch.from_numpy(prepared["images"])[None]
    K = torch.from_numpy(prepared["pix_T_cams"])[None]
    E = torch.from_numpy(prepared["ego_T_cams"])[None]
    return BilinearLifting(grid)(feats, K, E, tuple(feats.shape[-2:]))[0]
