"""Detection AP, the 2 m errors and panoptic quality against layouts counted by hand."""

import json
import math

import numpy as np
import pytest

from oebevseg_core.data.targets import EgoBox
from oebevseg_core.engine.instance_metric import (
    InstanceCounts,
    average_precision,
    format_instance_table,
)
from oebevseg_core.grid import BevGrid
from oebevseg_core.instances import Vehicle

GRID = BevGrid()
EMPTY = np.zeros(GRID.shape, np.int32)


def car(x, y, score, yaw=0.0, length=4.6, width=1.9):
    return Vehicle(x, y, yaw, length, width, score, 30, (0, 0))


def box(x, y, vis=4, yaw=0.0, length=4.6, width=1.9):
    return EgoBox((x, y, 0.8), (width, length, 1.6), yaw, vis)


def frame(counts, preds, boxes, pred_map=EMPTY, true_map=EMPTY, vis=EMPTY):
    counts.update(preds, pred_map, boxes, true_map, vis)


def test_ap_of_two_hits_on_four_boxes_is_four_ninths():
    # Precision 1 up to recall 0.5, nothing beyond: recall points 0.11-0.50 (40 of the 90
    # above 0.1) give 1 - 0.1, the other 50 give 0; (40 x 0.9 / 90) / 0.9 = 4 / 9.
    assert average_precision(np.array([0.9, 0.8]), np.array([True, True]), 4) == \
        pytest.approx(4 / 9)
    assert average_precision(np.array([0.9]), np.array([True]), 1) == pytest.approx(1.0)
    assert average_precision(np.array([]), np.array([], bool), 3) == 0.0
    assert math.isnan(average_precision(np.array([0.5]), np.array([False]), 0))
    # A false positive ranked first, one box: (recall, precision) (0, 0) then (1, 0.5),
    # joined linearly: 0.5 r. Above 0.1 from r = 0.21 to 1 (80 points): sum 0.5 r - 0.1 =
    # 0.5 x 48.4 - 8 = 16.2; 16.2 / 90 / 0.9 = 0.2.
    assert average_precision(np.array([0.9, 0.8]), np.array([False, True]), 1) == \
        pytest.approx(0.2)


def test_distance_thresholds_and_the_2m_errors():
    counts = InstanceCounts(GRID)
    # 1.5 m off: a miss at 0.5 and 1 m, a hit at 2 and 4 m. Shorter (4 x 1.9 against 4.6 x
    # 1.9): aligned IoU 4 / 4.6. Heading reversed plus 0.05 rad: an error of 0.05 modulo pi.
    frame(counts, [car(10.0 + 1.5, 5.0, 0.9, yaw=0.05, length=4.0)],
          [box(10.0, 5.0, yaw=math.pi)])
    r = counts.result()["unfiltered"]
    assert r["ap"] == pytest.approx({"0.5": 0.0, "1": 0.0, "2": 1.0, "4": 1.0})
    assert r["map"] == pytest.approx(0.5)
    assert r["translation_error_m"] == pytest.approx(1.5)
    assert r["scale_error"] == pytest.approx(1 - 4.0 / 4.6)
    assert r["orientation_error_rad"] == pytest.approx(0.05)


def test_a_prediction_exactly_at_a_threshold_is_a_miss_as_in_the_devkit():
    """The devkit's accumulate (nuscenes/eval/detection/algo.py) matches at ``min_dist <
    dist_th``: a vehicle exactly 1 m off is a miss at 1 m and a hit at 2 m."""
    counts = InstanceCounts(GRID)
    frame(counts, [car(11.0, 5.0, 0.9)], [box(10.0, 5.0)])
    assert counts.result()["unfiltered"]["ap"] == pytest.approx(
        {"0.5": 0.0, "1": 0.0, "2": 1.0, "4": 1.0})


