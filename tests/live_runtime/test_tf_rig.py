"""A set's rig from the TF tree and camera_info: mountings by each message's frame_id, and
the errors that drop a set naming its camera."""

import numpy as np
import pytest

from live_runtime.tf_buffer import TfBuffer
from live_runtime.tf_rig import rig_from_tf
from msg_adapters.camera_info import make_camera_info
from msg_adapters.errors import MessageError
from msg_adapters.image import make_compressed_image
from oebevseg_core.types import CAMERA_ORDER

K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])


def _set(lookup, frames=None, info_frames=None):
    frames = frames or {c: f"{c}_optical" for c in CAMERA_ORDER}
    info_frames = info_frames or frames
    images = {c: make_compressed_image(lookup, b"\xff\xd8\xff\xd9", "jpeg", 5, frames[c])
              for c in CAMERA_ORDER}
    infos = {c: make_camera_info(lookup, K, 64, 48, 5, info_frames[c]) for c in CAMERA_ORDER}
    return images, infos


@pytest.fixture
def tf():
    tf = TfBuffer()
    for i, c in enumerate(CAMERA_ORDER):
        tf.set_static("base_link", f"{c}_optical", (float(i), 0.0, 1.5), (1.0, 0, 0, 0))
    return tf


def test_each_camera_is_mounted_by_its_own_frame(lookup, tf):
    rig = rig_from_tf(tf, "base_link", CAMERA_ORDER, *_set(lookup))
    for i, cam in enumerate(rig.cameras):
        assert cam.ego_T_cam[0, 3] == float(i) and (cam.width, cam.height) == (64, 48)
        np.testing.assert_array_equal(cam.pix_T_cam, K)


def test_an_unknown_frame_or_a_disagreeing_camera_info_names_the_camera(lookup, tf):
    frames = {c: f"{c}_optical" for c in CAMERA_ORDER} | {"CAM_BACK": "somewhere"}
    with pytest.raises(MessageError, match="CAM_BACK: frame 'somewhere' is not in the TF"):
        rig_from_tf(tf, "base_link", CAMERA_ORDER, *_set(lookup, frames, frames))
    with pytest.raises(MessageError, match="CAM_BACK: the image is in frame 'somewhere' but "
                                           "its camera_info in 'CAM_BACK_optical'"):
        rig_from_tf(tf, "base_link", CAMERA_ORDER, *_set(lookup, frames, {c: f"{c}_optical"
                                                            for c in CAMERA_ORDER}))
    images, infos = _set(lookup)
    del infos["CAM_FRONT"]
    with pytest.raises(MessageError, match="CAM_FRONT: no camera_info received yet"):
        rig_from_tf(tf, "base_link", CAMERA_ORDER, images, infos)
