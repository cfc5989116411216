"""The ROS 2 Jazzy type store of rosbags, as a message-class lookup for msg_adapters."""

from __future__ import annotations

from rosbags.typesys import Stores, get_typestore

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def lookup(type_name: str):
    """``"sensor_msgs/msg/PointCloud2"`` -> the rosbags message class."""
    return TYPESTORE.types[type_name]
