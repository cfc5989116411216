"""The TF buffer against transforms composed by hand: static and dynamic edges, chains
through any tree, interpolation, bounded history, and errors that name what is wrong."""

import math

import numpy as np
import pytest

from live_runtime.tf_buffer import TfBuffer, TfError, TfPoses
from msg_adapters.msg_types import (
    T_HEADER,
    T_QUATERNION,
    T_TF_MESSAGE,
    T_TIME,
    T_TRANSFORM,
    T_TRANSFORM_STAMPED,
    T_VECTOR3,
)


def rot_z(deg: float) -> np.ndarray:
    """(w, x, y, z) for a rotation of ``deg`` degrees about z."""
    h = math.radians(deg) / 2
    return np.array([math.cos(h), 0.0, 0.0, math.sin(h)])


def hand(tx, ty, tz, yaw_deg) -> np.ndarray:
    """The 4x4 written out: rotation about z by yaw, then the translation."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[c, -s, 0, tx], [s, c, 0, ty], [0, 0, 1, tz], [0, 0, 0, 1.0]])


@pytest.fixture
def tree() -> TfBuffer:
    """map -(dynamic)-> base_link -(static)-> cam, base_link -(static)-> lidar."""
    tf = TfBuffer()
    tf.set_static("base_link", "cam", (1.0, 0.0, 1.5), rot_z(90))
    tf.set_static("base_link", "lidar", (0.0, 0.5, 2.0), rot_z(0))
    tf.add(1_000, "map", "base_link", (10.0, 0.0, 0.0), rot_z(0))
    tf.add(2_000, "map", "base_link", (20.0, 0.0, 0.0), rot_z(90))
    return tf


def test_a_static_edge_and_its_inverse(tree):
    at = tree.lookup("base_link", "cam", 0)
    np.testing.assert_allclose(at.matrix, hand(1, 0, 1.5, 90), atol=1e-12)
    assert at.kind == "exact"
    np.testing.assert_allclose(tree.lookup("cam", "base_link", 0).matrix,
                               np.linalg.inv(hand(1, 0, 1.5, 90)), atol=1e-12)


def test_siblings_compose_through_their_parent(tree):
    # cam <- lidar: a point 1 m ahead of the lidar, seen from the camera.
    cam_T_lidar = tree.lookup("cam", "lidar", 0).matrix
    p_lidar = np.array([1.0, 0.0, 0.0, 1.0])
    p_base = np.array([1.0, 0.5, 2.0, 1.0])  # by hand: lidar offset (0, .5, 2)
    # base -> cam by hand: subtract the camera position, rotate by -90 about z.
    d = p_base[:3] - np.array([1.0, 0.0, 1.5])
    p_cam = np.array([d[1], -d[0], d[2], 1.0])
    np.testing.assert_allclose(cam_T_lidar @ p_lidar, p_cam, atol=1e-12)


def test_a_dynamic_edge_exact_interpolated_and_held(tree):
    exact = tree.lookup("map", "base_link", 1_000)
    assert exact.kind == "exact"
    np.testing.assert_allclose(exact.matrix, hand(10, 0, 0, 0), atol=1e-12)
    mid = tree.lookup("map", "base_link", 1_500)
    assert mid.kind == "interpolated"
    np.testing.assert_allclose(mid.matrix, hand(15, 0, 0, 45), atol=1e-12)
    held = tree.lookup("map", "base_link", 2_000 + 50_000_000)
    assert held.kind == "held"
    np.testing.assert_allclose(held.matrix, hand(20, 0, 0, 90), atol=1e-12)


def test_a_chain_mixes_static_and_dynamic_edges(tree):
    at = tree.lookup("map", "cam", 1_500)
    assert at.kind == "interpolated"
    np.testing.assert_allclose(at.matrix, hand(15, 0, 0, 45) @ hand(1, 0, 1.5, 90), atol=1e-12)


def test_errors_name_the_frames(tree):
    with pytest.raises(TfError, match="'nowhere' is not in the TF tree"):
        tree.lookup("base_link", "nowhere", 0)
    tree.set_static("odom", "other", (0, 0, 0), rot_z(0))
    with pytest.raises(TfError, match="not connected.*roots 'map' and 'odom'"):
        tree.lookup("cam", "other", 0)
    with pytest.raises(TfError, match="extrapolate.*1000..2000 ns"):
        tree.lookup("map", "cam", 10_000_000_000)
    with pytest.raises(ValueError, match="not finite"):
        tree.add(3_000, "map", "base_link", (math.nan, 0, 0), rot_z(0))
    with pytest.raises(ValueError, match="to itself"):
        tree.set_static("cam", "cam", (0, 0, 0), rot_z(0))


def test_a_new_static_edge_replaces_the_old_and_snapshots_stay(tree):
    before = tree.static_edges
    tree.set_static("base_link", "cam", (2.0, 0.0, 1.5), rot_z(90))
    np.testing.assert_allclose(tree.lookup("base_link", "cam", 0).matrix,
                               hand(2, 0, 1.5, 90), atol=1e-12)
    np.testing.assert_allclose(tree.lookup("base_link", "cam", 0, static=before).matrix,
                               hand(1, 0, 1.5, 90), atol=1e-12)


def test_history_is_bounded_and_a_jump_back_starts_afresh_and_is_counted():
    """A jump back starts the edge afresh (counted in ``jumps``, not interpolated across); a
    snapshot taken before keeps the pass it was taken in (it is what a set handed to the
    prepare thread holds)."""
    tf = TfBuffer(capacity=3)
    for i in range(5):
        tf.add(i * 1_000_000_000, "map", "base_link", (float(i), 0, 0), rot_z(0))
    assert tf.span_ns("map", "base_link") == (2_000_000_000, 4_000_000_000)
    before = tf.snapshot()
    tf.add(3_500_000_000, "map", "base_link", (9.0, 0, 0), rot_z(0))  # out of order
    assert tf.jumps == 0
    tf.add(0, "map", "base_link", (7.0, 0, 0), rot_z(0))  # 4 s back: the bag loops
    assert tf.span_ns("map", "base_link") == (0, 0) and tf.jumps == 1
    assert before.span_ns("map", "base_link") == (3_000_000_000, 4_000_000_000)
    np.testing.assert_allclose(before.lookup("map", "base_link", 4_000_000_000).matrix,
                               hand(4, 0, 0, 0), atol=1e-12)
    tf.clear_dynamic()
    with pytest.raises(TfError, match="not in the TF tree"):
        tf.lookup("map", "base_link", 0)


def test_a_reparented_frame_follows_its_new_parent(tree):
    tree.add(1_000, "odom", "base_link", (1.0, 2.0, 0.0), rot_z(0))
    np.testing.assert_allclose(tree.lookup("odom", "cam", 1_000).matrix,
                               hand(1, 2, 0, 0) @ hand(1, 0, 1.5, 90), atol=1e-12)
    with pytest.raises(TfError, match="'map' is not in the TF tree"):
        tree.lookup("map", "base_link", 1_000)


def test_tf_poses_answer_like_a_pose_buffer(tree):
    poses = TfPoses(tree, "map", "base_link")
    assert poses.span_ns == (1_000, 2_000)
    at = poses.lookup(1_500)
    assert at.kind == "interpolated"
    np.testing.assert_allclose(at.global_T_ego, hand(15, 0, 0, 45), atol=1e-12)
    assert poses.lookup(10_000_000_000) is None
    assert TfPoses(TfBuffer(), "map", "base_link").span_ns is None


def tf_message(edges):
    """A tf2_msgs/TFMessage (rosbags' types) of (parent, child, translation, (w, x, y, z))."""
    from bags.typestore import TYPESTORE

    T = TYPESTORE.types
    return T[T_TF_MESSAGE](transforms=[T[T_TRANSFORM_STAMPED](
        header=T[T_HEADER](stamp=T[T_TIME](sec=5, nanosec=0), frame_id=parent),
        child_frame_id=child,
        transform=T[T_TRANSFORM](
            translation=T[T_VECTOR3](x=t[0], y=t[1], z=t[2]),
            rotation=T[T_QUATERNION](w=q[0], x=q[1], y=q[2], z=q[3])))
        for parent, child, t, q in edges])


def test_one_bad_transform_is_skipped_and_named_and_the_rest_are_stored():
    """tf2's way: a latched /tf_static whose 4th of 12 transforms has a NaN keeps the other
    11 (it is not resent, so nothing dropped would come back)."""
    edges = [("base_link", f"sensor_{i}", (float(i), 0.0, 1.0), rot_z(0)) for i in range(12)]
    edges[3] = ("base_link", "sensor_3", (3.0, 0.0, 1.0), (float("nan"), 0.0, 0.0, 1.0))
    tf = TfBuffer()
    problems = tf.add_message(tf_message(edges), static=True)
    assert len(problems) == 1 and "transform 4 of 12 (base_link -> sensor_3) skipped" in \
        problems[0] and "not finite" in problems[0]
    for i in (0, 4, 11):
        np.testing.assert_allclose(tf.lookup("base_link", f"sensor_{i}", 0).matrix,
                                   hand(i, 0, 1, 0))
    with pytest.raises(TfError):
        tf.lookup("base_link", "sensor_3", 0)


def test_a_child_with_two_parents_in_one_message_is_said_with_both():
    tf = TfBuffer()
    problems = tf.add_message(tf_message([
        ("base_link", "cam", (1.0, 0.0, 0.0), rot_z(0)),
        ("base_footprint", "cam", (2.0, 0.0, 0.0), rot_z(0)),
        ("base_link", "base_footprint", (0.0, 0.0, -0.3), rot_z(0))]), static=True)
    assert problems == ["cam has two parents in one message: base_link and base_footprint; "
                        "base_footprint's transform is kept"]
    np.testing.assert_allclose(tf.lookup("base_link", "cam", 0).matrix, hand(2, 0, -0.3, 0))
