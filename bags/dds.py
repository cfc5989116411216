"""Fast DDS transport settings for large sensor data between processes on one host."""

from __future__ import annotations

import os
from pathlib import Path

PROFILE_NAME = "fastdds_large_data.xml"
_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"


def package_file(relpath: str) -> Path | None:
    """A file the package ships (``config/...``): from the source tree, else the installed
    package's share directory; None when neither has it."""
    here = Path(__file__).resolve().parents[1] / relpath
    if here.is_file():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        p = Path(get_package_share_directory("oebevseg_ros")) / relpath
        return p if p.is_file() else None
    except Exception:  # noqa: BLE001 - no ament index (pip-only install)
        return None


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
