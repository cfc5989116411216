"""What `oebevseg demo` reads back from its bags: the ground truth of the converted bags, the
outputs recorded from the live node, and the camera frames its pictures show."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from bags.ground_truth import ground_truth, ground_truth_instances
from bags.reading import checked_messages, open_bag
from bags.typestore import TYPESTORE
from live_runtime.topics import (
    DETECTIONS_OUT,
    GRID_OUT,
    GT_OBJECTS_TOPIC,
    GT_TOPIC,
    HEATMAP_OUT,
    image_topic,
)
from msg_adapters.common import header_stamp_ns
from msg_adapters.grid import image32_to_bev, occupancy_to_array
from msg_adapters.image import compressed_to_rgb
from msg_adapters.objects import detections_to_boxes
from oebevseg_core.types import CAMERA_ORDER


def read_ground_truth(bags: list[Path], grid
                      ) -> tuple[dict[int, tuple[str, np.ndarray, np.ndarray]],
                                 dict[int, tuple[list, np.ndarray]]]:
    """(keyframe stamp -> (bag, vehicle, visibility) from each bag's /gt/vehicle_grid,
    keyframe stamp -> (boxes, instance map) from its /gt/objects)."""
    out, objects, raw_objects = {}, {}, {}
    for bag in bags:
        reader = open_bag(bag, verify=False)
        with contextlib.closing(reader):
            conns = [c for c in reader.connections if c.topic in (GT_TOPIC, GT_OBJECTS_TOPIC)]
            for c, _, raw in checked_messages(reader, bag, connections=conns):
                msg = TYPESTORE.deserialize_cdr(raw, c.msgtype)
                if c.topic == GT_OBJECTS_TOPIC:
                    raw_objects[header_stamp_ns(msg)] = msg
                    continue
                vehicle, vis = ground_truth(msg, grid, bag)
                out[header_stamp_ns(msg)] = (str(bag), vehicle, vis)
    for stamp, msg in raw_objects.items():
        if stamp in out:
            objects[stamp] = ground_truth_instances(msg, out[stamp][2], grid)
    return out, objects


def read_live(live: Path) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray], dict,
                                    dict[int, list]]:
    """(stamp -> grid values, stamp -> heatmap, the last diagnostics' values, stamp -> the
    detections' boxes (x, y, yaw, length, width, score))."""
    grids, heat, diag, boxes = {}, {}, {}, {}
    reader = open_bag(live)
    with contextlib.closing(reader):
        for c, _, raw in checked_messages(reader, live):
            msg = TYPESTORE.deserialize_cdr(raw, c.msgtype)
            if c.topic == GRID_OUT:
                grids[header_stamp_ns(msg)] = occupancy_to_array(msg)[0]
            elif c.topic == HEATMAP_OUT:
                heat[header_stamp_ns(msg)] = image32_to_bev(msg)
            elif c.topic == DETECTIONS_OUT:
                boxes[header_stamp_ns(msg)] = detections_to_boxes(msg)
            elif c.topic == "/diagnostics" and msg.status:
                diag = {kv.key: kv.value for kv in msg.status[0].values}
    return grids, heat, diag, boxes


def same_boxes(a: list, vehicles: list, tol: float = 0.02) -> bool:
    """Recorded detections ``a`` against eval-bag's vehicles: the same boxes in order."""
    return len(a) == len(vehicles) and all(
        np.allclose(box, (v.x, v.y, v.yaw, v.length, v.width, v.score), atol=tol)
        for box, v in zip(a, vehicles))


def camera_images(bag: Path, stamp: int, slop_ns: int = 60_000_000) -> np.ndarray:
    """The six cameras nearest ``stamp`` in ``bag``, decoded (CAMERA_ORDER)."""
    best: dict[str, tuple[int, bytes]] = {}
    reader = open_bag(bag, verify=False)
    with contextlib.closing(reader):
        conns = [c for c in reader.connections if c.topic in
                 {image_topic(cam) for cam in CAMERA_ORDER}]
        for c, t, raw in checked_messages(reader, bag, connections=conns,
                                          start=stamp - slop_ns, stop=stamp + slop_ns + 1):
            if c.topic not in best or abs(t - stamp) < abs(best[c.topic][0] - stamp):
                best[c.topic] = (t, TYPESTORE.deserialize_cdr(raw, c.msgtype))
    return np.stack([compressed_to_rgb(best[image_topic(cam)][1]) for cam in CAMERA_ORDER])
