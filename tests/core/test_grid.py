import numpy as np
import pytest

from oebevseg_core.data.targets import EgoBox, make_target
from oebevseg_core.grid import BevGrid


def test_paper_grid_shape_and_cell_centres():
    g = BevGrid()
    assert g.shape == (200, 200) and g.z_bins == 8
    x, y = g.cell_to_xy(0, 0)
    assert (x, y) == (-49.75, -49.75)
    x, y = g.cell_to_xy(199, 199)
    assert (x, y) == (49.75, 49.75)


def test_metric_cell_round_trip():
    g = BevGrid()
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-50, 50, 1000), rng.uniform(-50, 50, 1000)
    r, c = g.xy_to_cell(x, y)
    cx, cy = g.cell_to_xy(r, c)
    assert np.all(np.abs(cx - x) <= 0.25 + 1e-9) and np.all(np.abs(cy - y) <= 0.25 + 1e-9)
    rf, cf = g.xy_to_cell_float(cx, cy)
    np.testing.assert_allclose(rf, r)
    np.testing.assert_allclose(cf, c)


def test_vehicle_at_known_xy_lands_in_its_cell():
    """Row r is y = ymin + (r + 0.5) res, column c is x = xmin + (c + 0.5) res."""
    g = BevGrid()
    x, y = 10.25, -5.25  # a cell centre: col (10.25 + 50) / 0.5 - 0.5 = 120, row 89
    t = make_target(g, [EgoBox(center=(x, y, 0.8), size=(1.9, 4.5, 1.6), yaw=0.0,
                               visibility=4)])
    assert t.vehicle[89, 120] == 1.0
    assert np.unravel_index(np.argmax(t.center), t.center.shape) == (89, 120)
    assert t.center[89, 120] == pytest.approx(1.0)
    np.testing.assert_allclose(t.offset[:, 89, 120], 0.0, atol=1e-6)
    # A 4.5 m long box along x covers 9 columns, 1.9 m wide covers ~4 rows.
    rows, cols = np.nonzero(t.vehicle)
    assert cols.min() == 120 - 4 and cols.max() == 120 + 4
    assert 3 <= rows.max() - rows.min() + 1 <= 5
    # Offsets point at the centre: one cell ahead (+x) the vector is -1 column.
    np.testing.assert_allclose(t.offset[:, 89, 121], [-1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(t.offset[:, 90, 120], [0.0, -1.0], atol=1e-6)
    assert set(np.unique(t.instance)) == {0, 1}
    assert np.all(t.visibility[t.vehicle > 0] == 4)


def test_yaw_rotates_the_footprint():
    g = BevGrid()
    t = make_target(g, [EgoBox(center=(0.25, 0.25, 0.8), size=(1.0, 6.0, 1.6), yaw=np.pi / 2,
                               visibility=3)])
    rows, cols = np.nonzero(t.vehicle)
    assert rows.max() - rows.min() > cols.max() - cols.min()  # long along y now


def test_valid_mask_protocols():
    g = BevGrid()
    t = make_target(g, [EgoBox((10.25, 0.25, 0.8), (2.0, 4.0, 1.5), 0.0, 1),
                        EgoBox((-10.25, 0.25, 0.8), (2.0, 4.0, 1.5), 0.0, 4)])
    assert t.valid_mask(False).min() == 1.0
    v = t.valid_mask(True)
    assert v[100, 120] == 0.0 and v[100, 79] == 1.0 and v[0, 0] == 1.0


def test_zones_follow_chebyshev_distance():
    z = BevGrid().zone_index()
    r, c = BevGrid().xy_to_cell(np.array([5.0, 19.9, 20.1, 34.9, 35.1, 49.9]),
                                np.array([19.0, 0.0, -3.0, 30.0, 1.0, -49.0]))
    assert z[r, c].tolist() == [0, 0, 1, 1, 2, 2]


def test_bad_grid_is_rejected_with_a_clear_message():
    with pytest.raises(ValueError, match="resolution"):
        BevGrid(resolution=0)
    with pytest.raises(ValueError, match="whole number"):
        BevGrid(resolution=0.3)


def test_points_however_far_or_nan_index_outside_the_grid_without_a_warning():
    import warnings

    g = BevGrid()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # "invalid value encountered in cast" would raise
        r, c = g.xy_to_cell(np.array([3e38, -3e38, np.nan, 0.2]),
                            np.array([1e30, np.inf, 0.0, -49.9]))
        zb = g.z_to_bin(np.array([1e300, -np.inf, np.nan, 0.0]))
    assert c.tolist() == [g.nx, -1, -1, 100] and r.tolist() == [g.ny, g.ny, 100, 0]
    assert zb.tolist() == [g.z_bins, -1, -1, 4]
    assert not g.in_bounds(r[:3], c[:3]).any()
