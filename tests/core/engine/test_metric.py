"""The one metric, held to hand-made masks whose IoU is known; both ground-truth
rasterisations held to hand-counted cells."""

import math

import numpy as np
import pytest
import torch

from oebevseg_core.data.targets import EgoBox, footprint_mask, make_target
from oebevseg_core.engine.metric import IoUCounts, format_iou_table, predicted_cells
from oebevseg_core.grid import BevGrid

GRID = BevGrid()  # 200 x 200 cells of 0.5 m, x, y in [-50, 50)


def cell(x, y):
    """(row, col) of the cell whose centre is (x, y) metres."""
    return int((y + 50) / 0.5), int((x + 50) / 0.5)


def test_zones_are_chebyshev_rings_of_cell_centres():
    z = GRID.zone_index()
    assert z[cell(19.75, 0)] == 0 and z[cell(20.25, 0)] == 1  # 19.75 < 20 <= 20.25
    assert z[cell(0, -34.75)] == 1 and z[cell(0, -35.25)] == 2
    assert z[cell(-19.75, 19.75)] == 0 and z[cell(-20.25, 3.0 + 0.25)] == 1
    assert z[cell(49.75, 49.75)] == 2


def test_hand_made_masks_both_protocols_every_zone():
    pred = np.zeros(GRID.shape, bool)
    veh = np.zeros(GRID.shape, np.float32)
    vis = np.zeros(GRID.shape, np.uint8)
    # Zone 0-20: 4 vehicle cells (visibility 4), 3 predicted correctly, 2 false positives.
    for k in range(4):
        veh[cell(5.25 + 0.5 * k, 2.25)] = 1
        vis[cell(5.25 + 0.5 * k, 2.25)] = 4
    for k in range(3):
        pred[cell(5.25 + 0.5 * k, 2.25)] = True
    pred[cell(-3.25, -3.25)] = pred[cell(-3.75, -3.25)] = True
    # Zone 20-35: 2 vehicle cells of visibility 1 (hidden), 1 predicted; 1 visible, missed.
    veh[cell(25.25, 0.25)] = veh[cell(25.75, 0.25)] = 1
    vis[cell(25.25, 0.25)] = vis[cell(25.75, 0.25)] = 1
    pred[cell(25.25, 0.25)] = True
    veh[cell(-30.25, 0.25)], vis[cell(-30.25, 0.25)] = 1, 3
    # Zone 35-50: nothing at all.
    counts = IoUCounts(GRID)
    counts.update(torch.from_numpy(pred), torch.from_numpy(veh), torch.from_numpy(vis))
    iou = counts.iou()
    assert iou["unfiltered"]["0-20"] == pytest.approx(3 / 6)  # union 4 + 2 FP
    assert iou["unfiltered"]["20-35"] == pytest.approx(1 / 3)
    assert math.isnan(iou["unfiltered"]["35-50"])
    assert iou["unfiltered"]["all"] == pytest.approx(4 / 9)
    # Filtered: the two visibility-1 cells vanish from prediction and truth alike.
    assert iou["filtered"]["0-20"] == pytest.approx(3 / 6)
    assert iou["filtered"]["20-35"] == pytest.approx(0 / 1)
    assert iou["filtered"]["all"] == pytest.approx(3 / 7)
    d = counts.to_dict()
    assert d["intersection"]["unfiltered"]["all"] == 4 and d["union"]["filtered"]["all"] == 7
    assert d["frames"] == 1


def test_iou_is_total_intersection_over_total_union_not_a_mean_of_frames():
    a = np.zeros((2, *GRID.shape), bool)
    veh = np.zeros((2, *GRID.shape), np.float32)
    veh[0, 10, 10:20] = 1  # frame 0: 10 vehicle cells, all found (IoU 1)
    a[0, 10, 10:20] = True
    veh[1, 50, 50] = 1  # frame 1: 1 vehicle cell, missed, 1 false positive (IoU 0)
    a[1, 60, 60] = True
    vis = (veh * 4).astype(np.uint8)
    counts = IoUCounts(GRID)
    counts.update(a[0], veh[0], vis[0])
    counts.update(a[1], veh[1], vis[1])
    assert counts.iou()["unfiltered"]["all"] == pytest.approx(10 / 12)  # not (1 + 0) / 2
    assert counts.intersection.dtype == np.int64 and counts.frames == 2
    other = IoUCounts(GRID)
    other.update(a, veh, vis)  # the same two frames as one batch
    assert (other.intersection == counts.intersection).all()
    assert (other.union == counts.union).all()


