"""`oebevseg render-sample`: one keyframe's six cameras beside its BEV target."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from oebevseg_core.data.nuscenes_dataset import NuScenesBevDataset
from oebevseg_core.util.files import write_png
from oebevseg_core.viz import cameras_picture, target_picture


def render_sample_picture(dataroot: Path, version: str, out: Path, split: str = "train",
                          index: int = 0) -> Path:
    out = Path(out)
    if out.suffix.lower() != ".png" or out.is_dir():
        raise ValueError(f"--out {out} must be a .png file name")
    ds = NuScenesBevDataset(dataroot, version, split, use_radar=False, use_lidar=False)
    if not 0 <= index < len(ds):
        raise ValueError(f"sample index {index} out of range: split {split} has {len(ds)}")
    sample = ds[index]
    cams = cameras_picture(sample.frame.images)
    bev = target_picture(sample.target, ds.grid)
    h = cams.shape[0]
    bev = cv2.resize(bev, (h, h), interpolation=cv2.INTER_NEAREST)
    return write_png(out, np.concatenate([cams, bev], axis=1))
