"""The one preprocessing path: SensorFrame -> model inputs (training, evaluation, node)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from oebevseg_core.geometry import crop_intrinsics, scale_intrinsics
from oebevseg_core.images import REDUCTIONS, decode_rgb
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.rasterize import rasterize_lidar, rasterize_radar
from oebevseg_core.types import SensorFrame


@dataclass(frozen=True)
class ResizeCrop:
    """Where the resize/crop lands: ``zoom`` >= 1 scales beyond the smallest cover; the crop
    window sits at ``x_frac`` of the horizontal and ``y_frac`` of the vertical slack. The
    default (1, 0.5, 1) is evaluation's: centred horizontally, the top (sky) rows cut.
    Training's jitter draws these per sample (``oebevseg_core.engine.data``)."""

    zoom: float = 1.0
    x_frac: float = 0.5
    y_frac: float = 1.0

    def __post_init__(self) -> None:
        if not (self.zoom >= 1.0 and 0.0 <= self.x_frac <= 1.0 and 0.0 <= self.y_frac <= 1.0):
            raise ValueError(f"ResizeCrop needs zoom >= 1 and fractions in [0, 1], got {self}")


def resize_crop_plan(in_hw: tuple[int, int], out_hw: tuple[int, int],
                     aug: ResizeCrop = ResizeCrop()):
    """Scale so the output is covered (times ``aug.zoom``), then crop where ``aug`` says.
    Returns (scale, resized (h, w), crop (x0, y0))."""
    (h, w), (oh, ow) = in_hw, out_hw
    s = max(ow / w, oh / h) * aug.zoom
    rh, rw = max(int(round(h * s)), oh), max(int(round(w * s)), ow)
    return s, (rh, rw), (int(aug.x_frac * (rw - ow)), int(aug.y_frac * (rh - oh)))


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


def prepare_frame(frame: SensorFrame, cfg: ModelConfig, aug: ResizeCrop = ResizeCrop()
                  ) -> dict[str, np.ndarray]:
    """Resize/crop the six images to ``cfg.image_hw`` (intrinsics follow), rasterise points.

    Returns float32 arrays: images (6, 3, H, W) in [0, 1], pix_T_cams (6, 3, 3), ego_T_cams
    (6, 4, 4) and, for radar/LiDAR modalities, points_bev (P, Y, X).
    """
    oh, ow = cfg.image_hw
    s, (rh, rw), (x0, y0) = resize_crop_plan(frame.image_hw, (oh, ow), aug)
    sx, sy = rw / frame.image_hw[1], rh / frame.image_hw[0]
    images = np.empty((len(frame.images), 3, oh, ow), dtype=np.float32)
    for i, im in enumerate(frame.images):
        r = cv2.resize(im, (rw, rh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        images[i] = r[y0:y0 + oh, x0:x0 + ow].transpose(2, 0, 1) / np.float32(255.0)
    K = crop_intrinsics(scale_intrinsics(frame.intrinsics, sx, sy), x0, y0)
    out = {"images": images, "pix_T_cams": K.astype(np.float32),
           "ego_T_cams": frame.ego_T_cams.astype(np.float32)}
    if cfg.modality.uses_radar:
        out["points_bev"] = rasterize_radar(cfg.grid, frame.radar)
    elif cfg.modality.uses_lidar:
        out["points_bev"] = rasterize_lidar(cfg.grid, frame.lidar)
    return out


def collate(prepared: list[dict[str, np.ndarray]], device: str | torch.device = "cpu"
            ) -> dict[str, torch.Tensor]:
    """Stack prepared frames into a batch of tensors on ``device``."""
    keys = prepared[0].keys()
    return {k: torch.from_numpy(np.stack([p[k] for p in prepared])).to(device) for k in keys}
