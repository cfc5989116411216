"""Bi-Surround Scan orders over the 2x2-patch grid (docs/architecture.md seam)."""

import numpy as np
import pytest
import torch

from oebevseg_core.models.ebc import scan_orders


def _ring(h, w, idx):
    r, c = idx // w, idx % w
    return np.maximum(np.abs(r - (h - 1) / 2), np.abs(c - (w - 1) / 2)).astype(int)


@pytest.mark.parametrize("h,w", [(100, 100), (8, 8), (7, 7), (6, 10)])
def test_orders_are_permutations_and_forward_is_raster(h, w):
    o = scan_orders(h, w)
    assert set(o) == {"forward", "forward_surround", "backward_surround"}
    for v in o.values():
        assert v.dtype == torch.long and sorted(v.tolist()) == list(range(h * w))
    assert o["forward"].tolist() == list(range(h * w))
    assert o["backward_surround"].tolist() == o["forward_surround"].flip(0).tolist()


@pytest.mark.parametrize("n", [100, 8, 7])
def test_surround_goes_ring_by_ring_through_neighbours(n):
    order = scan_orders(n, n)["forward_surround"].numpy()
    ring = _ring(n, n, order)
    assert np.all(np.diff(ring) >= 0)  # innermost ring first, never back inwards
    r, c = order // n, order % n
    same_ring = np.diff(ring) == 0
    step = np.maximum(np.abs(np.diff(r)), np.abs(np.diff(c)))
    assert np.all(step[same_ring] == 1)  # consecutive cells in a ring touch


def test_zone_a_then_b_then_c_on_the_paper_grid():
    """100 x 100 patches of 1 m: rings 0-9 are zone A (< 20 m... patch centres < 10 patches)."""
    order = scan_orders(100, 100)["forward_surround"].numpy()
    ring = _ring(100, 100, order)  # patch rings; 1 patch = 1 m, so Chebyshev metres = ring + 0.5
    metres = ring + 0.5
    zone = np.searchsorted([20.0, 35.0], metres, side="right")
    assert np.all(np.diff(zone) >= 0) and zone[0] == 0 and zone[-1] == 2


def test_each_ring_is_clockwise_seen_from_above():
    """Start straight ahead (+x, the column axis), then turn right (-y, decreasing row)."""
    n = 8
    order = scan_orders(n, n)["forward_surround"].numpy()
    ring = _ring(n, n, order)
    for k in range(n // 2):
        cells = order[ring == k]
        dy = cells // n - (n - 1) / 2
        dx = cells % n - (n - 1) / 2
        heading = np.arctan2(dy, dx)
        assert abs(heading[0]) <= np.pi / 4 + 1e-9 and dx[0] > 0  # starts ahead
        turn = np.unwrap(heading)
        assert np.all(np.diff(turn) < 0)  # heading strictly decreasing: clockwise from above
        assert turn[0] - turn[-1] >= 1.5 * np.pi - 1e-9  # all the way round (4 cells: 270 deg)
