"""Training's augmentation against oracles: a mirrored image or a mirrored scene is another
consistent sample. The lifted features of a flipped sample equal the original's (image flip)
or the original's mirrored (BEV flip); the mirrored scene's targets equal the targets drawn
from the mirrored boxes; rasterised points and radar velocities follow the mirror."""

import numpy as np
import pytest
import torch

from oebevseg_core.data.nuscenes_dataset import BevSample
from oebevseg_core.data.targets import EgoBox, make_target
from oebevseg_core.engine.augment import (
    check_mirrorable,
    draw_augmentation,
    mirror_frame,
    mirror_target,
)
from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.engine.data import BevTrainingData
from oebevseg_core.grid import BevGrid
from oebevseg_core.models import preset
from oebevseg_core.preprocess import ResizeCrop, prepare_frame
from oebevseg_core.rasterize import rasterize_lidar, rasterize_radar
from oebevseg_core.types import RADAR_COLUMNS
from tests.helpers.scenes import lift, sensor_frame

MIRRORS = [(True, False), (False, True), (True, True)]


def mirror_bev(a, flip_x, flip_y):
    axes = tuple(ax for ax, f in ((-1, flip_x), (-2, flip_y)) if f)
    return torch.flip(a, axes) if isinstance(a, torch.Tensor) else np.flip(a, axes)


def test_a_mirrored_image_lifts_to_the_same_bev():
    cfg = preset("lite", modality="c")
    frame = sensor_frame()
    plain = prepare_frame(frame, cfg)
    flips = [ResizeCrop(flip=bool(i % 2)) for i in range(6)]  # every other camera mirrored
    mirrored = prepare_frame(frame, cfg, flips)
    for i in range(6):
        want = plain["images"][i][..., ::-1] if i % 2 else plain["images"][i]
        np.testing.assert_array_equal(mirrored["images"][i], want)
    assert not np.allclose(mirrored["pix_T_cams"][1], plain["pix_T_cams"][1])
    a, b = lift(plain, cfg.grid), lift(mirrored, cfg.grid)
    assert a.abs().mean() > 0.1  # the cameras see the grid
    torch.testing.assert_close(b, a, atol=2e-3, rtol=0)
    assert (b - a).abs().mean() < 1e-4


@pytest.mark.parametrize("flip_x, flip_y", MIRRORS)
def test_a_mirrored_scene_lifts_to_the_mirrored_bev(flip_x, flip_y):
    cfg = preset("lite", modality="c")
    frame = sensor_frame()
    a = lift(prepare_frame(frame, cfg), cfg.grid)
    b = lift(prepare_frame(mirror_frame(frame, flip_x, flip_y), cfg), cfg.grid)
    assert a.abs().mean() > 0.1
    torch.testing.assert_close(b, mirror_bev(a, flip_x, flip_y), atol=2e-3, rtol=0)
    assert (b - mirror_bev(a, flip_x, flip_y)).abs().mean() < 1e-4
    assert (b - a).abs().mean() > 0.01  # the mirror really moved the scene


@pytest.mark.parametrize("flip_x, flip_y", MIRRORS)
def test_mirrored_points_rasterise_to_the_mirrored_bev(flip_x, flip_y):
    grid = BevGrid()
    frame = sensor_frame(1)
    m = mirror_frame(frame, flip_x, flip_y)
    occ, occ_m = rasterize_lidar(grid, frame.lidar), rasterize_lidar(grid, m.lidar)
    assert occ.sum() > 1000
    np.testing.assert_array_equal(occ_m, mirror_bev(occ, flip_x, flip_y))
    rad, rad_m = rasterize_radar(grid, frame.radar), rasterize_radar(grid, m.radar)
    z = grid.z_bins
    for name in RADAR_COLUMNS[3:]:
        f = RADAR_COLUMNS.index(name) - 3
        sign = -1.0 if (name in ("vx", "vx_comp") and flip_x) or \
            (name in ("vy", "vy_comp") and flip_y) else 1.0
        np.testing.assert_allclose(rad_m[f * z:(f + 1) * z],
                                   sign * mirror_bev(rad[f * z:(f + 1) * z], flip_x, flip_y),
                                   atol=1e-6, err_msg=name)
    assert frame.lidar is not m.lidar and np.isfinite(frame.lidar).all()  # original untouched
    np.testing.assert_array_equal(sensor_frame(1).lidar, frame.lidar)


def mirrored_box(b: EgoBox, flip_x, flip_y) -> EgoBox:
    """The box of the mirrored scene, by hand: the centre's sign and the heading's."""
    x, y, z = b.center
    hx, hy = np.cos(b.yaw), np.sin(b.yaw)
    hx, x = (-hx, -x) if flip_x else (hx, x)
    hy, y = (-hy, -y) if flip_y else (hy, y)
    return EgoBox((x, y, z), b.size, float(np.arctan2(hy, hx)), b.visibility)


