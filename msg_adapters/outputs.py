"""One frame's outputs as messages, the same for the live node and eval-bag's output bag:
the vehicle grid, the centre heatmap, the vehicles as markers and detections, and the
frame's status. Keyed by output (``OUTPUTS``); each caller publishes or writes them under
its topics (``live_runtime.topics``: ``~/output/<name>``)."""

from __future__ import annotations

from msg_adapters.common import Lookup
from msg_adapters.grid import GridInfo, bev_to_image32, occupancy_grid, probability_to_occupancy
from msg_adapters.msg_types import (
    T_DETECTION3D_ARRAY,
    T_DIAGNOSTIC_ARRAY,
    T_IMAGE,
    T_MARKER_ARRAY,
    T_OCCUPANCY_GRID,
)
from msg_adapters.objects import detection_array, marker_array
from msg_adapters.status import OK, WARN, diagnostic_array

# output -> message type, in publishing order
OUTPUTS = {"vehicle_grid": T_OCCUPANCY_GRID,
           "center_heatmap": T_IMAGE,
           "objects": T_MARKER_ARRAY, "detections": T_DETECTION3D_ARRAY,
           "frame_status": T_DIAGNOSTIC_ARRAY}


def frame_status(lookup: Lookup, stamp_ns: int, frame_id: str, who: str,
                 degraded: list[str], values: dict[str, str]):
    """A frame's status (``live_runtime.records.frame_quality``): OK "whole", or WARN
    "degraded: <why>", with its values, stamped as the frame's grid."""
    return diagnostic_array(lookup, stamp_ns, f"oebevseg frame: {who}",
                            WARN if degraded else OK,
                            "degraded: " + "; ".join(degraded) if degraded else "whole",
                            values, frame_id=frame_id)


def output_messages(lookup: Lookup, prediction, vehicles, stamp_ns: int, grid, frame_id: str,
                    status, skip: frozenset[str] = frozenset()) -> dict[str, object]:
    """The messages of one frame's outputs (``OUTPUTS`` but those in ``skip``):
    ``prediction`` a BevPrediction, ``vehicles`` its grouped Vehicles, ``grid`` its BevGrid,
    ``status`` its ``frame_status`` message."""
    info = GridInfo.of(grid)
    make = {
        "vehicle_grid": lambda: occupancy_grid(
            lookup, probability_to_occupancy(prediction.vehicle_prob), info, stamp_ns,
            frame_id),
        "center_heatmap": lambda: bev_to_image32(lookup, prediction.center, stamp_ns,
                                                 frame_id),
        "objects": lambda: marker_array(lookup, vehicles, stamp_ns, frame_id),
        "detections": lambda: detection_array(lookup, vehicles, stamp_ns, frame_id),
        "frame_status": lambda: status,
    }
    return {name: make[name]() for name in OUTPUTS if name not in skip}
