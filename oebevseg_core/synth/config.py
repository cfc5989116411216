"""Options of the synthetic nuScenes-format world."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SynthConfig:
    """Everything that shapes a generated dataset; the same config and seed give the same bytes."""

    scenes: int = 4
    samples_per_scene: int = 10
    seed: int = 0
    image_width: int = 1600
    image_height: int = 900
    version: str = "v1.0-mini"
    val_fraction: float = 0.25
    lidar_beams: int = 32
    lidar_azimuth_steps: int = 1084
    lidar_hz: float = 20.0
    camera_hz: float = 0.0  # 0: camera frames at keyframes only; 12: nuScenes' camera sweeps
    radar_hz: float = 13.0
    vehicles_per_lane: int = 6
    parked_per_side: int = 5
    pedestrians: int = 10
    jpeg_quality: int = 90
    write_masks: bool = False  # instance-id PNGs under synth_debug/ (for tests and pictures)
    workers: int = 0  # 0: one per core

    def __post_init__(self) -> None:
        checks = {
            "seed": 0 <= self.seed < 2**32,
            "scenes": self.scenes >= 1,
            "samples_per_scene": self.samples_per_scene >= 2,
            "image_width": 32 <= self.image_width <= 4096,
            "image_height": 32 <= self.image_height <= 4096,
            "val_fraction": 0.0 <= self.val_fraction < 1.0,
            "lidar_beams": 1 <= self.lidar_beams <= 128,
            "lidar_azimuth_steps": 16 <= self.lidar_azimuth_steps <= 8192,
            "lidar_hz": 2.0 <= self.lidar_hz <= 100.0,
            "camera_hz": self.camera_hz == 0.0 or 2.0 <= self.camera_hz <= 60.0,
            "radar_hz": 2.0 <= self.radar_hz <= 100.0,
            "vehicles_per_lane": 0 <= self.vehicles_per_lane <= 100,
            "parked_per_side": 0 <= self.parked_per_side <= 100,
            "pedestrians": 0 <= self.pedestrians <= 200,
            "jpeg_quality": 10 <= self.jpeg_quality <= 100,
            "workers": self.workers >= 0,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise ValueError("invalid synthetic-world option(s): " + ", ".join(
                f"{k}={getattr(self, k)!r}" for k in bad))
        if self.version not in ("v1.0-mini", "v1.0-trainval", "v1.0-test"):
            raise ValueError(f"version must be a nuScenes version name, got {self.version!r}")
