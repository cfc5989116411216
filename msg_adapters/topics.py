"""The topic names the converter writes and the node and eval-bag consume by default
(ARCHITECTURE.md's topic table)."""

from __future__ import annotations

from oebevseg_core.types import RADAR_CHANNELS

GT_TOPIC = "/gt/vehicle_grid"
ODOM_TOPIC = "/odom"
LIDAR_TOPIC = "/LIDAR_TOP"
GRID_OUT = "/bev/vehicle_grid"
HEATMAP_OUT = "/bev/center_heatmap"


def image_topic(cam: str) -> str:
    return f"/{cam}/image_rect_compressed"


def info_topic(cam: str) -> str:
    return f"/{cam}/camera_info"


def radar_topic(channel: str) -> str:
    return f"/{channel}"


RADAR_TOPICS = tuple(radar_topic(ch) for ch in RADAR_CHANNELS)
