"""A bag's ground truth read back as the dataset has it: /gt/vehicle_grid and /gt/objects, as
`oebevseg convert` writes them, give the boxes' visibility levels and the instance map that
``make_target`` gives the dataset, for overlapping boxes too."""

import numpy as np

from bags.ground_truth import ground_truth, ground_truth_instances
from bags.scene_messages import gt_grid_message
from bags.typestore import TYPESTORE, lookup
from msg_adapters.msg_types import T_DETECTION3D_ARRAY, T_OCCUPANCY_GRID
from msg_adapters.objects import ground_truth_array
from oebevseg_core.data.targets import EgoBox, make_target
from oebevseg_core.grid import BevGrid

GRID = BevGrid()
STAMP = 1_533_000_000_000_000_000


def read_back(boxes):
    """The boxes through the bag's two messages (serialised as the bag holds them) and back."""
    grid_msg = TYPESTORE.deserialize_cdr(TYPESTORE.serialize_cdr(
        gt_grid_message(make_target(GRID, boxes), GRID, STAMP), T_OCCUPANCY_GRID),
        T_OCCUPANCY_GRID)
    objects = TYPESTORE.deserialize_cdr(TYPESTORE.serialize_cdr(
        ground_truth_array(lookup, boxes, STAMP), T_DETECTION3D_ARRAY), T_DETECTION3D_ARRAY)
    _, visibility = ground_truth(grid_msg, GRID, "bag")
    return ground_truth_instances(objects, visibility, GRID)


def test_overlapping_boxes_keep_their_levels_and_the_dataset_s_instance_map():
    """A barely visible car (level 1) half under a visible one (3), and two cars of equal
    level overlapping: make_target draws in increasing visibility, later over earlier, so a
    box's own level is the lowest of its cells (the highest belongs to whatever covers it),
    and the equal pair keeps its order."""
    boxes = [EgoBox((10.0, 5.0, 0.8), (1.9, 4.6, 1.6), 0.0, 3),
             EgoBox((12.0, 5.5, 0.8), (1.9, 4.6, 1.6), 0.3, 1),  # partly under the first
             EgoBox((-8.0, -3.0, 0.8), (2.0, 5.0, 1.6), 0.0, 4),
             EgoBox((-6.5, -3.2, 0.8), (2.0, 5.0, 1.6), 0.2, 4),  # overlaps the third
             EgoBox((30.0, 0.0, 0.8), (1.9, 4.6, 1.6), 0.0, 2)]
    want = make_target(GRID, boxes)
    got, instance = read_back(boxes)
    assert [b.visibility for b in got] == [3, 1, 4, 4, 2]
    np.testing.assert_array_equal(instance, want.instance)
    # Both overlaps are real: the level-1 box (drawn first, id 1) lost cells to the level-3
    # one, and the first of the equal pair (id 4) to the second (id 5).
    for i, own_id in ((1, 1), (2, 4)):
        alone = (make_target(GRID, boxes[i:i + 1]).instance == 1).sum()
        assert 0 < (want.instance == own_id).sum() < alone, i
    assert len(np.unique(want.instance)) == 6