def test_decision_rule_and_shape_errors():
    p = torch.tensor([0.49, 0.5, 0.51])
    assert predicted_cells(p).tolist() == [False, False, True]
    with pytest.raises(ValueError, match="must all be"):
        IoUCounts(GRID).update(np.zeros((5, 5), bool), np.zeros((5, 5)), np.zeros((5, 5)))


def test_the_two_rasterisations_on_a_hand_counted_box():
    # An axis-aligned 1.9 m x 0.9 m box over x in [0.3, 2.2], y in [0.3, 1.2].
    box = EgoBox(center=(1.25, 0.75, 0.0), size=(0.9, 1.9, 1.5), yaw=0.0, visibility=4)
    ours = footprint_mask(GRID, box, "center")
    # Cell centres inside: x in {0.75, 1.25, 1.75}, y in {0.75}.
    rows, cols = np.nonzero(ours)
    assert sorted(zip(rows, cols)) == [cell(x, 0.75) for x in (0.75, 1.25, 1.75)]
    simple = footprint_mask(GRID, box, "simplebev")
    # fillPoly on corners in cell-centre coordinates ((x + 50) / 0.5 - 0.5), truncated:
    # cols 100..103 (x 0.3 -> 100.1, 2.2 -> 103.9), rows 100..101 (y 0.3 -> 100.1,
    # 1.2 -> 101.9), every touched cell: 4 x 2.
    rows, cols = np.nonzero(simple)
    assert (rows.min(), rows.max(), cols.min(), cols.max(), simple.sum()) == (100, 101, 100, 103,
                                                                              8)
    t_ours = make_target(GRID, [box], rasterization="center")
    t_simple = make_target(GRID, [box], rasterization="simplebev")
    assert t_ours.vehicle.sum() == 3 and t_simple.vehicle.sum() == 8
    # The same prediction scored against each: IoU 3/15 against SimpleBEV's larger truth.
    counts = {name: IoUCounts(GRID) for name in ("center", "simplebev")}
    counts["center"].update(ours, t_ours.vehicle, t_ours.visibility)
    counts["simplebev"].update(ours, t_simple.vehicle, t_simple.visibility)
    assert counts["center"].iou()["unfiltered"]["all"] == 1.0
    assert counts["simplebev"].iou()["unfiltered"]["all"] == pytest.approx(3 / 8)
    with pytest.raises(ValueError, match="rasterization"):
        footprint_mask(GRID, box, "fancy")
    table = format_iou_table(counts, "simplebev")
    assert "fillPoly" in table and "37.50" in table and "100.00" in table


@pytest.mark.parametrize("center, size, yaw, want", [
    # (x, y), (w, l), yaw -> (row min, row max, col min, col max, cells), counted by hand from
    # SimpleBEV's rule: corner -> (v + 50) / 0.5 - 0.5, truncated toward zero; fillPoly.
    # x in [-0.9, 1.1]: cols 97.7 -> 97 .. 101.7 -> 101 (the half cell moves both x edges a
    # whole cell: without it, 98 .. 102); y in [-0.2, 0.8]: rows 99.1 -> 99 .. 101.1 -> 101.
    ((0.1, 0.3), (1.0, 2.0), 0.0, (99, 101, 97, 101, 15)),
    # On cell edges: x in [0, 2] -> 99.5 -> 99 .. 103.5 -> 103; y in [0, 1] -> 99 .. 101.
    ((1.0, 0.5), (1.0, 2.0), 0.0, (99, 101, 99, 103, 15)),
    # Against the grid's low edge: x -50.2 -> -0.9 -> 0 (toward zero), -48.2 -> 3.1 -> 3.
    ((-49.2, 0.5), (1.0, 2.0), 0.0, (99, 101, 0, 3, 12)),
    # A diamond: a 2.83 m square at 45 degrees, corners (5 +- 2, 5) and (5, 5 +- 2) ->
    # cols / rows 105.5 -> 105, 109.5 -> 109, 113.5 -> 113: rows 105..113, widths
    # 1, 3, 5, 7, 9, 7, 5, 3, 1 = 41 cells.
    ((5.0, 5.0), (2 * 2**0.5, 2 * 2**0.5), np.pi / 4, (105, 113, 105, 113, 41)),
])
def test_simplebev_rasterisation_against_hand_counted_cells(center, size, yaw, want):
    w, length = size
    box = EgoBox(center=(*center, 0.0), size=(w, length, 1.5), yaw=yaw, visibility=4)
    mask = footprint_mask(GRID, box, "simplebev")
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max(), cols.min(), cols.max(), int(mask.sum())) == want
