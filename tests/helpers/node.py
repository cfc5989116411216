"""The node's published grids and vehicles held to eval-bag's on the same bag: shared by the
node's tests in the source tree and from a colcon install."""

from __future__ import annotations

import numpy as np
import pytest

from msg_adapters.common import stamp_to_ns
from msg_adapters.grid import occupancy_to_array, probability_to_occupancy
from msg_adapters.objects import detections_to_boxes


def assert_grids_are_eval_bags(grids, result, grid) -> None:
    """Every keyframe eval-bag scored (``result``: kept predictions) was published once,
    stamped with its reference stamp, in base_link on ``grid`` (a BevGrid), cell for cell."""
    want = {stamp: pred for (_, stamp), pred in result.predictions.items()}
    by_stamp = {stamp_to_ns(g.header.stamp): g for g in grids}
    assert set(by_stamp) == set(want)
    for stamp, msg in by_stamp.items():
        values, info = occupancy_to_array(msg)
        assert msg.header.frame_id == "base_link"
        assert (info.xmin, info.ymin, info.resolution, info.width, info.height) == (
            grid.xmin, grid.ymin, grid.resolution, grid.nx, grid.ny)
        expected = probability_to_occupancy(want[stamp].vehicle_prob)
        assert np.abs(values.astype(int) - expected).max() <= 1
        assert (values == expected).mean() > 0.999


def assert_detections_are_eval_bags(dets, result) -> int:
    """Each Detection3DArray holds eval-bag's vehicles of its keyframe, box for box; returns
    how many vehicles there were."""
    objects = {stamp: found for (_, stamp), found in result.objects.items()}
    total = 0
    for d in dets:
        got, theirs = detections_to_boxes(d), objects[stamp_to_ns(d.header.stamp)]
        assert len(got) == len(theirs), stamp_to_ns(d.header.stamp)
        for g, v in zip(got, theirs):
            assert g == pytest.approx((v.x, v.y, v.yaw, v.length, v.width, v.score), abs=0.02)
        total += len(got)
    return total
