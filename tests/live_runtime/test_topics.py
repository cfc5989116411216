"""The sensors a model needs, checked in one place for the node's start and eval-bag's bags."""

import numpy as np

from live_runtime.topics import LiveTopics, missing_sensor
from oebevseg_core.models.config import Modality
from oebevseg_core.types import CameraModel, CameraRig

CAMERAS = {"front": "/front/image"}
INFOS = {"front": "/front/camera_info"}


def rig(lidar: bool, radars: tuple[str, ...] = ()) -> CameraRig:
    cam = CameraModel("front", 160, 90, np.eye(3), np.eye(4))
    return CameraRig((cam,), np.eye(4) if lidar else None, {r: np.eye(4) for r in radars})


def test_a_lidar_model_needs_a_mounting_and_a_topic():
    with_lidar = LiveTopics(CAMERAS, INFOS, lidar="/points")
    assert missing_sensor(Modality("cl"), with_lidar, rig(lidar=True)) is None
    assert missing_sensor(Modality("cl"), with_lidar, None) is None  # calibrated from TF
    assert missing_sensor(Modality("cl"), with_lidar, rig(lidar=False), "the rig r.yaml") == \
        "a camera + LiDAR model needs LiDAR, but the rig r.yaml has no LiDAR mounting"
    assert missing_sensor(Modality("cl"), LiveTopics(CAMERAS, INFOS), rig(lidar=True)) == \
        "a camera + LiDAR model needs LiDAR, but there is no LiDAR topic"


def test_a_radar_model_needs_mountings_and_topics_and_a_camera_model_nothing():
    radar = LiveTopics(CAMERAS, INFOS, radars={"RADAR_FRONT": "/RADAR_FRONT"})
    assert missing_sensor(Modality("cr"), radar, rig(False, ("RADAR_FRONT",))) is None
    assert missing_sensor(Modality("cr"), radar, rig(False)) == \
        "a camera + radar model needs radar, but the rig has no radar mounting"
    assert missing_sensor(Modality("cr"), LiveTopics(CAMERAS, INFOS), None) == \
        "a camera + radar model needs radar, but there is no radar topic"
    assert missing_sensor(Modality("cr"), LiveTopics(CAMERAS, INFOS), None,
                          radar_topics="/RADAR_*") == \
        "a camera + radar model needs radar, but there is no radar topic (/RADAR_*)"
    assert missing_sensor(Modality("c"), LiveTopics(CAMERAS, INFOS), rig(False)) is None
