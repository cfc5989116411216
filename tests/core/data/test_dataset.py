"""The devkit-backed dataset yields SensorFrame + BevTarget in keyframe base_link."""

import json
import shutil

import numpy as np
import pytest
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility, transform_matrix
from pyquaternion import Quaternion

from oebevseg_core.data import (
    DatasetError,
    NuScenesBevDataset,
    RadarFilter,
    RadarReading,
    load_nuscenes,
)
from oebevseg_core.data.nuscenes_dataset import split_scene_names
from oebevseg_core.geometry import invert_rigid, transform_points
from oebevseg_core.types import CAMERA_ORDER


@pytest.fixture(scope="module")
def train(synth_root, nusc):
    return NuScenesBevDataset(synth_root, "v1.0-mini", "train", nusc=nusc)


def test_scene_split_comes_from_the_dataset(train, nusc):
    val = NuScenesBevDataset(nusc.dataroot, "v1.0-mini", "val", nusc=nusc)
    assert len(train) == 3 and len(val) == 3
    assert {s for _, s in train.samples}.isdisjoint({s for _, s in val.samples})


def test_frame_shapes_and_types(train):
    s = train[0]
    f = s.frame
    assert f.images.shape == (6, 270, 480, 3) and f.images.dtype == np.uint8
    assert f.intrinsics.shape == (6, 3, 3) and f.ego_T_cams.shape == (6, 4, 4)
    assert f.lidar.dtype == np.float32 and f.lidar.shape[1] == 4 and len(f.lidar) > 1000
    assert f.radar.dtype == np.float32 and f.radar.shape[1] == 19
    assert np.all(f.radar[:, 18] > -0.05) and np.all(f.radar[:, 18] < 0.3)  # 3 sweeps, 13 Hz
    assert s.target.vehicle.shape == (200, 200) and s.target.vehicle.sum() > 0
    assert f.stamp_ns == train.nusc.get("sample", s.sample_token)["timestamp"] * 1000


def test_camera_extrinsics_agree_with_devkit_boxes(train):
    """Our base_link box -> camera via ego_T_cam equals the devkit's box in that camera."""
    nusc = train.nusc
    s = train[1]
    sample = nusc.get("sample", s.sample_token)
    ann_tokens = [t for t in sample["anns"]
                  if nusc.get("sample_annotation", t)["category_name"].startswith("vehicle.")]
    for i, cam in enumerate(CAMERA_ORDER):
        _, boxes, K = nusc.get_sample_data(sample["data"][cam], box_vis_level=BoxVisibility.NONE)
        np.testing.assert_allclose(K, s.frame.intrinsics[i])
        by_token = {b.token: b for b in boxes}
        cam_T_ego = invert_rigid(s.frame.ego_T_cams[i])
        for tok, ebox in zip(ann_tokens, s.boxes):
            ours = transform_points(cam_T_ego, np.asarray([ebox.center]))[0]
            np.testing.assert_allclose(ours, by_token[tok].center, atol=1e-6)


def test_lidar_points_are_in_keyframe_base_link(train):
    nusc = train.nusc
    s = train[0]
    sd = nusc.get("sample_data", nusc.get("sample", s.sample_token)["data"]["LIDAR_TOP"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    pc = LidarPointCloud.from_file(str(train._path(sd)))
    pc.transform(transform_matrix(cs["translation"], Quaternion(cs["rotation"])))
    np.testing.assert_allclose(s.frame.lidar[:, :3], pc.points[:3].T, atol=1e-4)
    # The ground is at z = 0 in the ego frame: most low points sit there.
    low = s.frame.lidar[np.abs(s.frame.lidar[:, 2]) < 0.3]
    assert len(low) > 0.3 * len(s.frame.lidar)


def test_multisweep_and_radar_filters(synth_root, nusc):
    one = NuScenesBevDataset(synth_root, "v1.0-mini", "train", nusc=nusc, lidar_sweeps=1,
                             radar_sweeps=1)
    many = NuScenesBevDataset(synth_root, "v1.0-mini", "train", nusc=nusc, lidar_sweeps=5,
                              radar_sweeps=3, radar=RadarReading(RadarFilter.all_states()))
    a, b = one[1].frame, many[1].frame
    assert len(b.lidar) > 4 * len(a.lidar)
    assert len(b.radar) > len(a.radar)
    # Default devkit filters keep only valid (invalid_state 0), unambiguous (3) returns.
    assert set(np.unique(a.radar[:, 14])) <= {0} and set(np.unique(a.radar[:, 11])) <= {3}
    assert (b.radar[:, 14] != 0).any()


def test_the_close_range_cut_is_the_devkits_square():
    pts = np.zeros((5, 18))
    pts[:, 0:2] = [[2.0, 2.1], [2.3, 0.0], [0.0, -2.3], [-2.1, -2.1], [-2.2, 0.0]]
    pts[:, 14] = 0  # valid, unambiguous, dynamic: no state filter drops these
    pts[:, 11] = 3
    kept = RadarReading(min_distance_m=2.2).keep(pts)
    np.testing.assert_array_equal(kept[:, :2], [[2.3, 0.0], [0.0, -2.3], [-2.2, 0.0]])
    assert len(RadarReading().keep(pts)) == 5


def test_radar_velocities_are_rotated_into_base_link(synth_root, nusc):
    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "train", nusc=nusc, radar_sweeps=1)
    r = ds[0].frame.radar
    moving = r[np.hypot(r[:, 8], r[:, 9]) > 1.0]
    assert len(moving) > 0  # the seed-3 world has moving traffic in front of the radars
    # Compensated velocity is radial: parallel to the position seen from the radar, and
    # traffic moves along the street, which runs along base_link x.
    assert np.median(np.abs(moving[:, 8]) / np.hypot(moving[:, 8], moving[:, 9])) > 0.8


def test_missing_file_wrong_version_and_corrupt_table_are_named(synth_root, tmp_path):
    with pytest.raises(DatasetError, match="v1.0-trainval.*versions present.*v1.0-mini"):
        load_nuscenes(synth_root, "v1.0-trainval")
    bad = tmp_path / "copy"
    shutil.copytree(synth_root / "v1.0-mini", bad / "v1.0-mini")
    (bad / "v1.0-mini" / "ego_pose.json").write_text('[{"token": ')
    with pytest.raises(DatasetError, match="ego_pose.json"):
        load_nuscenes(bad, "v1.0-mini")
    (bad / "v1.0-mini" / "ego_pose.json").unlink()
    with pytest.raises(DatasetError, match="missing nuScenes table .*ego_pose.json"):
        load_nuscenes(bad, "v1.0-mini")
    shutil.copy(synth_root / "v1.0-mini" / "ego_pose.json", bad / "v1.0-mini")
    (bad / "maps").mkdir()
    for m in (synth_root / "maps").iterdir():
        shutil.copy(m, bad / "maps")
    ds = NuScenesBevDataset(bad, "v1.0-mini", "train")
    with pytest.raises(DatasetError, match="missing sensor file .*CAM_FRONT_LEFT"):
        ds[0]


def test_devkit_splits_are_used_for_real_nuscenes(synth_root, tmp_path, nusc):
    copy = tmp_path / "real_like"
    shutil.copytree(synth_root / "v1.0-mini", copy / "v1.0-mini")
    (copy / "v1.0-mini" / "scene_splits.json").unlink()

    class Fake:
        dataroot, version = str(copy), "v1.0-mini"

    names = split_scene_names(Fake(), "train")
    assert "scene-0061" in names and len(names) == 8
    assert json.loads((synth_root / "v1.0-mini" / "scene_splits.json").read_text())["val"]
