"""Status as diagnostic_msgs/DiagnosticArray: the node's 1 Hz health on /diagnostics, and
each frame's own status on ``~/output/frame_status``, stamped like its grid (whether the
frame was whole, why not, and its timings), so that a consumer can tie both to a frame."""

from __future__ import annotations

from msg_adapters.common import Lookup, make_header
from msg_adapters.msg_types import T_DIAGNOSTIC_ARRAY, T_DIAGNOSTIC_STATUS, T_KEY_VALUE

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels


def _level(cls, level: int):
    """DiagnosticStatus.level is a ``byte``: bytes of one for rclpy's classes, an int for
    rosbags'."""
    return bytes([level]) if hasattr(cls, "_fields_and_field_types") else int(level)


def diagnostic_array(lookup: Lookup, stamp_ns: int, name: str, level: int, message: str,
                     values: dict[str, str], hardware_id: str = "", frame_id: str = ""):
    """One DiagnosticStatus of ``values`` (key -> text) in a DiagnosticArray at ``stamp_ns``."""
    cls = lookup(T_DIAGNOSTIC_STATUS)
    kv = lookup(T_KEY_VALUE)
    status = cls(level=_level(cls, level), name=name, message=message,
                 hardware_id=hardware_id,
                 values=[kv(key=str(k), value=str(v)) for k, v in values.items()])
    return lookup(T_DIAGNOSTIC_ARRAY)(header=make_header(lookup, stamp_ns, frame_id),
                                      status=[status])


def status_values(msg) -> dict[str, str]:
    """A one-status DiagnosticArray's values back as key -> text."""
    return {kv.key: kv.value for kv in msg.status[0].values}
