"""Fast DDS transport settings for large sensor data between processes on one host."""

from __future__ import annotations

import os
from pathlib import Path

from oebevseg_ros.package_files import package_file

PROFILE_NAME = "fastdds_large_data.xml"
_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"


def large_data_profile() -> Path | None:
    """Our Fast DDS profile."""
    return package_file(f"config/{PROFILE_NAME}")


def use_large_data_transport() -> Path | None:
    """Point Fast DDS at the large-data profile unless the user configured transports.

    Must run before rclpy.init(). Returns the profile used, or None if left alone.
    """
    if os.environ.get(_ENV) or os.environ.get("FASTDDS_BUILTIN_TRANSPORTS"):
        return None
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        return None
    profile = large_data_profile()
    if profile is not None:
        os.environ[_ENV] = str(profile)
    return profile
