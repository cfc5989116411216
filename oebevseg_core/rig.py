"""A nuScenes-like sensor rig: mountings, fields of view and trigger offsets."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oebevseg_core.geometry import make_transform, matrix_to_quat, yaw_to_quat
from oebevseg_core.types import CAMERA_ORDER, LIDAR_CHANNEL, RADAR_CHANNELS

# channel: (x, y, z mounting in base_link, yaw in degrees, horizontal FOV in degrees)
_CAMERAS = {
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 70.0),
    "CAM_FRONT": ((1.70, 0.00, 1.51), 0.0, 70.0),
    "CAM_FRONT_RIGHT": ((1.52, -0.49, 1.51), -55.0, 70.0),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 70.0),
    "CAM_BACK": ((0.03, 0.00, 1.57), 180.0, 110.0),
    "CAM_BACK_RIGHT": ((1.04, -0.48, 1.56), -110.0, 70.0),
}
_LIDAR = ((0.94, 0.0, 1.84), -90.0)  # nuScenes LIDAR_TOP: x right, y forward
_RADARS = {
    "RADAR_FRONT": ((3.41, 0.00, 0.50), 0.0),
    "RADAR_FRONT_LEFT": ((2.42, 0.80, 0.78), 90.0),
    "RADAR_FRONT_RIGHT": ((2.42, -0.80, 0.77), -90.0),
    "RADAR_BACK_LEFT": ((-0.56, 0.63, 0.53), 175.0),
    "RADAR_BACK_RIGHT": ((-0.56, -0.62, 0.53), -175.0),
}
# The LiDAR spins once per 50 ms and each camera fires as the beam crosses its centre line.
LIDAR_SPIN_S = 0.05
# Velodyne HDL-32E elevation span.
LIDAR_ELEVATION_DEG = (-30.67, 10.67)
RADAR_FOV_DEG = 120.0
RADAR_RANGE_M = 100.0


@dataclass(frozen=True)
class SensorMount:
    channel: str
    modality: str  # camera | lidar | radar
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # (w, x, y, z) sensor -> base_link
    intrinsic: np.ndarray | None = None  # 3x3 for cameras
    trigger_offset_s: float = 0.0  # camera trigger time relative to the LiDAR keyframe

    @property
    def ego_T_sensor(self) -> np.ndarray:
        return make_transform(self.translation, self.rotation)


def optical_rotation(yaw: float) -> np.ndarray:
    """Rotation camera-optical -> base_link for a level camera looking along ``yaw``."""
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    return np.stack([right, down, forward], axis=1)


def camera_intrinsic(width: int, height: int, hfov_deg: float) -> np.ndarray:
    f = (width / 2.0) / np.tan(np.radians(hfov_deg) / 2.0)
    # Principal point at the image centre in OpenCV pixel coordinates (centre of pixel 0 is 0).
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def build_rig(width: int, height: int) -> list[SensorMount]:
    """All twelve sensors: six cameras (CAMERA_ORDER), LIDAR_TOP, five radars."""
    mounts = []
    for ch in CAMERA_ORDER:
        xyz, yaw_deg, fov = _CAMERAS[ch]
        q = matrix_to_quat(optical_rotation(np.radians(yaw_deg)))
        offset = ((-yaw_deg) % 360.0) / 360.0 * LIDAR_SPIN_S - LIDAR_SPIN_S / 2
        mounts.append(SensorMount(ch, "camera", xyz, tuple(q),
                                  camera_intrinsic(width, height, fov), trigger_offset_s=offset))
    xyz, yaw_deg = _LIDAR
    mounts.append(SensorMount(LIDAR_CHANNEL, "lidar", xyz,
                              tuple(yaw_to_quat(np.radians(yaw_deg)))))
    for ch in RADAR_CHANNELS:
        xyz, yaw_deg = _RADARS[ch]
        mounts.append(SensorMount(ch, "radar", xyz, tuple(yaw_to_quat(np.radians(yaw_deg)))))
    return mounts
