"""Bags made from the synthetic world's for tests: a copy whose /tf_static mounts the sensors
elsewhere (another car's calibration, same recording)."""

from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer

from bags.typestore import TYPESTORE


def recalibrated_copy(src: Path, dst: Path, shift_m: dict[str, tuple[float, float, float]]
                      ) -> Path:
    """``src`` rewritten to ``dst`` with each named frame's /tf_static translation moved by
    ``shift_m[frame]``; every other message as it was."""
    with AnyReader([src], default_typestore=TYPESTORE) as r, \
            Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {c.id: w.add_connection(c.topic, c.msgtype, typestore=TYPESTORE,
                                        offered_qos_profiles=c.ext.offered_qos_profiles)
                 for c in r.connections}
        for c, t, raw in r.messages():
            if c.topic == "/tf_static":
                msg = r.deserialize(raw, c.msgtype)
                for tr in msg.transforms:
                    d = shift_m.get(tr.child_frame_id)
                    if d is not None:
                        v = tr.transform.translation
                        v.x, v.y, v.z = np.add((v.x, v.y, v.z), d).tolist()
                raw = TYPESTORE.serialize_cdr(msg, c.msgtype)
            w.write(conns[c.id], t, raw)
    return dst


# A robot that is not nuScenes': five cameras of its own names (CAM_BACK left out), on
# Autoware-like topics, each mounted 0.3 m higher and with a 10 % longer focal length; the
# LiDAR on its own topic and frame.
OTHER_ROBOT = {"CAM_FRONT": "front", "CAM_FRONT_LEFT": "front_left",
               "CAM_FRONT_RIGHT": "front_right", "CAM_BACK_LEFT": "back_left",
               "CAM_BACK_RIGHT": "back_right"}
OTHER_CAMERA_TOPIC = "/sensing/camera/{camera}/image_raw/compressed"
OTHER_INFO_TOPIC = "/sensing/camera/{camera}/camera_info"
OTHER_LIDAR_TOPIC = "/sensing/lidar/top/points"


def other_robot_copy(src: Path, dst: Path) -> Path:
    """``src`` (a converted bag) rewritten as OTHER_ROBOT's recording: its five cameras'
    images and camera_infos renamed (topics and frames), their mountings raised 0.3 m and
    their focal lengths made 10 % longer, the LiDAR renamed; the rest as it was (the sixth
    camera dropped)."""
    renamed = {f"{c}_optical": f"{n}_camera_optical" for c, n in OTHER_ROBOT.items()}
    renamed["LIDAR_TOP"] = "lidar_top"
    topics = {"/LIDAR_TOP": OTHER_LIDAR_TOPIC}
    for cam, name in OTHER_ROBOT.items():
        topics[f"/{cam}/image_rect_compressed"] = OTHER_CAMERA_TOPIC.format(camera=name)
        topics[f"/{cam}/camera_info"] = OTHER_INFO_TOPIC.format(camera=name)
    dropped = {"/CAM_BACK/image_rect_compressed", "/CAM_BACK/camera_info"}
    with AnyReader([src], default_typestore=TYPESTORE) as r, \
            Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {c.id: w.add_connection(topics.get(c.topic, c.topic), c.msgtype,
                                        typestore=TYPESTORE,
                                        offered_qos_profiles=c.ext.offered_qos_profiles)
                 for c in r.connections if c.topic not in dropped}
        for c, t, raw in r.messages():
            if c.topic in dropped:
                continue
            if c.topic == "/tf_static":
                msg = r.deserialize(raw, c.msgtype)
                for tr in msg.transforms:
                    if tr.child_frame_id.endswith("_optical"):
                        tr.transform.translation.z += 0.3
                    tr.child_frame_id = renamed.get(tr.child_frame_id, tr.child_frame_id)
                raw = TYPESTORE.serialize_cdr(msg, c.msgtype)
            elif c.topic in topics:
                msg = r.deserialize(raw, c.msgtype)
                msg.header.frame_id = renamed[msg.header.frame_id]
                if c.topic.endswith("/camera_info"):
                    k, p = msg.k.copy(), msg.p.copy()  # fx, fy
                    k[[0, 4]] *= 1.1
                    p[[0, 5]] *= 1.1
                    msg.k, msg.p = k, p
                raw = TYPESTORE.serialize_cdr(msg, c.msgtype)
            w.write(conns[c.id], t, raw)
    return dst
