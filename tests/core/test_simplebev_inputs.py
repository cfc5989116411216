"""SimpleBEV's input preparation, checked by hand and against PIL (its loader's resize)."""

from __future__ import annotations

import numpy as np
from PIL import Image

from oebevseg_core.grid import BevGrid
from oebevseg_core.models.config import preset
from oebevseg_core.preprocess import prepare_frame
from oebevseg_core.simplebev_inputs import resize_nearest, scaled_intrinsics, voxelize_radar
from oebevseg_core.types import RADAR_COLUMNS, RADAR_FEATURES, SensorFrame


def test_resize_is_pils_nearest():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (900, 1600, 3), dtype=np.uint8)
    ours = resize_nearest(img, (448, 800))
    pil = np.asarray(Image.fromarray(img).resize((800, 448), Image.NEAREST))
    assert np.array_equal(ours, pil)
    # By hand: output row 10 reads input row floor(10.5 * 900 / 448) = 21, column 7 reads 15.
    assert np.array_equal(ours[10, 7], img[21, 15])


def test_intrinsics_scale_without_a_half_pixel():
    K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    got = scaled_intrinsics(K, (900, 1600), (448, 800))
    assert np.allclose(got, [[633.2, 0, 408.15], [0, 1266.4 * 448 / 900, 491.5 * 448 / 900],
                             [0, 0, 1]])


def _frame(radar=None):
    cfg = preset("simplebev_rad")
    ego_T_cams = np.tile(np.eye(4), (6, 1, 1))
    # CAM_FRONT 1.5 m up, 1.7 m forward, optical axes: x right, y down, z forward.
    R = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)
    ego_T_cams[1, :3, :3], ego_T_cams[1, :3, 3] = R, (1.7, 0.0, 1.5)
    K = np.tile(np.array([[800.0, 0, 800], [0, 800, 450], [0, 0, 1]]), (6, 1, 1))
    frame = SensorFrame(stamp_ns=0, images=np.zeros((6, 900, 1600, 3), np.uint8),
                        intrinsics=K, ego_T_cams=ego_T_cams, radar=radar)
    return cfg, frame


def test_a_radar_point_by_hand():
    # 20.1 m ahead of base_link, 3.1 m to its left, 0.4 m up. In CAM_FRONT: x = 3.1 right is
    # -3.1, y down = 1.5 - 0.4 = 1.1, z forward = 20.1 - 1.7 = 18.4. SimpleBEV's grid: x from
    # -50 in 0.5 m voxels -> (-3.1 + 50) / 0.5 - 0.5 = 93.3 -> 93; y from -5 + 1 = -4 in
    # 1.25 m -> (1.1 + 4) / 1.25 - 0.5 = 3.58 -> 4; z from -50 -> (18.4 + 50) / 0.5 - 0.5 =
    # 136.3 -> 136.
    pt = np.zeros((1, len(RADAR_COLUMNS)), np.float32)
    pt[0, :3] = (20.1, 3.1, 0.4)
    pt[0, 3:] = np.arange(1, len(RADAR_FEATURES) + 1)
    cfg, frame = _frame(pt)
    bev = prepare_frame(frame, cfg)["points_bev"]
    ny = cfg.grid.z_bins
    assert bev.shape == (len(RADAR_FEATURES) * ny, 200, 200)
    nz = np.argwhere(bev)
    assert {(r, c) for _, r, c in nz} == {(136, 93)}
    for f in range(len(RADAR_FEATURES)):
        assert bev[f * ny + 4, 136, 93] == f + 1  # channel f * Y + y
    assert np.count_nonzero(bev) == len(RADAR_FEATURES)


def test_radar_outside_and_at_the_camera_is_dropped():
    pts = np.zeros((3, len(RADAR_COLUMNS)), np.float32)
    pts[:, 3:] = 1.0
    pts[0, :3] = (1.7, 0.0, 1.5)  # the camera's origin
    pts[1, :3] = (80.0, 0.0, 0.0)  # past the grid
    pts[2, :3] = (10.0, 0.0, 7.0)  # above it (y = -5.5 < -4)
    cfg, frame = _frame(pts)
    assert not prepare_frame(frame, cfg)["points_bev"].any()
    assert not voxelize_radar(BevGrid(), (0.0, 1.0, 0.0), None, np.eye(4)).any()


def test_prepared_images_and_calibration():
    cfg, frame = _frame()
    img = np.random.default_rng(1).integers(0, 256, (6, 900, 1600, 3), dtype=np.uint8)
    from dataclasses import replace
    frame = replace(frame, images=img)
    out = prepare_frame(frame, cfg)
    assert out["images"].shape == (6, 3, 448, 800)
    assert out["images"][2, 1, 10, 7] == np.float32(img[2, 21, 15, 1]) / np.float32(255)
    assert np.allclose(out["pix_T_cams"][0], scaled_intrinsics(frame.intrinsics[0],
                                                               (900, 1600), (448, 800)))


def test_the_whole_jpeg_decode_is_pils(synth_root):
    """SimpleBEV opens images with PIL; the SimpleBEV presets decode whole (decode_hw None)
    through OpenCV, which gives PIL's pixels exactly (both libjpeg, the same IDCT)."""
    from oebevseg_core.preprocess import decode_camera

    assert preset("simplebev_rgb").decode_hw is None
    files = sorted((synth_root / "samples").glob("CAM_*/*.jpg"))[:12]
    assert len(files) == 12
    K = np.eye(3)
    for f in files:
        theirs = np.asarray(Image.open(f).convert("RGB"))
        ours, _ = decode_camera(f.read_bytes(), K, theirs.shape[:2], None, 1.0)
        np.testing.assert_array_equal(ours, theirs, err_msg=f.name)