@pytest.mark.parametrize("flip_x, flip_y", MIRRORS)
def test_the_mirrored_target_is_the_target_of_the_mirrored_boxes(flip_x, flip_y):
    grid = BevGrid()
    rng = np.random.default_rng(3)
    boxes = [EgoBox((float(cx), float(cy), 0.8), (1.9, 4.6, 1.6), float(rng.uniform(-3, 3)),
                    int(rng.integers(1, 5)))
             for cx, cy in [(12.3, 4.1), (-20.7, 15.2), (33.1, -28.4), (-8.2, -40.6)]]
    want = make_target(grid, [mirrored_box(b, flip_x, flip_y) for b in boxes])
    got = mirror_target(make_target(grid, boxes), flip_x, flip_y)
    assert want.vehicle.sum() > 100
    np.testing.assert_array_equal(got.vehicle, want.vehicle)
    np.testing.assert_array_equal(got.visibility, want.visibility)
    np.testing.assert_array_equal(got.instance, want.instance)
    np.testing.assert_allclose(got.offset, want.offset, atol=1e-4)
    # The centre heatmap's window is cut at a whole cell, so its far tail may differ.
    np.testing.assert_allclose(got.center, want.center, atol=1e-3)


def test_the_draw_follows_the_config_and_the_seed():
    cfg = TrainConfig()
    out_hw = (224, 480)
    draws = [draw_augmentation(np.random.default_rng([0, 0, i]), cfg, 6, out_hw)
             for i in range(400)]
    cams = [c for d in draws for c in d.cameras]
    zooms = np.array([c.zoom for c in cams])
    assert 0.8 <= zooms.min() < 0.82 and 1.18 < zooms.max() <= 1.2
    shifts = np.array([(c.dx, c.dy) for c in cams])
    assert np.abs(shifts).max() <= 0.2 * 224 and np.abs(shifts).max() > 40
    assert all(c.x_frac == 0.5 and c.y_frac == 1.0 for c in cams)  # around evaluation's place
    assert 0.45 < np.mean([c.flip for c in cams]) < 0.55
    assert 0.4 < np.mean([d.flip_x for d in draws]) < 0.6
    assert 0.4 < np.mean([d.flip_y for d in draws]) < 0.6
    assert draw_augmentation(np.random.default_rng([0, 0, 7]), cfg, 6, out_hw) == draws[7]
    off = TrainConfig(aug_image_flip=0, aug_bev_flip=0, aug_zoom_min=1, aug_zoom_max=1,
                      aug_crop="none")
    d = draw_augmentation(np.random.default_rng(1), off, 6, out_hw)
    assert d.cameras == (ResizeCrop(),) * 6 and not (d.flip_x or d.flip_y)


def test_training_data_applies_the_draw():
    cfg = preset("lite", modality="cl")
    frame = sensor_frame(2)
    boxes = [EgoBox((10.2, 5.3, 0.8), (1.9, 4.6, 1.6), 0.4, 3)]
    target = make_target(cfg.grid, boxes)
    always = TrainConfig(aug_image_flip=1, aug_bev_flip=1, aug_zoom_min=1, aug_zoom_max=1,
                         aug_crop="none", visibility_filter=False, reference_frame="ego")
    got = BevTrainingData([BevSample(frame, target, "t")], cfg, always, augment=True)[0]
    plain = BevTrainingData([BevSample(frame, target, "t")], cfg, always, augment=False)[0]
    np.testing.assert_array_equal(got["images"], plain["images"][..., ::-1])
    np.testing.assert_allclose(got["ego_T_cams"], np.diag([-1, -1, 1, 1]) @ plain["ego_T_cams"],
                               atol=1e-6)
    np.testing.assert_array_equal(got["points_bev"], plain["points_bev"][..., ::-1, ::-1])
    np.testing.assert_array_equal(got["vehicle"], plain["vehicle"][..., ::-1, ::-1])
    np.testing.assert_array_equal(got["offset"], -plain["offset"][..., ::-1, ::-1])
    # Mirrored image and mirrored scene together still lift to the mirrored BEV.
    a, b = lift(plain, cfg.grid), lift(got, cfg.grid)
    torch.testing.assert_close(b, mirror_bev(a, True, True), atol=2e-3, rtol=0)


def test_bev_flips_refuse_a_grid_off_centre():
    off = BevGrid(xmin=-20.0, xmax=60.0)
    with pytest.raises(ValueError, match="aug_bev_flip needs a BEV grid centred"):
        check_mirrorable(off, TrainConfig())
    check_mirrorable(off, TrainConfig(aug_bev_flip=0))
    check_mirrorable(BevGrid(), TrainConfig())
