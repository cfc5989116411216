"""Converted bags read back by rosbags, the mcap library and rclpy, equal to the source."""

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap_ros2.reader import read_ros2_messages
from nuscenes.utils.data_classes import LidarPointCloud, RadarPointCloud
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader

from bags import convert as conv
from bags import scene_messages
from bags.convert import GT_TOPIC, convert, convert_scene, image_topic, info_topic
from bags.typestore import TYPESTORE
from msg_adapters.common import rclpy_lookup, stamp_to_ns
from msg_adapters.grid import occupancy_to_array
from msg_adapters.image import compressed_to_rgb
from msg_adapters.msg_types import (
    T_CAMERA_INFO,
    T_COMPRESSED_IMAGE,
    T_DETECTION3D_ARRAY,
    T_OCCUPANCY_GRID,
    T_ODOMETRY,
    T_POINT_CLOUD2,
    T_TF_MESSAGE,
)
from msg_adapters.pointcloud2 import pointcloud2_to_array
from oebevseg_core.data import NuScenesBevDataset
from oebevseg_core.data.targets import make_target
from oebevseg_core.grid import BevGrid
from oebevseg_core.rig_yaml import RigError, load_rig
from oebevseg_core.types import CAMERA_ORDER, RADAR_CHANNELS


def read_all(bag: Path):
    with AnyReader([bag], default_typestore=TYPESTORE) as r:
        return [(c.topic, c.msgtype, t, r.deserialize(raw, c.msgtype), raw)
                for c, t, raw in r.messages()]


def sd_by_stamp(nusc, channel):
    return {sd["timestamp"] * 1000: sd for sd in nusc.sample_data if sd["channel"] == channel}


def test_topics_counts_and_stamps(bags_dir, nusc):
    bag = bags_dir / "scene-0001"
    msgs = read_all(bag)
    counts = Counter(m[0] for m in msgs)
    for cam in CAMERA_ORDER:
        assert counts[image_topic(cam)] == 3 and counts[info_topic(cam)] == 3
    assert counts["/LIDAR_TOP"] == 21  # 3 keyframes, 20 Hz sweeps between
    assert all(counts[f"/{r}"] >= 6 for r in RADAR_CHANNELS)
    assert counts[GT_TOPIC] == 3 and counts["/tf_static"] == 1 and counts["/tf"] > 40
    for topic, _, t, msg, _ in msgs:
        stamp = stamp_to_ns(msg.header.stamp) if hasattr(msg, "header") else stamp_to_ns(
            msg.transforms[0].header.stamp)
        if topic != "/tf_static":
            assert stamp == t, topic  # log time = header stamp
    times = [m[2] for m in msgs]
    assert times == sorted(times)


def test_content_equals_the_nuscenes_source(bags_dir, nusc):
    root = Path(nusc.dataroot)
    for topic, msgtype, t, msg, _ in read_all(bags_dir / "scene-0001"):
        if msgtype == T_COMPRESSED_IMAGE:
            cam = topic.split("/")[1]
            sd = sd_by_stamp(nusc, cam)[t]
            assert bytes(msg.data) == (root / sd["filename"]).read_bytes()  # JPEG as-is
            assert msg.header.frame_id == f"{cam}_optical" and msg.format == "jpeg"
        elif msgtype == T_CAMERA_INFO:
            cam = topic.split("/")[1]
            sd = sd_by_stamp(nusc, cam)[t]
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            np.testing.assert_array_equal(np.asarray(msg.k).reshape(3, 3),
                                          cs["camera_intrinsic"])
            P = np.asarray(msg.p).reshape(3, 4)
            np.testing.assert_array_equal(P[:, :3], cs["camera_intrinsic"])
            assert not P[:, 3].any() and not np.asarray(msg.d).any()
        elif topic == "/LIDAR_TOP":
            sd = sd_by_stamp(nusc, "LIDAR_TOP")[t]
            pts = pointcloud2_to_array(msg)
            ref = np.fromfile(root / sd["filename"], dtype="<f4").reshape(-1, 5)
            for i, f in enumerate(("x", "y", "z", "intensity", "ring")):
                np.testing.assert_array_equal(pts[f], ref[:, i])
            dev = LidarPointCloud.from_file(str(root / sd["filename"])).points
            np.testing.assert_array_equal(pts["x"], dev[0])
        elif topic.startswith("/RADAR_"):
            ch = topic[1:]
            sd = sd_by_stamp(nusc, ch)[t]
            pts = pointcloud2_to_array(msg)
            assert msg.point_step == 43 and len(msg.fields) == 18
            allst = list(range(18))
            dev = RadarPointCloud.from_file(str(root / sd["filename"]), allst, allst, allst)
            if dev.nbr_points():
                for i, f in enumerate(pts.dtype.names):
                    np.testing.assert_allclose(pts[f].astype(float), dev.points[i])


