"""The one preprocessing path: SensorFrame -> model inputs (training, evaluation, node).

NumPy and OpenCV up to the batch: only ``collate`` needs PyTorch, and imports it, so the
bag tools that decode frames (``convert``) start without it."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from oebevseg_core.geometry import crop_intrinsics, flip_intrinsics, scale_intrinsics
from oebevseg_core.images import REDUCTIONS, decode_rgb
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.rasterize import rasterize_lidar, rasterize_radar
from oebevseg_core.types import SensorFrame

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class ResizeCrop:
    """Where one camera's resize/crop lands. ``zoom`` scales the smallest cover of the output
    (below 1 the image no longer covers it, and the rest is black); the crop window sits at
    ``x_frac`` of the horizontal and ``y_frac`` of the vertical slack, moved by (``dx``,
    ``dy``) output pixels; ``flip`` mirrors the cropped image left to right. The default
    (1, 0.5, 1) is evaluation's: centred horizontally, the top (sky) rows cut. Training's
    jitter draws these per camera (``oebevseg_core.engine.augment``)."""

    zoom: float = 1.0
    x_frac: float = 0.5
    y_frac: float = 1.0
    dx: int = 0
    dy: int = 0
    flip: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.zoom) and self.zoom > 0
                and 0.0 <= self.x_frac <= 1.0 and 0.0 <= self.y_frac <= 1.0):
            raise ValueError(f"ResizeCrop needs a finite zoom > 0 and fractions in [0, 1], "
                             f"got {self}")


def resize_crop_plan(in_hw: tuple[int, int], out_hw: tuple[int, int],
                     aug: ResizeCrop = ResizeCrop()):
    """Scale so the output is covered (times ``aug.zoom``), then crop where ``aug`` says.
    Returns (scale, resized (h, w), crop (x0, y0)); x0 or y0 is negative, or the window
    reaches past the resized image, where a zoom below 1 or an offset leaves black."""
    (h, w), (oh, ow) = in_hw, out_hw
    s = max(ow / w, oh / h) * aug.zoom
    rh, rw = int(round(h * s)), int(round(w * s))
    if aug.zoom >= 1.0:  # rounding never uncovers the output
        rh, rw = max(rh, oh), max(rw, ow)
    x0 = math.floor(aug.x_frac * (rw - ow)) + aug.dx
    y0 = math.floor(aug.y_frac * (rh - oh)) + aug.dy
    return s, (rh, rw), (x0, y0)


def _window(img: np.ndarray, x0: int, y0: int, oh: int, ow: int) -> np.ndarray:
    """The (oh, ow) window of ``img`` whose top-left pixel is (x0, y0); zeros outside it."""
    rh, rw = img.shape[:2]
    if x0 >= 0 and y0 >= 0 and x0 + ow <= rw and y0 + oh <= rh:
        return img[y0:y0 + oh, x0:x0 + ow]
    out = np.zeros((oh, ow, *img.shape[2:]), dtype=img.dtype)
    xa, xb, ya, yb = max(x0, 0), min(x0 + ow, rw), max(y0, 0), min(y0 + oh, rh)
    if xa < xb and ya < yb:
        out[ya - y0:yb - y0, xa - x0:xb - x0] = img[ya:yb, xa:xb]
    return out


def decode_reduction(in_hw: tuple[int, int], out_hw: tuple[int, int] | None,
                     zoom_max: float = 1.0) -> int:
    """The largest JPEG decoding reduction (1, 2, 4, 8) after which an ``in_hw`` image still
    covers what ``resize_crop_plan`` makes of it for ``out_hw`` at zoom up to ``zoom_max``
    (so the reduction only replaces part of the downscale that follows). None: 1."""
    if out_hw is None:
        return 1
    s = max(out_hw[1] / in_hw[1], out_hw[0] / in_hw[0]) * zoom_max
    return max(f for f in REDUCTIONS if f * s <= 1.0 or f == 1)


def decode_camera(data: bytes, pix_T_cam: np.ndarray, in_hw: tuple[int, int],
                  out_hw: tuple[int, int] | None, zoom_max: float = 1.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """One camera's JPEG/PNG -> (RGB image, its intrinsics), decoded at the reduction
    ``decode_reduction`` allows: the one decoding step of the dataset, eval-bag and the node.
    ``in_hw`` is the size the calibration says; a different decoded size raises ValueError."""
    f = decode_reduction(in_hw, out_hw, zoom_max)
    rgb = decode_rgb(data, f)
    # libjpeg rounds a reduced size up, OpenCV's resize for other formats down.
    if any(not (n // f <= got <= -(-n // f)) for n, got in zip(in_hw, rgb.shape[:2])):
        raise ValueError(f"image is {rgb.shape[1] * f}x{rgb.shape[0] * f} but its calibration "
                         f"says {in_hw[1]}x{in_hw[0]}")
    K = np.asarray(pix_T_cam, dtype=np.float64)
    return rgb, (K if f == 1 else scale_intrinsics(K, 1.0 / f, 1.0 / f))


def prepare_frame(frame: SensorFrame, cfg: ModelConfig,
                  aug: ResizeCrop | Sequence[ResizeCrop] = ResizeCrop()
                  ) -> dict[str, np.ndarray]:
    """Resize/crop the six images to ``cfg.image_hw`` (intrinsics follow), rasterise points.
    ``aug`` is one placement for every camera or one per camera.

    Returns float32 arrays: images (6, 3, H, W) in [0, 1], pix_T_cams (6, 3, 3), ego_T_cams
    (6, 4, 4) and, for radar/LiDAR modalities, points_bev (P, Y, X).
    """
    if cfg.arch == "simplebev":
        return _prepare_simplebev(frame, cfg, aug)
    oh, ow = cfg.image_hw
    n = len(frame.images)
    augs = [aug] * n if isinstance(aug, ResizeCrop) else list(aug)
    if len(augs) != n:
        raise ValueError(f"prepare_frame: {len(augs)} placements for {n} cameras")
    images = np.empty((n, 3, oh, ow), dtype=np.float32)
    K = np.empty((n, 3, 3), dtype=np.float64)
    for i, (im, a) in enumerate(zip(frame.images, augs)):
        s, (rh, rw), (x0, y0) = resize_crop_plan(frame.image_hw, (oh, ow), a)
        r = cv2.resize(im, (rw, rh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        win = _window(r, x0, y0, oh, ow)
        Ki = crop_intrinsics(scale_intrinsics(frame.intrinsics[i], rw / frame.image_hw[1],
                                              rh / frame.image_hw[0]), x0, y0)
        if a.flip:
            win, Ki = win[:, ::-1], flip_intrinsics(Ki, ow)
        images[i] = win.transpose(2, 0, 1) / np.float32(255.0)
        K[i] = Ki
    out = {"images": images, "pix_T_cams": K.astype(np.float32),
           "ego_T_cams": frame.ego_T_cams.astype(np.float32)}
    if cfg.modality.uses_radar:
        out["points_bev"] = rasterize_radar(cfg.grid, frame.radar)
    elif cfg.modality.uses_lidar:
        out["points_bev"] = rasterize_lidar(cfg.grid, frame.lidar)
    return out


def _prepare_simplebev(frame: SensorFrame, cfg: ModelConfig,
                       aug: ResizeCrop | Sequence[ResizeCrop]) -> dict[str, np.ndarray]:
    """``prepare_frame`` for the imported SimpleBEV models: its evaluation's preprocessing
    (``oebevseg_core.simplebev_inputs``), radar voxels on the reference camera's grid."""
    from oebevseg_core.simplebev_inputs import resize_nearest, scaled_intrinsics, voxelize_radar

    if not (isinstance(aug, ResizeCrop) and aug == ResizeCrop()):
        raise ValueError("the SimpleBEV presets run SimpleBEV's evaluation preprocessing "
                         "only (no augmentation: they are imported, not trained here)")
    oh, ow = cfg.image_hw
    images = np.stack([resize_nearest(im, (oh, ow)).transpose(2, 0, 1) for im in frame.images])
    K = np.stack([scaled_intrinsics(k, frame.image_hw, (oh, ow)) for k in frame.intrinsics])
    out = {"images": images.astype(np.float32) / np.float32(255.0),
           "pix_T_cams": K.astype(np.float32), "ego_T_cams": frame.ego_T_cams.astype(np.float32)}
    if cfg.modality.uses_radar:
        ref_T_ego = np.linalg.inv(frame.ego_T_cams[cfg.ref_camera].astype(np.float64))
        out["points_bev"] = voxelize_radar(cfg.grid, cfg.scene_centroid, frame.radar, ref_T_ego)
    return out


def collate(prepared: list[dict[str, np.ndarray]], device: str | torch.device = "cpu"
            ) -> dict[str, torch.Tensor]:
    """Stack prepared frames (or training samples) into a batch of tensors on ``device``: the
    one collate, of the training and evaluation loaders and of ``engine.batch.predict``."""
    import torch

    keys = prepared[0].keys()
    return {k: torch.from_numpy(np.stack([p[k] for p in prepared])).to(device) for k in keys}