def test_greedy_matching_by_score_within_a_frame():
    counts = InstanceCounts(GRID)
    # Two predictions near one box: the stronger takes it, the other is a false positive.
    # A second box far away is missed. At 2 m: TP then FP on 2 boxes: (0.5, 1), (0.5, 0.5).
    # Recall 0.11-0.49 (39 points) at 1, 0.5 at the last of the two (0.5), 0 beyond:
    # (39 x 0.9 + 0.4) / 90 / 0.9.
    frame(counts, [car(0.3, 0.0, 0.6), car(0.1, 0.0, 0.9)], [box(0.0, 0.0), box(30.0, 0.0)])
    r = counts.result()["unfiltered"]
    assert r["ap"]["2"] == pytest.approx((39 * 0.9 + 0.4) / 90 / 0.9)
    assert r["translation_error_m"] == pytest.approx(0.1)  # the stronger one's
    assert r["detections"] == 2 and r["true_boxes"] == 2


def test_matching_across_frames_ranks_by_score():
    counts = InstanceCounts(GRID)
    frame(counts, [car(0.0, 0.0, 0.4)], [box(0.0, 0.0)])  # a weak hit
    frame(counts, [car(20.0, 0.0, 0.9)], [box(-20.0, 0.0)])  # a strong miss, a missed box
    # Ranked: FP (0.9), TP (0.4) on 2 boxes: (0, 0) then (0.5, 0.5), joined linearly:
    # precision r up to 0.5, 0 beyond. Recall 0.11-0.50: sum of r - 0.1 = 0.01 x (1 + ... +
    # 40) = 8.2; 8.2 / 90 / 0.9.
    r = counts.result()["unfiltered"]
    assert r["ap"]["2"] == pytest.approx(8.2 / 90 / 0.9)
    merged = InstanceCounts(GRID)
    a, b = InstanceCounts(GRID), InstanceCounts(GRID)
    frame(a, [car(0.0, 0.0, 0.4)], [box(0.0, 0.0)])
    frame(b, [car(20.0, 0.0, 0.9)], [box(-20.0, 0.0)])
    merged.merge(a).merge(b)
    assert merged.to_dict() == counts.to_dict() and merged.frames == 2


def test_the_filtered_protocol_ignores_barely_visible_vehicles():
    counts = InstanceCounts(GRID)
    # A prediction on a visibility-1 box and one on a visible box; a second hidden box unseen.
    frame(counts, [car(0.0, 0.0, 0.9), car(10.0, 0.0, 0.8)],
          [box(0.0, 0.0, vis=1), box(10.0, 0.0, vis=3), box(-30.0, 0.0, vis=1)])
    res = counts.result()
    assert res["unfiltered"]["true_boxes"] == 3 and res["unfiltered"]["detections"] == 2
    assert res["filtered"]["true_boxes"] == 1 and res["filtered"]["detections"] == 1
    assert res["filtered"]["ap"]["2"] == pytest.approx(1.0)
    # Unfiltered: two hits on three boxes -> precision 1 to recall 2/3.
    want = (np.sum(np.linspace(0, 1, 101)[11:] <= 2 / 3 + 1e-12) * 0.9 / 90) / 0.9
    assert res["unfiltered"]["ap"]["2"] == pytest.approx(want)


def test_boxes_off_the_grid_are_not_counted():
    counts = InstanceCounts(GRID)
    frame(counts, [], [box(60.0, 0.0), box(0.0, -51.0)])
    assert counts.result()["unfiltered"]["true_boxes"] == 0
    assert json.loads(json.dumps(counts.to_dict()))["unfiltered"]["map"] is None  # NaN -> null


def test_panoptic_quality_counted_by_hand():
    true_map = np.zeros(GRID.shape, np.int32)
    vis = np.zeros(GRID.shape, np.int32)
    true_map[10:14, 10:20], vis[10:14, 10:20] = 1, 4  # 40 cells, visible
    true_map[30:34, 10:20], vis[30:34, 10:20] = 2, 1  # 40 cells, visibility 1
    pred_map = np.zeros(GRID.shape, np.int32)
    pred_map[10:14, 10:18] = 1  # 32 of truth 1's 40 cells: IoU 0.8
    pred_map[30:34, 10:15] = 2  # half of truth 2: IoU 0.5, not above it
    pred_map[50:52, 50:52] = 3  # nothing there
    counts = InstanceCounts(GRID)
    frame(counts, [], [], pred_map, true_map, vis)
    res = counts.result()
    u = res["unfiltered"]  # TP 1 (0.8), FP 2, FN 1: RQ = 1 / (1 + 1 + 0.5)
    assert u["panoptic"] == {"tp": 1, "fp": 2, "fn": 1}
    assert (u["sq"], u["rq"]) == pytest.approx((0.8, 1 / 2.5))
    assert u["pq"] == pytest.approx(0.8 / 2.5)
    f = res["filtered"]  # truth 2 is void: no FN, and prediction 2 lies in it: no FP
    assert f["panoptic"] == {"tp": 1, "fp": 1, "fn": 0}
    assert f["pq"] == pytest.approx(0.8 / 1.5)


