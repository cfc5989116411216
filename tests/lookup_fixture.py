"""The ``lookup`` fixture: messages built with rclpy's classes and with rosbags' alike."""

import pytest
from rosbags.typesys import Stores, get_typestore

from msg_adapters.common import rclpy_lookup

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def rosbags_lookup(name):
    return TYPESTORE.types[name]


@pytest.fixture(params=["rclpy", "rosbags"])
def lookup(request):
    """Build messages with rclpy's classes and with rosbags' classes: adapters serve both."""
    return rclpy_lookup if request.param == "rclpy" else rosbags_lookup
