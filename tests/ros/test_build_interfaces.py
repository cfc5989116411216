"""The set-up step that builds tf2_msgs: done once, never over a ROS install's own, and what
it built carries /tf_static between two rclpy endpoints' serialisation."""

import sys
from pathlib import Path

from msg_adapters.msg_types import T_TF_MESSAGE
from oebevseg_ros.build_interfaces import build


def test_the_venv_s_build_is_up_to_date_and_a_foreign_one_is_left_alone(tmp_path):
    assert build("tf2_msgs", Path(sys.prefix)) == f"tf2_msgs: up to date in {sys.prefix}"
    # Seen from another prefix, the venv's tf2_msgs is someone else's: nothing is built.
    said = build("tf2_msgs", tmp_path)
    assert said.startswith("tf2_msgs: provided by ") and "(not built)" in said
    assert not (tmp_path / "build").exists()


def test_the_built_type_round_trips_through_rclpy_and_rosbags():
    from rclpy.serialization import deserialize_message, serialize_message

    from bags.scene_messages import tf_static_message
    from bags.typestore import TYPESTORE
    from msg_adapters.common import rclpy_lookup

    calib = [("CAM_FRONT", "camera", {"translation": [1.0, 2.0, 3.0],
                                      "rotation": [1.0, 0.0, 0.0, 0.0]})]
    raw = TYPESTORE.serialize_cdr(tf_static_message(calib, 5), T_TF_MESSAGE)
    msg = deserialize_message(bytes(raw), rclpy_lookup(T_TF_MESSAGE))
    t = msg.transforms[0]
    assert (t.header.frame_id, t.child_frame_id) == ("base_link", "CAM_FRONT_optical")
    assert (t.transform.translation.x, t.transform.translation.z) == (1.0, 3.0)
    back = TYPESTORE.deserialize_cdr(bytes(serialize_message(msg)), T_TF_MESSAGE)
    assert back.transforms[0].child_frame_id == "CAM_FRONT_optical"
