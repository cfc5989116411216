"""Intrinsics under every image path, by projection. Known 3-D points are drawn as coloured
discs into a 1600 x 900 camera image with a nuScenes-like K; after each path (a JPEG decoded
at a reduction, training's resize/crop jitter, the training cache) the intrinsics it returns
must project every point onto its own disc in the image it returns. The expectation is the
point's colour, never a second run of the code under test."""

import cv2
import numpy as np
import pytest

from oebevseg_core.data.nuscenes_dataset import BevSample
from oebevseg_core.engine.augment import draw_augmentation
from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.engine.data import BevTrainingData, shrink_frame
from oebevseg_core.models import preset
from oebevseg_core.preprocess import decode_camera, decode_reduction, prepare_frame
from oebevseg_core.types import BevTarget, SensorFrame

HW = (900, 1600)
K = np.array([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
# Points in the camera's optical frame (x right, y down, z forward), one colour each.
POINTS = np.array([[0.0, 0.0, 20.0], [-4.0, 0.8, 15.0], [3.5, -1.0, 12.0], [-1.5, -2.0, 25.0],
                   [5.0, 1.5, 18.0], [-6.5, 1.2, 14.0], [1.2, 2.5, 16.0]])
COLOURS = np.array([(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0), (255, 0, 255),
                    (0, 255, 255), (255, 128, 0)], dtype=np.uint8)
RADIUS = 60  # pixels at full size: still several pixels at 1/8 and in the 480 x 224 input


def project(K, pts=POINTS) -> np.ndarray:
    uvw = pts @ np.asarray(K, dtype=np.float64).T
    return uvw[:, :2] / uvw[:, 2:]


def target_image() -> np.ndarray:
    img = np.full((*HW, 3), 40, dtype=np.uint8)
    for (u, v), c in zip(project(K), COLOURS):
        cv2.circle(img, (int(round(u)), int(round(v))), RADIUS, tuple(int(x) for x in c), -1)
    return img


def target_jpeg() -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(target_image(), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, 95])
    return buf.tobytes()


def assert_on_their_discs(rgb: np.ndarray, K_img, at_least: int = 4) -> int:
    """Every point K_img projects inside ``rgb`` (a margin from the border) shows its colour."""
    h, w = rgb.shape[:2]
    checked = 0
    for (u, v), colour in zip(project(K_img), COLOURS):
        x, y = int(round(u)), int(round(v))
        if not (2 <= x < w - 2 and 2 <= y < h - 2):
            continue
        got = rgb[y, x].astype(int)
        assert np.abs(got - colour).max() < 60, (f"point at ({u:.1f}, {v:.1f}) of a {w}x{h} "
                                                 f"image shows {got.tolist()}, not {colour}")
        checked += 1
    assert checked >= at_least, f"only {checked} points fell inside the {w}x{h} image"
    return checked


def disc_frame() -> SensorFrame:
    img = target_image()
    return SensorFrame(stamp_ns=0, images=np.stack([img] * 6), intrinsics=np.stack([K] * 6),
                       ego_T_cams=np.stack([np.eye(4)] * 6))


def test_the_target_itself():
    assert_on_their_discs(target_image(), K, at_least=len(POINTS))


@pytest.mark.parametrize("f", [1, 2, 4, 8])
def test_a_reduced_jpeg_decode_scales_its_intrinsics(f):
    data = target_jpeg()
    out_hw = (HW[0] // f, HW[1] // f)
    assert decode_reduction(HW, out_hw) == f  # the path under test really decodes at 1/f
    rgb, K_f = decode_camera(data, K, HW, out_hw)
    assert abs(rgb.shape[1] - HW[1] / f) <= 1 and abs(rgb.shape[0] - HW[0] / f) <= 1
    assert_on_their_discs(rgb, K_f, at_least=len(POINTS))
    # The same content as the full-size decode at the scaled position.
    full, K_1 = decode_camera(data, K, HW, None)
    for (u1, v1), (uf, vf) in zip(project(K_1), project(K_f)):
        a = full[int(round(v1)), int(round(u1))].astype(int)
        b = rgb[int(round(vf)), int(round(uf))].astype(int)
        assert np.abs(a - b).max() < 60


@pytest.mark.parametrize("crop", ["offset", "slack"])
def test_training_jitter_moves_the_intrinsics_with_the_crop(crop):
    """Zooms of 0.8-1.2 (below 1 with black around the image), crop offsets and mirrored
    images, drawn as training draws them, one per camera."""
    cfg = preset("cpu", modality="c")
    frame = disc_frame()
    train = TrainConfig(aug_crop=crop)
    flipped = small = 0
    for i in range(4):
        aug = draw_augmentation(np.random.default_rng([5, 0, i]), train, 6, cfg.image_hw)
        out = prepare_frame(frame, cfg, aug.cameras)
        for cam, place in enumerate(aug.cameras):
            img = (out["images"][cam].transpose(1, 2, 0) * 255).round().astype(np.uint8)
            assert img.shape[:2] == cfg.image_hw
            assert_on_their_discs(img, out["pix_T_cams"][cam], at_least=3)
            flipped += place.flip
            if place.zoom < 0.95 and crop == "offset":  # the picture no longer covers it all
                small += 1
                assert (img.reshape(-1, 3) == 0).all(axis=1).mean() > 0.05
    assert flipped >= 4 and (small >= 1 or crop == "slack")


def test_the_training_cache_keeps_intrinsics_for_its_shrunk_images():
    cfg = preset("cpu", modality="c")
    frame = disc_frame()
    small = shrink_frame(frame, cfg.image_hw, 1.2)
    assert small.image_hw[0] < HW[0] // 2  # it did shrink
    assert_on_their_discs(small.images[0], small.intrinsics[0], at_least=len(POINTS))

    grid = cfg.grid
    zeros = np.zeros(grid.shape)
    target = BevTarget(vehicle=zeros, visibility=zeros.astype(np.int64), center=zeros,
                       offset=np.zeros((2, *grid.shape)), instance=zeros.astype(np.int64))
    data = BevTrainingData([BevSample(frame, target, "token")], cfg, TrainConfig(),
                           augment=True)
    data.fill_cache()
    cached = data.sample(0).frame
    assert cached.image_hw == small.image_hw
    for cam in range(6):
        assert_on_their_discs(cached.images[cam], cached.intrinsics[cam], at_least=len(POINTS))
    # ... and the inputs trained on from the cache still project onto the discs.
    out = data[0]
    img = (out["images"][0].transpose(1, 2, 0) * 255).round().astype(np.uint8)
    assert_on_their_discs(img, out["pix_T_cams"][0], at_least=3)