def test_transforms_equal_the_devkit(bags_dir, nusc):
    msgs = read_all(bags_dir / "scene-0001")
    static = [m for m in msgs if m[0] == "/tf_static"][0][3]
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    by_child = {tr.child_frame_id: tr for tr in static.transforms}
    assert len(by_child) == 12
    for ch, sd_tok in sample["data"].items():
        sd = nusc.get("sample_data", sd_tok)
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        tr = by_child[scene_messages.frame_id(ch, sd["sensor_modality"])]
        assert tr.header.frame_id == "base_link"
        r = tr.transform.rotation
        np.testing.assert_allclose([tr.transform.translation.x, tr.transform.translation.y,
                                    tr.transform.translation.z], cs["translation"])
        np.testing.assert_allclose([r.w, r.x, r.y, r.z], cs["rotation"])
    poses = {p["timestamp"] * 1000: p for p in nusc.ego_pose}
    for topic, _, t, msg, _ in msgs:
        if topic == "/tf":
            tr = msg.transforms[0]
            assert (tr.header.frame_id, tr.child_frame_id) == ("map", "base_link")
            np.testing.assert_allclose([tr.transform.translation.x, tr.transform.translation.y],
                                       poses[t]["translation"][:2])


def test_ground_truth_grid_is_the_training_target(bags_dir, nusc, synth_root):
    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "train", nusc=nusc)
    lidar_key = {nusc.get("sample_data", s["data"]["LIDAR_TOP"])["timestamp"] * 1000: s
                 for s in nusc.sample}
    n = 0
    for topic, _, t, msg, _ in read_all(bags_dir / "scene-0001"):
        if topic != GT_TOPIC:
            continue
        values, info = occupancy_to_array(msg)
        sample = lidar_key[t]
        target = make_target(BevGrid(), ds.vehicle_boxes(sample, ds.ego_T_global(sample)))
        np.testing.assert_array_equal(values // scene_messages.GT_SCALE, target.visibility)
        np.testing.assert_array_equal(values > 0, target.vehicle > 0)
        assert (info.xmin, info.ymin, info.resolution) == (-50.0, -50.0, 0.5)
        assert msg.header.frame_id == "base_link"
        n += 1
    assert n == 3


def test_mcap_library_decodes_every_message(bags_dir):
    mcap = next((bags_dir / "scene-0001").glob("*.mcap"))
    ours = Counter(m[0] for m in read_all(bags_dir / "scene-0001"))
    seen = Counter()
    for m in read_ros2_messages(str(mcap)):
        seen[m.channel.topic] += 1
        assert m.log_time_ns > 0 and m.ros_msg is not None
        if m.channel.topic == "/CAM_FRONT/image_rect_compressed":
            assert compressed_to_rgb(m.ros_msg).shape == (270, 480, 3)
    assert seen == ours


def test_rclpy_deserialises_every_message_type_it_has(bags_dir):
    """rclpy reads every type of the bag: those the ROS wheels ship, and tf2_msgs and
    vision_msgs as the set-up step built them."""
    types_checked = set()
    for _, msgtype, t, msg, raw in read_all(bags_dir / "scene-0001"):
        out = deserialize_message(bytes(raw), rclpy_lookup(msgtype))
        header = out.transforms[0].header if msgtype.startswith("tf2_msgs/") else out.header
        if msgtype != T_TF_MESSAGE or header.frame_id == "map":  # /tf: the pose
            assert stamp_to_ns(header.stamp) == t
        if msgtype == T_POINT_CLOUD2:
            np.testing.assert_array_equal(pointcloud2_to_array(out)["x"],
                                          pointcloud2_to_array(msg)["x"])
        types_checked.add(msgtype)
    assert types_checked == {T_COMPRESSED_IMAGE, T_CAMERA_INFO,
                             T_POINT_CLOUD2, T_OCCUPANCY_GRID,
                             T_ODOMETRY, T_TF_MESSAGE,
                             T_DETECTION3D_ARRAY}


def test_rig_yaml_beside_each_bag(bags_dir, nusc, tmp_path):
    rig = load_rig(bags_dir / "scene-0001.rig.yaml")
    assert [c.channel for c in rig.cameras] == list(CAMERA_ORDER)
    assert rig.grid == BevGrid() and set(rig.ego_T_radars) == set(RADAR_CHANNELS)
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    sd = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    np.testing.assert_allclose(rig.cameras[1].pix_T_cam, cs["camera_intrinsic"])
    assert (rig.cameras[1].width, rig.cameras[1].height) == (480, 270)
    text = (bags_dir / "scene-0001.rig.yaml").read_text()
    bad = tmp_path / "bad.rig.yaml"
    bad.write_text(text.replace("channel: CAM_BACK\n", "channel: CAM_BACKWARD\n"))
    with pytest.raises(RigError, match=r"cameras \['CAM_BACK'\] missing"):
        load_rig(bad)
    bad.write_text(text.replace("width: 480", "width: 100", 1))
    with pytest.raises(RigError, match="CAM_FRONT_LEFT: principal point .*inconsistent"):
        load_rig(bad)
    with pytest.raises(RigError, match="does not exist"):
        load_rig(tmp_path / "none.yaml")
    with pytest.raises(RigError, match="is a directory, not a rig YAML"):
        load_rig(tmp_path)
    doc = yaml.safe_load(text)
    doc["cameras"].append(dict(doc["cameras"][1]))  # CAM_FRONT twice
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(RigError, match=r"cameras \['CAM_FRONT'\] are listed more than once"):
        load_rig(bad)
    doc = yaml.safe_load(text)
    doc["cameras"][0]["K"][0][0] = float("nan")
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(RigError, match="CAM_FRONT_LEFT K: has non-finite values"):
        load_rig(bad)


def test_a_rig_for_another_grid_is_refused_and_one_without_a_grid_said(bags_dir, tmp_path):
    from oebevseg_core.rig_yaml import check_rig_grid

    doc = yaml.safe_load((bags_dir / "scene-0001.rig.yaml").read_text())
    rig = load_rig(bags_dir / "scene-0001.rig.yaml")
    assert check_rig_grid(rig, BevGrid(), "r.yaml") is None
    with pytest.raises(RigError, match="written for the grid .*'resolution': 0.5.* but the "
                                       "checkpoint's is .*'resolution': 1.0"):
        check_rig_grid(rig, BevGrid(resolution=1.0), "r.yaml")
    del doc["grid"]
    (tmp_path / "nogrid.yaml").write_text(yaml.safe_dump(doc))
    note = check_rig_grid(load_rig(tmp_path / "nogrid.yaml"), BevGrid(), "nogrid.yaml")
    assert note == "rig file nogrid.yaml has no grid section; using the checkpoint's grid"


def test_existing_bags_are_refused_and_failures_leave_nothing(bags_dir, synth_root, tmp_path,
                                                             monkeypatch):
    with pytest.raises(FileExistsError, match="--force"):
        convert(synth_root, "v1.0-mini", bags_dir, workers=1, progress=False)

    def broken(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(conv.sm, "radar_message", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        convert_scene(synth_root, "v1.0-mini", "scene-0002", tmp_path)
    assert list(tmp_path.iterdir()) == []  # no bag that looks whole, no staging left
    with pytest.raises(ValueError, match="scene-9999"):
        convert(synth_root, "v1.0-mini", tmp_path, scenes=["scene-9999"], progress=False)


def test_odom_carries_every_ego_pose_at_its_own_stamp(bags_dir, nusc):
    scene = next(s for s in nusc.scene if s["name"] == "scene-0001")
    poses = {}
    for sd in conv.scene_sample_data(nusc, scene):
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        poses[pose["timestamp"] * 1000] = pose
        assert pose["timestamp"] == sd["timestamp"]  # nuScenes: one pose per sample_data
    odom = [(t, m) for topic, mt, t, m, _ in read_all(bags_dir / "scene-0001")
            if topic == "/odom"]
    assert mt_of(bags_dir / "scene-0001", "/odom") == T_ODOMETRY
    assert sorted(t for t, _ in odom) == sorted(poses)
    for t, m in odom:
        rec = poses[t]
        assert stamp_to_ns(m.header.stamp) == t
        assert m.header.frame_id == "map" and m.child_frame_id == "base_link"
        p, q = m.pose.pose.position, m.pose.pose.orientation
        assert [p.x, p.y, p.z] == rec["translation"]
        assert [q.w, q.x, q.y, q.z] == rec["rotation"]


def mt_of(bag, topic):
    with AnyReader([bag], default_typestore=TYPESTORE) as r:
        return next(c.msgtype for c in r.connections if c.topic == topic)
