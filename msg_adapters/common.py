"""Message construction and stamps, for rclpy and rosbags messages alike.

Outgoing messages are built by a ``lookup`` callable that returns the message class for a
ROS type name such as ``"sensor_msgs/msg/PointCloud2"``: ``rclpy_lookup`` in the node and a
rosbags type store's ``types.__getitem__`` in the bag tools. Every field is given as a
keyword (rosbags' classes have no defaults); byte arrays go through ``byte_field``, which
gives rosbags the numpy array it requires and rclpy an ``array.array``.
"""

from __future__ import annotations

import array
import struct
from collections.abc import Callable
from typing import Any

import numpy as np

from msg_adapters.errors import MessageError
from msg_adapters.msg_types import T_HEADER, T_TIME

Lookup = Callable[[str], Any]


def rclpy_lookup(type_name: str):
    """Resolve ``pkg/msg/Name`` to the rclpy message class (imports the package lazily)."""
    import importlib

    pkg, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time (sec, nanosec) -> int nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


MAX_STAMP_NS = 2**31 * 1_000_000_000 - 1  # builtin_interfaces/Time.sec is an int32


def make_time(lookup: Lookup, stamp_ns: int):
    """int nanoseconds -> builtin_interfaces/Time; refuses what int32 seconds cannot hold."""
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)):
        raise MessageError(f"stamp must be integer nanoseconds, got {stamp_ns!r}")
    if not 0 <= stamp_ns <= MAX_STAMP_NS:
        raise MessageError(f"stamp {stamp_ns} ns is outside builtin_interfaces/Time's range "
                           f"[0, {MAX_STAMP_NS}] (int32 seconds)")
    return lookup(T_TIME)(sec=int(stamp_ns // 1_000_000_000),
                          nanosec=int(stamp_ns % 1_000_000_000))


def make_header(lookup: Lookup, stamp_ns: int, frame_id: str):
    return lookup(T_HEADER)(stamp=make_time(lookup, stamp_ns), frame_id=frame_id)


def byte_field(cls, values: np.ndarray, typecode: str = "B"):
    """A ``uint8[]`` (typecode ``"B"``) or ``int8[]`` (``"b"``) field's value for message class
    ``cls``: the contiguous numpy array for rosbags' classes, an ``array.array`` for rclpy's.
    rclpy's classes store these fields as ``array.array`` and, given a numpy array, copy it
    one element at a time, hundreds of times slower than from a buffer."""
    v = np.ascontiguousarray(values).reshape(-1)
    if not hasattr(cls, "get_fields_and_field_types"):  # rclpy's generated classes have it
        return v
    out = array.array(typecode)
    out.frombytes(v.view(np.uint8).data)
    return out


def as_bytes(data) -> memoryview:
    """A message's byte payload (bytes, array.array or numpy) as a flat memoryview, no copy."""
    if isinstance(data, np.ndarray):
        return memoryview(np.ascontiguousarray(data).view(np.uint8).reshape(-1))
    try:
        return memoryview(data).cast("B")
    except TypeError:
        return memoryview(bytes(data))


class LazyMessage:
    """A message kept serialised until something needs its fields (most sweeps between
    keyframes never are); ``load`` deserialises it once with ``deserialize(raw)``."""

    __slots__ = ("raw", "_deserialize", "_msg")

    def __init__(self, raw, deserialize: Callable[[Any], Any]) -> None:
        self.raw, self._deserialize, self._msg = raw, deserialize, None

    def load(self):
        if self._msg is None:
            self._msg = self._deserialize(self.raw)
        return self._msg


def loaded(msg):
    """``msg`` itself, or the message a LazyMessage holds."""
    return msg.load() if isinstance(msg, LazyMessage) else msg


def cdr_header_stamp(raw) -> int | None:
    """The header stamp (ns) of a serialised message whose first field is std_msgs/Header
    (every sensor message, Odometry, OccupancyGrid), read from its first bytes without
    deserialising it; None when the bytes are not little-endian CDR."""
    if len(raw) < 12 or raw[0] != 0 or raw[1] != 1:
        return None
    sec, nsec = struct.unpack_from("<iI", raw, 4)
    return sec * 1_000_000_000 + nsec


def odometry_pose(msg) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """nav_msgs/Odometry (or a LazyMessage of one) -> (translation, rotation (w, x, y, z)) of
    its pose, as PoseBuffer and nuScenes' ego_pose take them."""
    p = loaded(msg).pose.pose
    return ((p.position.x, p.position.y, p.position.z),
            (p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z))


def header_stamp_ns(msg) -> int | None:
    header = getattr(msg, "header", None)
    return None if header is None else stamp_to_ns(header.stamp)


def message_stamp_ns(msg) -> int:
    """The header stamp (ns) of a message or a LazyMessage, read from the serialised bytes
    where it can be (no deserialising); MessageError when there is none to read."""
    stamp = cdr_header_stamp(msg.raw) if isinstance(msg, LazyMessage) else None
    if stamp is None:
        try:
            stamp = header_stamp_ns(loaded(msg))
        except Exception as e:  # noqa: BLE001 - whatever the deserialiser raises
            raise MessageError(f"cannot deserialise: {e}") from None
    if stamp is None:
        raise MessageError("no header")
    return stamp
