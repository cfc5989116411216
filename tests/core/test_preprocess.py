"""The one preprocessing path: resize/crop with intrinsics that follow, point rasters."""

import numpy as np

from oebevseg_core.geometry import invert_rigid, project_points, transform_points
from oebevseg_core.grid import BevGrid
from oebevseg_core.models import preset
from oebevseg_core.preprocess import collate, prepare_frame, resize_crop_plan
from oebevseg_core.rasterize import rasterize_lidar, rasterize_radar
from oebevseg_core.rig import build_rig
from oebevseg_core.types import RADAR_COLUMNS, SensorFrame


def frame_with_dot(point_ego):
    """Six 1600x900 images, each with a white dot where ``point_ego`` projects."""
    rig = build_rig(1600, 900)[:6]
    images = np.zeros((6, 900, 1600, 3), np.uint8)
    K = np.stack([m.intrinsic for m in rig])
    E = np.stack([m.ego_T_sensor for m in rig])
    for i in range(6):
        uv, z = project_points(K[i], transform_points(invert_rigid(E[i]), point_ego[None]))
        if z[0] > 0 and 0 <= uv[0, 0] < 1600 and 0 <= uv[0, 1] < 900:
            u, v = np.round(uv[0]).astype(int)
            images[i, v - 6:v + 7, u - 6:u + 7] = 255
    return SensorFrame(stamp_ns=1, images=images, intrinsics=K, ego_T_cams=E)


def test_plan_matches_simplebev_style_resize_then_top_crop():
    assert resize_crop_plan((900, 1600), (448, 800)) == (0.5, (450, 800), (0, 2))


def test_intrinsics_follow_the_pixels():
    p = np.array([12.0, 1.0, 0.8])
    frame = frame_with_dot(p)
    cfg = preset("tiny")
    out = prepare_frame(frame, cfg)
    assert out["images"].shape == (6, 3, *cfg.image_hw) and out["images"].dtype == np.float32
    i = 1  # CAM_FRONT
    uv, _ = project_points(out["pix_T_cams"][i].astype(float),
                           transform_points(invert_rigid(out["ego_T_cams"][i].astype(float)),
                                            p[None]))
    img = out["images"][i, 0]
    rows, cols = np.nonzero(img > 0.5)  # the dot, a few pixels wide at this scale
    assert rows.size and abs(cols.mean() - uv[0, 0]) <= 1.0 and abs(rows.mean() - uv[0, 1]) <= 1.0


def test_point_rasters_follow_the_grid():
    grid = BevGrid()
    radar = np.zeros((2, len(RADAR_COLUMNS)), np.float32)
    radar[:, :3] = [[10.2, -3.1, 0.5], [10.3, -3.2, 0.6]]  # same voxel
    radar[:, 5] = [4.0, 8.0]  # rcs
    r = rasterize_radar(grid, radar)
    assert r.shape == (16 * 8, 200, 200)
    row, col = grid.xy_to_cell(10.2, -3.1)
    zb = grid.z_to_bin(0.5)
    rcs_channel = (5 - 3) * grid.z_bins + zb
    assert r[rcs_channel, row, col] == 6.0 and np.count_nonzero(r[rcs_channel]) == 1
    lid = rasterize_lidar(grid, np.array([[0.1, 0.1, -4.9, 1.0], [80, 0, 0, 1]], np.float32))
    assert lid.shape == (8, 200, 200) and lid.sum() == 1 and lid[0, 100, 100] == 1
    assert rasterize_radar(grid, None).sum() == 0
    assert rasterize_lidar(grid, np.zeros((0, 4))).sum() == 0


def test_collate_stacks_a_batch():
    cfg = preset("tiny", modality="cl")
    f = frame_with_dot(np.array([12.0, 1.0, 0.8]))
    f.lidar = np.zeros((0, 4), np.float32)
    batch = collate([prepare_frame(f, cfg)] * 2)
    assert batch["images"].shape == (2, 6, 3, *cfg.image_hw)
    assert batch["points_bev"].shape == (2, 8, 200, 200)
