"""Convention oracles (issue: tests that catch convention bugs): expectations from the devkit
and from files read here, never from the code under test."""

import cv2
import numpy as np
from nuscenes.utils.geometry_utils import transform_matrix
from pyquaternion import Quaternion

from oebevseg_core.data import NuScenesBevDataset
from oebevseg_core.rig_yaml import load_rig
from oebevseg_core.types import CAMERA_ORDER


def test_each_image_slot_holds_its_own_camera(synth_root, nusc):
    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "train", use_lidar=False,
                            use_radar=False, nusc=nusc)
    for i in range(len(ds)):
        token = ds.samples[i][0]
        frame, _ = ds.frame_and_boxes(token)
        sample = nusc.get("sample", token)
        for k, cam in enumerate(CAMERA_ORDER):
            path = nusc.get_sample_data_path(sample["data"][cam])
            want = cv2.cvtColor(cv2.imread(path), cv2.COLOR_BGR2RGB)
            np.testing.assert_array_equal(frame.images[k], want, err_msg=cam)


def test_every_rig_camera_is_the_devkit_s_calibration(bags_dir, nusc):
    scene = next(s for s in nusc.scene if s["name"] == "scene-0001")
    sample = nusc.get("sample", scene["first_sample_token"])
    rig = load_rig(bags_dir / "scene-0001.rig.yaml")
    for cam, model in zip(CAMERA_ORDER, rig.cameras):
        assert model.channel == cam
        sd = nusc.get("sample_data", sample["data"][cam])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        np.testing.assert_allclose(model.pix_T_cam, np.array(cs["camera_intrinsic"]),
                                   rtol=0, atol=1e-9, err_msg=cam)
        T = transform_matrix(cs["translation"], Quaternion(cs["rotation"]))
        np.testing.assert_allclose(model.ego_T_cam, T, rtol=0, atol=1e-9, err_msg=cam)
        assert (model.width, model.height) == (sd["width"], sd["height"])
