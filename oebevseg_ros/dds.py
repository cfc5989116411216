"""Fast DDS transport settings for large sensor data between processes on one host."""

from __future__ import annotations

import os
from pathlib import Path

from oebevseg_ros.package_files import package_file

PROFILE_NAME = "fastdds_large_data.xml"
_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
QOS_FROM_XML = "RMW_FASTRTPS_USE_QOS_FROM_XML"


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
        os.environ.setdefault(QOS_FROM_XML, "1")  # its memory policy, see the profile
    return profile


def transport_note() -> str | None:
    """A warning when Fast DDS runs with neither our profile nor transports of the user's:
    best-effort samples over 512 KiB (a LiDAR sweep) then do not fit the default shared
    memory segment and are lost over fragmented UDP, so no frame ever completes."""
    if os.environ.get(_ENV) or os.environ.get("FASTDDS_BUILTIN_TRANSPORTS"):
        return None
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") != "rmw_fastrtps_cpp":
        return None
    return (f"no Fast DDS profile: config/{PROFILE_NAME} is neither in the source tree nor in "
            "the installed share/oebevseg_ros, and FASTRTPS_DEFAULT_PROFILES_FILE is not set; "
            "LiDAR sweeps over 512 KiB will likely never arrive (set "
            "FASTRTPS_DEFAULT_PROFILES_FILE or FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA)")
