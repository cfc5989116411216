"""Instances from the heads, against layouts counted by hand: touching vehicles split by their
offsets, an empty frame, peak suppression, and the boxes' centre, size, heading and score."""

import math

import numpy as np
import pytest

from oebevseg_core.data.targets import EgoBox, make_target
from oebevseg_core.grid import BevGrid
from oebevseg_core.instances import InstanceConfig, box_of_cells, find_peaks, group, vehicles

GRID = BevGrid()  # 0.5 m cells from (-50, -50)


def blank():
    ny, nx = GRID.shape
    return (np.zeros((ny, nx), np.float32), np.zeros((ny, nx), np.float32),
            np.zeros((2, ny, nx), np.float32))


def paint(prob, center, offset, rows, cols, p, peak_rc, heat):
    """A vehicle of cells rows x cols at probability p, its offsets pointing to peak_rc."""
    prob[rows[0]:rows[1], cols[0]:cols[1]] = p
    r, c = np.mgrid[rows[0]:rows[1], cols[0]:cols[1]]
    offset[0, rows[0]:rows[1], cols[0]:cols[1]] = peak_rc[1] - c
    offset[1, rows[0]:rows[1], cols[0]:cols[1]] = peak_rc[0] - r
    center[peak_rc] = heat


def test_two_touching_vehicles_are_split_by_their_offsets():
    prob, center, offset = blank()
    # Car A: rows 10-13, cols 10-19; car B touches it: rows 10-13, cols 20-29.
    paint(prob, center, offset, (10, 14), (10, 20), 0.9, (12, 15), 0.8)
    paint(prob, center, offset, (10, 14), (20, 30), 0.7, (12, 25), 0.6)
    # The two columns at A's right edge are nearer B's peak, but their offsets point to A's.
    assert abs(19 - 25) > 0 and offset[0, 11, 19] == 15 - 19
    cars, labels = vehicles(prob, center, offset, GRID)
    assert len(cars) == 2
    a, b = cars  # strongest score first: A
    assert (a.peak, b.peak) == ((12, 15), (12, 25))
    assert (labels == 1).sum() == 40 and (labels[10:14, 10:20] == 1).all()
    assert (labels == 2).sum() == 40 and (labels[10:14, 20:30] == 2).all()
    # Car A by hand: x in [-50 + 10 * 0.5, -50 + 20 * 0.5] = [-45, -40], y in [-45, -43].
    assert (a.x, a.y) == pytest.approx((-42.5, -44.0), abs=1e-4)
    assert (a.length, a.width, a.yaw) == pytest.approx((5.0, 2.0, 0.0), abs=1e-4)
    assert a.cells == 40 and a.score == pytest.approx(0.8 * 0.9)
    assert b.score == pytest.approx(0.6 * 0.7) and b.x == pytest.approx(-37.5, abs=1e-4)


def test_an_empty_frame_gives_no_vehicles():
    prob, center, offset = blank()
    assert vehicles(prob, center, offset, GRID)[0] == []
    center[50, 50] = 0.9  # a peak with no vehicle cell
    cars, labels = vehicles(prob, center, offset, GRID)
    assert cars == [] and not labels.any()
    prob[40:44, 40:50] = 0.9  # vehicle cells but no peak over the threshold
    center[50, 50] = 0.1
    cars, labels = vehicles(prob, center, offset, GRID)
    assert cars == [] and not labels.any()
    prob[40:44, 40:50] = 0.5  # not above the metric's 0.5
    center[50, 50] = 0.9
    assert vehicles(prob, center, offset, GRID)[0] == []


def test_peaks_are_local_maxima_over_the_kernel():
    heat = np.zeros(GRID.shape, np.float32)
    heat[100, 100], heat[100, 102], heat[100, 110] = 0.9, 0.8, 0.5
    assert find_peaks(heat, InstanceConfig(kernel=5, threshold=0.2)).tolist() == \
        [[100, 100], [100, 110]]  # (100, 102) is within 2 cells of a stronger one
    assert find_peaks(heat, InstanceConfig(kernel=3, threshold=0.2)).tolist() == \
        [[100, 100], [100, 102], [100, 110]]
    assert find_peaks(heat, InstanceConfig(kernel=3, threshold=0.6)).tolist() == \
        [[100, 100], [100, 102]]
    heat[100, 101] = 0.9  # a plateau: both cells are peaks (ties are kept)
    assert len(find_peaks(heat, InstanceConfig(kernel=3, threshold=0.95))) == 0


def test_every_vehicle_cell_joins_the_nearest_peak_to_its_vote():
    prob, center, offset = blank()
    prob[20:30, 20:30] = 0.9
    center[22, 22], center[27, 27] = 0.9, 0.8
    offset[0, 20:30, 20:30], offset[1, 20:30, 20:30] = 0.0, 0.0  # votes where they are
    labels, peaks = group(prob, center, offset)
    r, c = np.mgrid[20:30, 20:30]
    nearer_first = (r - 22) ** 2 + (c - 22) ** 2 <= (r - 27) ** 2 + (c - 27) ** 2
    assert (labels[20:30, 20:30] == np.where(nearer_first, 1, 2)).all()


@pytest.mark.parametrize("yaw", [0.0, 0.35, 0.8, 1.3, 2.2, -0.6, -1.5])
def test_a_drawn_box_comes_back(yaw):
    box = EgoBox((12.3, -6.8, 0.8), (1.9, 4.7, 1.6), yaw, 4)
    rows, cols = np.nonzero(make_target(GRID, [box]).vehicle)
    x, y, got_yaw, length, width = box_of_cells(rows, cols, GRID)
    assert math.hypot(x - 12.3, y + 6.8) < 0.3
    d = abs(got_yaw - yaw) % math.pi
    assert min(d, math.pi - d) < 0.12
    assert -math.pi / 2 <= got_yaw < math.pi / 2
    # Size to within what 0.5 m cells keep of a 1.9 m wide car: aligned IoU above 0.75.
    inter = min(length, 4.7) * min(width, 1.9)
    assert inter / (length * width + 4.7 * 1.9 - inter) > 0.75, (length, width)


def test_bad_instance_settings_are_named():
    with pytest.raises(ValueError, match="kernel must be an odd"):
        InstanceConfig(kernel=4)
    with pytest.raises(ValueError, match="threshold must be in"):
        InstanceConfig(threshold=float("nan"))
