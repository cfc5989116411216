"""A converted bag's ground truth: /gt/vehicle_grid (cells by visibility level) and
/gt/objects (the vehicle boxes) back to what the metrics take, as the dataset gives it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bags.reading import BagError
from bags.scene_messages import GT_SCALE
from live_runtime.topics import GT_TOPIC
from msg_adapters.grid import GridInfo, occupancy_to_array
from msg_adapters.objects import detections_to_boxes
from oebevseg_core.data.targets import EgoBox, footprint_mask, make_target
from oebevseg_core.grid import BevGrid


def ground_truth(msg, grid: BevGrid, bag: Path) -> tuple[np.ndarray, np.ndarray]:
    """/gt/vehicle_grid -> (vehicle {0, 1}, visibility 0..4), both (Y, X), checked against the
    model's grid."""
    values, info = occupancy_to_array(msg)
    want = GridInfo.of(grid)
    if (info.width, info.height) != (want.width, want.height) or not np.allclose(
            (info.xmin, info.ymin, info.resolution), (want.xmin, want.ymin, want.resolution)):
        raise BagError(f"bag {bag}: its ground truth grid ({info.width}x{info.height} cells of "
                       f"{info.resolution} m from ({info.xmin}, {info.ymin})) is not the "
                       f"checkpoint's ({want.width}x{want.height} of {want.resolution} m from "
                       f"({want.xmin}, {want.ymin}))")
    v = values.astype(np.int16)
    if np.any((v < 0) | (v > 4 * GT_SCALE) | (v % GT_SCALE != 0)):
        raise BagError(f"bag {bag}: {GT_TOPIC} holds values other than 0, 25, 50, 75, 100 "
                       "(not written by oebevseg convert)")
    return (v > 0).astype(np.float32), (v // GT_SCALE).astype(np.int64)


def ground_truth_instances(msg, visibility: np.ndarray, grid: BevGrid
                           ) -> tuple[list[EgoBox], np.ndarray]:
    """/gt/objects (and /gt/vehicle_grid's visibility) -> the boxes with their visibility
    levels and the instance map, as the dataset's targets have them. ``make_target`` draws
    the boxes in increasing visibility, each over the ones before, so a box's own level is the
    lowest of its cells in the grid (a higher one is a more visible box over it); a box with
    no cell of its own left gets the lowest level over it, and 4 with no cell at all. The map
    is drawn from the boxes by the same rasterisation in the same order."""
    boxes = []
    for x, y, yaw, length, width, _ in detections_to_boxes(msg):
        box = EgoBox((x, y, 0.0), (width, length, 0.0), yaw, 4)
        cells = visibility[footprint_mask(grid, box)]
        cells = cells[cells > 0]
        level = int(cells.min()) if cells.size else 0
        boxes.append(EgoBox(box.center, box.size, yaw, level if level > 0 else 4))
    return boxes, make_target(grid, boxes).instance
