"""Vehicles <-> visualization_msgs/MarkerArray and vision_msgs/Detection3DArray.

Both are in the grid's frame and stamp. A vehicle is a box on the ground: centre (x, y) at
half the assumed height above base_link's z = 0 (a BEV grid says nothing of height),
heading yaw about z, size (length, width, VEHICLE_HEIGHT_M).

MarkerArray: a DELETEALL marker first (the previous frame's boxes go, however many there
were), then one CUBE per vehicle in namespace ``vehicles`` with ids 0, 1, ... in the order
given (strongest first), so RViz and Foxglove draw them with no plugin; each box lives
MARKER_LIFETIME_S, so the boxes of a node that stopped go from the view. Detection3DArray:
one Detection3D per vehicle, one hypothesis (class_id ``vehicle``, the vehicle's score, its
pose), the box, and an empty id: each frame's vehicles are grouped afresh, with no tracking
across frames, so no id would mean the same vehicle twice.
"""

from __future__ import annotations

import math

import numpy as np

from msg_adapters.common import Lookup, byte_field, make_header
from msg_adapters.errors import MessageError
from msg_adapters.msg_types import (
    T_BOUNDING_BOX3D,
    T_COLOR,
    T_COMPRESSED_IMAGE,
    T_DETECTION3D,
    T_DETECTION3D_ARRAY,
    T_DURATION,
    T_MARKER,
    T_MARKER_ARRAY,
    T_MESH_FILE,
    T_OBJECT_HYPOTHESIS,
    T_OBJECT_HYPOTHESIS_WITH_POSE,
    T_POINT,
    T_POSE,
    T_POSE_WITH_COVARIANCE,
    T_QUATERNION,
    T_VECTOR3,
)
from oebevseg_core.instances import Vehicle

VEHICLE_HEIGHT_M = 1.6
CLASS_ID = "vehicle"
NAMESPACE = "vehicles"
ADD, DELETEALL, CUBE = 0, 3, 1
COLOUR = (1.0, 0.55, 0.0, 0.6)  # orange, see-through
# Three keyframe periods at nuScenes' 2 Hz (ours: long enough that a late frame does not
# blink, short enough that a dead node's boxes leave); a DELETEALL clears them sooner.
MARKER_LIFETIME_S = 1.5


def _pose(lookup: Lookup, v: Vehicle, z: float = VEHICLE_HEIGHT_M / 2):
    return lookup(T_POSE)(
        position=lookup(T_POINT)(x=float(v.x), y=float(v.y), z=float(z)),
        orientation=lookup(T_QUATERNION)(
            x=0.0, y=0.0, z=math.sin(v.yaw / 2), w=math.cos(v.yaw / 2)))


def _size(lookup: Lookup, v: Vehicle, height: float = VEHICLE_HEIGHT_M):
    return lookup(T_VECTOR3)(x=float(v.length), y=float(v.width), z=float(height))


def _marker(lookup: Lookup, header, marker_id: int, action: int, v: Vehicle | None):
    cls = lookup(T_MARKER)
    image = lookup(T_COMPRESSED_IMAGE)
    mesh = lookup(T_MESH_FILE)
    blank = Vehicle(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, (0, 0))
    empty = np.zeros(0, dtype=np.uint8)
    return cls(
        header=header, ns=NAMESPACE, id=int(marker_id), type=CUBE, action=action,
        pose=_pose(lookup, v or blank),
        scale=_size(lookup, v) if v else lookup(T_VECTOR3)(x=0.0, y=0.0, z=0.0),
        color=lookup(T_COLOR)(r=COLOUR[0], g=COLOUR[1], b=COLOUR[2], a=COLOUR[3]),
        lifetime=lookup(T_DURATION)(
            sec=int(MARKER_LIFETIME_S), nanosec=int(round(MARKER_LIFETIME_S % 1 * 1e9))),
        frame_locked=False, points=[], colors=[], texture_resource="",
        texture=image(header=header, format="", data=byte_field(image, empty)),
        uv_coordinates=[], text="",
        mesh_resource="", mesh_file=mesh(filename="", data=byte_field(mesh, empty)),
        mesh_use_embedded_materials=False)


def marker_array(lookup: Lookup, vehicles: list[Vehicle], stamp_ns: int,
                 frame_id: str = "base_link"):
    """Vehicles -> MarkerArray: DELETEALL, then one CUBE per vehicle (ids 0, 1, ...)."""
    header = make_header(lookup, stamp_ns, frame_id)
    markers = [_marker(lookup, header, 0, DELETEALL, None)]
    markers += [_marker(lookup, header, i, ADD, v) for i, v in enumerate(vehicles)]
    return lookup(T_MARKER_ARRAY)(markers=markers)


def detection_array(lookup: Lookup, vehicles: list[Vehicle], stamp_ns: int,
                    frame_id: str = "base_link",
                    heights: list[tuple[float, float]] | None = None):
    """Vehicles -> Detection3DArray (class_id ``vehicle``, score, pose with yaw, size);
    ``heights`` gives each box's (centre z, height) where known (ground truth), else the
    assumed ones."""
    header = make_header(lookup, stamp_ns, frame_id)
    cov = np.zeros(36, dtype=np.float64)
    dets = []
    zh = heights or [(VEHICLE_HEIGHT_M / 2, VEHICLE_HEIGHT_M)] * len(vehicles)
    for v, (z, height) in zip(vehicles, zh):
        pose = _pose(lookup, v, z)
        hyp = lookup(T_OBJECT_HYPOTHESIS_WITH_POSE)(
            hypothesis=lookup(T_OBJECT_HYPOTHESIS)(class_id=CLASS_ID, score=float(v.score)),
            pose=lookup(T_POSE_WITH_COVARIANCE)(pose=pose, covariance=cov))
        box = lookup(T_BOUNDING_BOX3D)(center=pose, size=_size(lookup, v, height))
        dets.append(lookup(T_DETECTION3D)(header=header, results=[hyp], bbox=box, id=""))
    return lookup(T_DETECTION3D_ARRAY)(header=header, detections=dets)


def detections_to_boxes(msg) -> list[tuple[float, float, float, float, float, float]]:
    """Detection3DArray -> (x, y, yaw, length, width, score) per detection; the yaw from the
    box's quaternion (about z). MessageError for a box that is not upright."""
    out = []
    for d in msg.detections:
        q = d.bbox.center.orientation
        if abs(q.x) > 1e-6 or abs(q.y) > 1e-6:
            raise MessageError("a detection's box is tilted; only boxes turned about z are "
                               "read")
        yaw = 2.0 * math.atan2(q.z, q.w)
        score = float(d.results[0].hypothesis.score) if len(d.results) else float("nan")
        out.append((float(d.bbox.center.position.x), float(d.bbox.center.position.y),
                    (yaw + math.pi / 2) % math.pi - math.pi / 2, float(d.bbox.size.x),
                    float(d.bbox.size.y), score))
    return out


def ground_truth_array(lookup: Lookup, boxes, stamp_ns: int, frame_id: str = "base_link"):
    """/gt/objects: the keyframe's vehicle boxes (``EgoBox``) as a Detection3DArray, score 1,
    their own centre height and height."""
    cars = [Vehicle(float(b.center[0]), float(b.center[1]), float(b.yaw), float(b.size[1]),
                    float(b.size[0]), 1.0, 0, (0, 0)) for b in boxes]
    return detection_array(lookup, cars, stamp_ns, frame_id,
                           heights=[(float(b.center[2]), float(b.size[2])) for b in boxes])
