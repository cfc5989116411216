"""Vehicles as MarkerArray and Detection3DArray, read back by rclpy and by rosbags from each
other's bytes (vision_msgs here is the one the set-up step built)."""

import math

import pytest

from bags.typestore import TYPESTORE
from msg_adapters.common import rclpy_lookup, stamp_to_ns
from msg_adapters.errors import MessageError
from msg_adapters.msg_types import T_DETECTION3D_ARRAY, T_MARKER_ARRAY
from msg_adapters.objects import (
    DELETEALL,
    MARKER_LIFETIME_S,
    VEHICLE_HEIGHT_M,
    detection_array,
    detections_to_boxes,
    marker_array,
)
from oebevseg_core.instances import Vehicle

CARS = [Vehicle(12.5, -3.25, 0.4, 4.6, 1.9, 0.83, 40, (93, 125)),
        Vehicle(-20.0, 7.5, -1.2, 5.1, 2.0, 0.41, 38, (115, 60))]
STAMP = 1_533_151_603_547_590_000


def rclpy_roundtrip(msg, type_name):
    from rclpy.serialization import deserialize_message, serialize_message

    raw = bytes(serialize_message(msg))
    back = TYPESTORE.deserialize_cdr(raw, type_name)
    again = deserialize_message(bytes(TYPESTORE.serialize_cdr(back, type_name)),
                                rclpy_lookup(type_name))
    return back, again


def test_markers_clear_the_last_frame_then_draw_one_box_per_vehicle():
    msg = marker_array(rclpy_lookup, CARS, STAMP, "base_link")
    back, again = rclpy_roundtrip(msg, T_MARKER_ARRAY)
    for m in (back, again):
        first, *boxes = m.markers
        assert first.action == DELETEALL
        assert [b.id for b in boxes] == [0, 1] and {b.ns for b in boxes} == {"vehicles"}
        b = boxes[0]
        assert b.header.frame_id == "base_link" and stamp_to_ns(b.header.stamp) == STAMP
        assert (b.pose.position.x, b.pose.position.y) == (12.5, -3.25)
        assert b.pose.position.z == pytest.approx(VEHICLE_HEIGHT_M / 2)
        assert 2 * math.atan2(b.pose.orientation.z, b.pose.orientation.w) == pytest.approx(0.4)
        assert (b.scale.x, b.scale.y) == pytest.approx((4.6, 1.9))
        # A stopped node's boxes leave the view: they expire after MARKER_LIFETIME_S.
        assert b.lifetime.sec + b.lifetime.nanosec * 1e-9 == pytest.approx(MARKER_LIFETIME_S)
        assert 1.0 <= MARKER_LIFETIME_S <= 3.0  # a few frame periods at 2 Hz
    empty = marker_array(rclpy_lookup, [], STAMP)
    assert len(empty.markers) == 1 and empty.markers[0].action == DELETEALL


def test_detections_carry_class_score_pose_and_size_both_ways():
    built = {"rclpy": detection_array(rclpy_lookup, CARS, STAMP),
             "rosbags": detection_array(TYPESTORE.types.__getitem__, CARS, STAMP)}
    back, again = rclpy_roundtrip(built["rclpy"], T_DETECTION3D_ARRAY)
    from_rosbags = TYPESTORE.deserialize_cdr(
        bytes(TYPESTORE.serialize_cdr(built["rosbags"], T_DETECTION3D_ARRAY)), T_DETECTION3D_ARRAY)
    for m in (back, again, from_rosbags):
        assert stamp_to_ns(m.header.stamp) == STAMP and len(m.detections) == 2
        d = m.detections[1]
        assert d.results[0].hypothesis.class_id == "vehicle"
        assert d.results[0].hypothesis.score == pytest.approx(0.41)
        assert d.bbox.size.z == pytest.approx(VEHICLE_HEIGHT_M)
        got = detections_to_boxes(m)
        for (x, y, yaw, length, width, score), v in zip(got, CARS):
            assert (x, y, length, width, score) == pytest.approx(
                (v.x, v.y, v.length, v.width, v.score))
            assert yaw == pytest.approx(v.yaw)


def test_a_tilted_box_is_refused():
    msg = detection_array(rclpy_lookup, CARS[:1], STAMP)
    msg.detections[0].bbox.center.orientation.x = 0.3
    with pytest.raises(MessageError, match="tilted"):
        detections_to_boxes(msg)
