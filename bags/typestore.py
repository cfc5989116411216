"""The ROS 2 Jazzy type store of rosbags, as a message-class lookup for msg_adapters, with
the vision_msgs 3-D detections it lacks added from their .msg definitions."""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

# Interface packages the Jazzy store lacks -> the messages of theirs the project writes.
EXTRA = {"vision_msgs": ("ObjectHypothesis", "ObjectHypothesisWithPose", "BoundingBox3D",
                         "Detection3D", "Detection3DArray")}
_SOURCE = Path(__file__).resolve().parents[1] / "interfaces"


def _definitions(package: str) -> Path:
    """The package's msg directory: installed (a ROS install's, or the one the set-up step
    built into this environment), else the source tree's."""
    prefixes = [Path(sys.prefix)] + [Path(p) for p in
                                     os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)
                                     if p]
    for prefix in prefixes:
        d = prefix / "share" / package / "msg"
        if all((d / f"{m}.msg").is_file() for m in EXTRA[package]):
            return d
    return _SOURCE / package / "msg"


def _typestore():
    store = get_typestore(Stores.ROS2_JAZZY)
    for package, names in EXTRA.items():
        d = _definitions(package)
        types = {}
        with warnings.catch_warnings():  # the .msg parser's own imports warn on Python 3.11
            warnings.simplefilter("ignore", DeprecationWarning)
            for name in names:
                types |= get_types_from_msg((d / f"{name}.msg").read_text(),
                                            f"{package}/msg/{name}")
        store.register(types)
    return store


TYPESTORE = _typestore()


def lookup(type_name: str):
    """``"sensor_msgs/msg/PointCloud2"`` -> the rosbags message class."""
    return TYPESTORE.types[type_name]
