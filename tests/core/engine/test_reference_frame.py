"""Training samples laid out in a camera's BEV plane (``TrainConfig.reference_frame``, the
released code's reference camera) against oracles. The reference camera here looks straight
ahead from (4, -2, 1) m, so its plane is base_link turned by a quarter turn and shifted by
whole cells: every plane cell is one base_link cell, found by hand, and what the pipeline gives
in the plane (lifted features, rasterised points, radar velocities, targets) must be what it
gives in base_link at that cell, the vectors turned with it."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from oebevseg_core.data.nuscenes_dataset import BevSample
from oebevseg_core.data.targets import EgoBox, camera_plane_pose, make_target
from oebevseg_core.engine.augment import draw_augmentation, frame_in_plane, mirror_frame
from oebevseg_core.engine.config import TrainConfig, trained_reference_frame, upgrade_saved
from oebevseg_core.engine.data import BevTrainingData
from oebevseg_core.geometry import invert_rigid
from oebevseg_core.models import preset
from oebevseg_core.rasterize import rasterize_radar
from oebevseg_core.rig import optical_rotation
from oebevseg_core.types import CAMERA_ORDER, RADAR_COLUMNS
from tests.helpers.scenes import lift, sensor_frame

FRONT = CAMERA_ORDER.index("CAM_FRONT")
POSITION = (4.0, -2.0, 1.0)  # the plane's origin: 1 m below the camera, on z = 0
PLAIN = dict(aug_image_flip=0, aug_bev_flip=0, aug_zoom_min=1, aug_zoom_max=1,
             aug_crop="none", visibility_filter=False)


def front_camera_frame(seed=0):
    """A test frame whose CAM_FRONT looks along base_link x from POSITION, its LiDAR points
    near cell centres (no point lies on a cell edge, in either frame)."""
    frame = sensor_frame(seed)
    cams = frame.ego_T_cams.copy()
    cams[FRONT, :3, :3] = optical_rotation(0.0)
    cams[FRONT, :3, 3] = POSITION
    rng = np.random.default_rng(seed)
    cells = rng.integers(-90, 90, (4000, 2)) * 0.5 + 0.25
    lidar = np.concatenate([cells + rng.uniform(-0.15, 0.15, cells.shape),
                            rng.uniform(-4.9, 4.9, (4000, 1)) // 1.25 * 1.25 + 0.6,
                            rng.random((4000, 1))], axis=1).astype(np.float32)
    return replace(frame, ego_T_cams=cams, lidar=lidar)


def cell_map(grid):
    """(inside, ky, kx): for each plane cell (row along b, column along a), the base_link
    cell under it, by hand: the camera's right a is base_link's -y, its forward b is +x."""
    ny, nx = grid.shape
    a = grid.xmin + (np.arange(nx) + 0.5) * grid.resolution
    b = grid.ymin + (np.arange(ny) + 0.5) * grid.resolution
    B, A = np.meshgrid(b, a, indexing="ij")
    x, y = POSITION[0] + B, POSITION[1] - A
    kx = np.round((x - grid.xmin) / grid.resolution - 0.5).astype(int)
    ky = np.round((y - grid.ymin) / grid.resolution - 0.5).astype(int)
    inside = (kx >= 0) & (kx < nx) & (ky >= 0) & (ky < ny)
    return inside, ky[inside], kx[inside]


def at_plane_cells(a, grid):
    """(the plane cells that lie on base_link's grid, ``a``'s base_link cells (last two axes)
    under them, in the plane's order)."""
    inside, ky, kx = cell_map(grid)
    return np.nonzero(inside), a[..., ky, kx]


def cells(a, inside):
    """``a``'s cells (last two axes) at ``inside`` (row and column indices)."""
    return a[..., inside[0], inside[1]]


def boxes():
    rng = np.random.default_rng(5)
    return [EgoBox((float(x), float(y), 0.8), (1.9, 4.6, 1.6), float(rng.uniform(-3, 3)),
                   int(rng.integers(1, 5)))
            for x, y in [(14.3, 6.1), (-20.7, 15.2), (30.1, -22.4), (-8.2, -30.6)]]


def in_front_plane(frame, cfg, augment=True, **train):
    target = make_target(cfg.grid, boxes())
    data = BevTrainingData([BevSample(frame, target, "t", boxes=boxes())], cfg,
                           TrainConfig(**PLAIN | train), augment=augment)
    return data[0]


def test_a_scene_in_the_cameras_plane_lifts_to_the_same_features_cell_for_cell():
    cfg = preset("lite", modality="c")
    frame = front_camera_frame()
    plane = in_front_plane(frame, cfg, reference_frame="front-camera")
    base = in_front_plane(frame, cfg, augment=False, reference_frame="front-camera")
    np.testing.assert_array_equal(plane["images"], base["images"])
    want_T = invert_rigid(camera_plane_pose(frame.ego_T_cams, FRONT)) @ frame.ego_T_cams
    np.testing.assert_allclose(plane["ego_T_cams"], want_T, atol=1e-6)
    a, b = lift(base, cfg.grid), lift(plane, cfg.grid)
    inside, want = at_plane_cells(a, cfg.grid)
    assert len(inside[0]) > 0.8 * a.shape[-1] * a.shape[-2]  # mostly overlapping
    assert want.abs().mean() > 0.1  # and seen
    got = cells(b, inside)
    torch.testing.assert_close(got, want, atol=2e-3, rtol=0)
    assert (got - want).abs().mean() < 1e-4
    assert (b - a).abs().mean() > 0.01  # the plane really is another layout


def test_points_and_targets_in_the_cameras_plane_are_base_links_turned():
    cfg = preset("lite", modality="cl")
    frame = front_camera_frame(1)
    plane = in_front_plane(frame, cfg, reference_frame="front-camera")
    base = in_front_plane(frame, cfg, augment=False, reference_frame="front-camera")
    inside, want = at_plane_cells(base["points_bev"], cfg.grid)
    assert want.sum() > 1000
    np.testing.assert_array_equal(cells(plane["points_bev"], inside), want)
    for key in ("vehicle", "valid", "instance"):
        if key in base:
            _, want = at_plane_cells(base[key], cfg.grid)
            np.testing.assert_array_equal(cells(plane[key], inside), want, err_msg=key)
    assert plane["vehicle"].sum() > 100
    _, off = at_plane_cells(base["offset"], cfg.grid)
    # (d_a, d_b) = (-d_y, d_x): the offsets turn with the plane.
    np.testing.assert_allclose(cells(plane["offset"][0], inside), -off[1], atol=1e-4)
    np.testing.assert_allclose(cells(plane["offset"][1], inside), off[0], atol=1e-4)
    _, center = at_plane_cells(base["center"], cfg.grid)
    np.testing.assert_allclose(cells(plane["center"], inside), center, atol=1e-3)


def test_radar_velocities_turn_with_the_plane():
    cfg = preset("lite", modality="cr")
    frame = front_camera_frame(2)
    radar = frame.radar.copy()
    radar[:, :2] = np.random.default_rng(2).integers(-90, 90, (len(radar), 2)) * 0.5 + 0.3
    radar[:, 2] = 0.6
    frame = replace(frame, radar=radar)
    moved = frame_in_plane(frame, invert_rigid(camera_plane_pose(frame.ego_T_cams, FRONT)))
    grid, z = cfg.grid, cfg.grid.z_bins
    base, plane = rasterize_radar(grid, frame.radar), rasterize_radar(grid, moved.radar)
    inside, want = at_plane_cells(base, grid)
    assert np.abs(want).sum() > 100
    feature = {name: RADAR_COLUMNS.index(name) - 3 for name in RADAR_COLUMNS[3:]}
    turned = {"vx": ("vy", -1.0), "vy": ("vx", 1.0), "vx_comp": ("vy_comp", -1.0),
              "vy_comp": ("vx_comp", 1.0)}  # v_a = -v_y, v_b = v_x
    for name, f in feature.items():
        src, sign = turned.get(name, (name, 1.0))
        g = feature[src]
        np.testing.assert_allclose(cells(plane[f * z:(f + 1) * z], inside),
                                   sign * want[g * z:(g + 1) * z], atol=1e-5, err_msg=name)
    np.testing.assert_array_equal(frame.radar, radar)  # the original is untouched


def test_the_mirror_is_the_plane_motion_of_a_reflection():
    frame = sensor_frame(3)
    m = mirror_frame(frame, True, False)
    np.testing.assert_array_equal(m.lidar[:, 0], -frame.lidar[:, 0])
    np.testing.assert_array_equal(m.lidar[:, 1:], frame.lidar[:, 1:])
    vx = RADAR_COLUMNS.index("vx")
    np.testing.assert_array_equal(m.radar[:, vx], -frame.radar[:, vx])


def test_the_reference_camera_is_drawn_as_the_released_code_draws_it():
    out_hw = (224, 480)
    rng = lambda i: np.random.default_rng([0, 0, i])  # noqa: E731
    draws = [draw_augmentation(rng(i), TrainConfig(), 6, out_hw) for i in range(600)]
    picked = np.bincount([d.reference_camera for d in draws], minlength=6)
    # Cameras 1-5 about equally, never slot 0 (CAM_FRONT_LEFT): randint(1, len(cams)).
    assert picked[0] == 0 and picked[1:].min() > 90, picked
    for i, d in enumerate(draws[:50]):  # drawn last: the rest is what base_link drew
        ego = draw_augmentation(rng(i), TrainConfig(reference_frame="ego"), 6, out_hw)
        assert ego.reference_camera is None
        assert (ego.cameras, ego.flip_x, ego.flip_y) == (d.cameras, d.flip_x, d.flip_y)
    front = TrainConfig(reference_frame="front-camera")
    assert {draw_augmentation(rng(i), front, 6, out_hw).reference_camera
            for i in range(20)} == {FRONT}
    with pytest.raises(ValueError, match="a frame of 1 camera"):
        draw_augmentation(rng(0), TrainConfig(), 1, out_hw)


def test_a_random_camera_sample_is_that_cameras_plane_and_mirrors_on_top():
    cfg = preset("lite", modality="cl")
    frame = front_camera_frame(4)
    train = TrainConfig(**PLAIN | {"aug_bev_flip": 1.0})
    data = BevTrainingData([BevSample(frame, make_target(cfg.grid, boxes()), "t",
                                      boxes=boxes())], cfg, train, augment=True)
    draw = draw_augmentation(np.random.default_rng([0, 0, 0]), train, 6, cfg.image_hw)
    got = data[0]
    ego_T_plane = camera_plane_pose(frame.ego_T_cams, draw.reference_camera)
    M = np.diag([-1.0, -1.0, 1.0, 1.0]) @ invert_rigid(ego_T_plane)
    np.testing.assert_allclose(got["ego_T_cams"], M @ frame.ego_T_cams, atol=1e-5)
    from oebevseg_core.data.targets import boxes_in_frame
    from oebevseg_core.engine.augment import mirror_target

    want = mirror_target(make_target(cfg.grid, boxes_in_frame(boxes(), ego_T_plane)),
                         True, True)
    np.testing.assert_array_equal(got["vehicle"][0], want.vehicle)


def test_the_config_says_which_plane_and_older_runs_read_as_base_link():
    assert TrainConfig().reference_frame == "random-camera"  # the released code's
    assert TrainConfig().val_frame == "front-camera"
    assert TrainConfig(reference_frame="ego").val_frame == "ego"
    with pytest.raises(ValueError, match="reference_frame must be one of"):
        TrainConfig(reference_frame="camera")
    old = {k: v for k, v in TrainConfig().to_dict().items() if k != "reference_frame"}
    assert upgrade_saved(old)["reference_frame"] == "ego"
    assert trained_reference_frame({"train_config": old}) == "ego"
    assert trained_reference_frame({"train_config": TrainConfig().to_dict()}) == \
        "random-camera"
    assert trained_reference_frame({}) == "ego"  # an import, or a bare checkpoint