def test_the_table_names_every_column():
    counts = InstanceCounts(GRID)
    frame(counts, [car(0.0, 0.0, 0.9)], [box(0.0, 0.0)])
    table = format_instance_table({"ck.pt": counts})
    assert "mAP" in table and "AP0.5" in table and "PQ" in table
    assert table.splitlines()[1].split()[:3] == ["ck.pt", "filtered", "100.0"]


def test_ap_and_the_2m_errors_equal_the_devkits_with_tied_scores():
    """nuscenes-devkit's own accumulate / calc_ap / calc_tp on the same boxes, random
    layouts over several frames, scores from ten values so that many tie. Our orientation
    error is modulo pi, the devkit's for cars modulo 2 pi: every heading here, of any box or
    detection, lies within 0.8 rad of 0, so that any pair the matching makes differs by less
    than pi / 2. Equal heights: our scale IoU is on the plane."""
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
    from nuscenes.eval.detection.data_classes import DetectionBox

    def quat(yaw):
        return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))

    rng = np.random.default_rng(7)
    for trial in range(60):
        counts, gt, pred = InstanceCounts(GRID), EvalBoxes(), EvalBoxes()
        for f in range(int(rng.integers(1, 4))):
            token = f"t{trial}f{f}"
            boxes, cars = [], []
            for _ in range(int(rng.integers(1, 7))):
                x, y = rng.uniform(-45, 45, 2)
                w, length, yaw = rng.uniform(1.5, 2.2), rng.uniform(3.5, 5.5), rng.uniform(-.4, .4)
                boxes.append(box(x, y, yaw=yaw, length=length, width=w))
                if rng.random() < 0.8:  # a detection near it, up to 3 m off
                    dx, dy = rng.uniform(-2.2, 2.2, 2)
                    cars.append(car(x + dx, y + dy, round(float(rng.integers(1, 11)) / 10, 1),
                                    yaw=yaw + rng.uniform(-0.4, 0.4),
                                    length=rng.uniform(3.5, 5.5), width=rng.uniform(1.5, 2.2)))
            for _ in range(int(rng.integers(0, 3))):  # false positives
                x, y = rng.uniform(-45, 45, 2)
                cars.append(car(x, y, round(float(rng.integers(1, 11)) / 10, 1)))
            counts.update(cars, None, boxes, EMPTY, EMPTY)
            gt.add_boxes(token, [DetectionBox(token, (b.center[0], b.center[1], 0.8),
                                              (b.size[0], b.size[1], 1.6), quat(b.yaw))
                                 for b in boxes])
            pred.add_boxes(token, [DetectionBox(token, (c.x, c.y, 0.8), (c.width, c.length, 1.6),
                                                quat(c.yaw), detection_score=c.score)
                                   for c in cars])
        ours = counts.result()["unfiltered"]
        for d in (0.5, 1.0, 2.0, 4.0):
            md = accumulate(gt, pred, "car", center_distance, d)
            assert ours["ap"][f"{d:g}"] == pytest.approx(calc_ap(md, 0.1, 0.1), abs=1e-12), \
                (trial, d)
        md = accumulate(gt, pred, "car", center_distance, 2.0)
        for key, theirs in (("translation_error_m", "trans_err"), ("scale_error", "scale_err"),
                            ("orientation_error_rad", "orient_err")):
            assert ours[key] == pytest.approx(calc_tp(md, 0.1, theirs), abs=1e-9), (trial, key)
