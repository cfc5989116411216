"""The frame helper: exact-stamp poses, interpolated poses, no odometry; checked against
transforms written out by hand here, not against the helper's own composition."""

import cv2
import numpy as np
import pytest

from live_runtime.frame import FrameBuilder, SweepHistory
from msg_adapters.camera_info import make_camera_info
from msg_adapters.errors import MessageError
from msg_adapters.image import make_compressed_image
from msg_adapters.pointcloud2 import array_to_pointcloud2
from oebevseg_core.geometry import make_transform, yaw_to_quat
from oebevseg_core.poses import PoseBuffer, slerp
from oebevseg_core.types import CAMERA_ORDER, CameraModel, CameraRig
from tests.helpers.jpeg import corrupted, encoded, textured

MS = 1_000_000
T0 = 1_600_000_000 * 1_000_000_000
K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])


def rig() -> CameraRig:
    cams = []
    for i, ch in enumerate(CAMERA_ORDER):
        mount = make_transform([1.0 + i, 0.5, 1.5], yaw_to_quat(np.radians(60 * i)))
        cams.append(CameraModel(ch, 64, 48, K, mount))
    return CameraRig(tuple(cams), ego_T_lidar=make_transform([0.0, 0.0, 1.8], [1, 0, 0, 0]))


def jpeg(value: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((48, 64, 3), value, np.uint8))
    return buf.tobytes()


def camera_set(lookup, stamps):
    images = {ch: make_compressed_image(lookup, jpeg(10 * i), "jpeg", stamps[i], f"{ch}_optical")
              for i, ch in enumerate(CAMERA_ORDER)}
    infos = {ch: make_camera_info(lookup, K, 64, 48, stamps[i], f"{ch}_optical")
             for i, ch in enumerate(CAMERA_ORDER)}
    return images, infos


def cloud(lookup, stamp, points):
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                   ("ring", "<f4")])
    arr = np.zeros(len(points), dt)
    for j, name in enumerate(("x", "y", "z", "intensity")):
        arr[name] = np.asarray(points)[:, j]
    return array_to_pointcloud2(lookup, arr, stamp, "LIDAR_TOP")


def pose_at_yaw(yaw_deg, x):
    """A global_T_ego: ego at (x, 0, 0) heading ``yaw_deg``."""
    return make_transform([x, 0.0, 0.0], yaw_to_quat(np.radians(yaw_deg)))


def test_exact_stamp_poses_put_each_camera_into_the_reference_base_link(lookup):
    stamps = [T0 - 20 * MS + 8 * MS * i for i in range(6)]
    images, infos = camera_set(lookup, stamps)
    poses = PoseBuffer()
    # The ego drives along global x at 10 m/s and turns 1 deg per 10 ms.
    for s in stamps + [T0]:
        dt = (s - T0) / 1e9
        poses.add(s, [10 * dt, 0, 0], yaw_to_quat(np.radians(100 * dt)))
    lidar = [cloud(lookup, T0, [[5.0, 0.0, 0.0, 1.0], [np.nan, 0, 0, 1]])]
    frame, report = FrameBuilder(rig(), "cl").build(T0, images, infos, lidar=lidar, poses=poses)
    assert report.poses == {"exact": 7} and report.nonfinite_points == 1
    assert frame.stamp_ns == T0 and frame.images.shape == (6, 48, 64, 3)
    for i, cam in enumerate(rig().cameras):
        dt = (stamps[i] - T0) / 1e9
        # Hand composition: ego at the camera's stamp expressed in the ego at T0 is a yaw of
        # 100 dt degrees and a shift of 10 dt metres along x (the ego at T0 has yaw 0, x 0).
        ref_T_ego_i = pose_at_yaw(100 * dt, 10 * dt)
        np.testing.assert_allclose(frame.ego_T_cams[i], ref_T_ego_i @ cam.ego_T_cam, atol=1e-12)
        assert frame.images[i].mean() == pytest.approx(10 * i, abs=2)
    np.testing.assert_allclose(frame.lidar, [[5.0, 0.0, 1.8, 1.0]], atol=1e-6)
    np.testing.assert_array_equal(frame.intrinsics, np.broadcast_to(K, (6, 3, 3)))


def test_poses_between_odometry_messages_are_interpolated(lookup):
    stamps = [T0 + 25 * MS] * 6
    images, infos = camera_set(lookup, stamps)
    poses = PoseBuffer()
    poses.add(T0, [0, 0, 0], yaw_to_quat(0.0))
    poses.add(T0 + 50 * MS, [1.0, 0, 0], yaw_to_quat(np.radians(10)))
    frame, report = FrameBuilder(rig(), "c").build(T0, images, infos, poses=poses)
    assert report.poses == {"interpolated": 6}
    assert report.motion == "interpolated"
    # Half-way: 0.5 m forward, 5 degrees of yaw.
    for i, cam in enumerate(rig().cameras):
        np.testing.assert_allclose(frame.ego_T_cams[i], pose_at_yaw(5.0, 0.5) @ cam.ego_T_cam,
                                   atol=1e-12)


def test_without_odometry_the_static_rig_is_used_and_said(lookup):
    stamps = [T0 + 5 * MS * i for i in range(6)]
    images, infos = camera_set(lookup, stamps)
    frame, report = FrameBuilder(rig(), "c").build(T0, images, infos, poses=None)
    assert report.poses == {"static": 6} and report.static_reason == "no odometry given"
    np.testing.assert_array_equal(frame.ego_T_cams, rig().ego_T_cams)
    far = PoseBuffer(max_hold_ns=10 * MS)
    far.add(T0 - 10_000 * MS, [0, 0, 0], [1, 0, 0, 0])
    _, report = FrameBuilder(rig(), "c").build(T0, images, infos, poses=far)
    assert report.motion == "static" and "no pose near" in report.static_reason
    held = PoseBuffer(max_hold_ns=100 * MS)
    held.add(T0 - 5 * MS, [0, 0, 0], [1, 0, 0, 0])
    _, report = FrameBuilder(rig(), "c").build(T0, images, infos, poses=held)
    assert report.poses == {"held": 6}


def test_bad_inputs_name_the_camera(lookup):
    stamps = [T0] * 6
    images, infos = camera_set(lookup, stamps)
    builder = FrameBuilder(rig(), "c")
    broken = dict(images)
    broken["CAM_BACK"] = make_compressed_image(lookup, jpeg(5)[:100], "jpeg", T0, "x")
    with pytest.raises(MessageError, match="CAM_BACK"):
        builder.build(T0, broken, infos)
    wrong = dict(infos)
    wrong["CAM_FRONT"] = make_camera_info(lookup, K, 640, 480, T0, "x")
    with pytest.raises(MessageError, match="CAM_FRONT: .*image is 64x48 but its calibration s"):
        builder.build(T0, images, wrong)
    del broken["CAM_BACK"]
    with pytest.raises(MessageError, match="no CAM_BACK image"):
        builder.build(T0, broken, infos)
    with pytest.raises(ValueError, match="no radar mountings"):
        FrameBuilder(rig(), "cr")


def test_sweep_history_gives_earlier_sweeps_newest_first(lookup):
    h = SweepHistory(keep=4)
    msgs = [cloud(lookup, T0 + 50 * MS * k, [[k, 0, 0, 0]]) for k in range(6)]
    for m in msgs:
        h.add("/LIDAR_TOP", m)
    assert h.sweeps("/LIDAR_TOP", msgs[4], 3) == ([msgs[4], msgs[3], msgs[2]], 0)
    assert h.sweeps("/LIDAR_TOP", msgs[5], 10) == ([msgs[5], msgs[4], msgs[3], msgs[2]], 0)
    h.add("/LIDAR_TOP", msgs[0])  # time jumped back (a bag loop): history restarts
    assert h.sweeps("/LIDAR_TOP", msgs[0], 3) == ([msgs[0]], 0)


def test_a_sweep_lost_on_the_way_is_counted_and_its_older_neighbour_stacked(lookup):
    """Best-effort transport loses a LiDAR sweep: the stack reaches one further back (as the
    dataset's chain would), and says how many it lacks, by the topic's own period."""
    h = SweepHistory(keep=40)
    msgs = [cloud(lookup, T0 + 50 * MS * k, [[k, 0, 0, 0]]) for k in range(12)]
    for m in msgs[:6] + msgs[7:9] + msgs[11:]:  # 6, then 9 and 10 lost
        h.add("/LIDAR_TOP", m)
    assert h.sweeps("/LIDAR_TOP", msgs[8], 3) == ([msgs[8], msgs[7], msgs[5]], 1)
    assert h.sweeps("/LIDAR_TOP", msgs[11], 4) == ([msgs[11], msgs[8], msgs[7], msgs[5]], 3)
    assert h.sweeps("/LIDAR_TOP", msgs[5], 5)[1] == 0


def test_pose_buffer_slerp_and_bounds():
    q = slerp(yaw_to_quat(0.0), yaw_to_quat(np.radians(90)), 0.5)
    np.testing.assert_allclose(q, yaw_to_quat(np.radians(45)), atol=1e-12)
    # The short way round: from 170 to -170 degrees passes through 180.
    q = slerp(yaw_to_quat(np.radians(170)), yaw_to_quat(np.radians(-170)), 0.5)
    assert abs(abs(q[3]) - 1.0) < 1e-9
    b = PoseBuffer(capacity=3)
    for k in range(5):
        b.add(k * MS, [k, 0, 0], [1, 0, 0, 0])
    assert len(b) == 3 and b.span_ns == (2 * MS, 4 * MS)
    with pytest.raises(ValueError, match="not finite"):
        b.add(9 * MS, [np.nan, 0, 0], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="zero or non-finite norm"):
        b.add(9 * MS, [0, 0, 0], [0, 0, 0, 0])
    assert len(b) == 3


def test_raw_images_are_accepted_as_well(lookup):
    from msg_adapters.image import array_to_image

    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    images = {ch: array_to_image(lookup, rgb, "bgr8" if i % 2 else "rgb8", T0, f"{ch}_optical")
              for i, ch in enumerate(CAMERA_ORDER)}
    mono = array_to_image(lookup, rgb[..., 0], "mono8", T0, "x")
    images["CAM_BACK"] = mono
    frame, _ = FrameBuilder(rig(), "c", image_hw=(32, 48)).build(T0, images)
    for i, ch in enumerate(CAMERA_ORDER):
        want = np.repeat(rgb[..., :1], 3, 2) if ch == "CAM_BACK" else rgb
        np.testing.assert_array_equal(frame.images[i], want)  # raw images are never reduced
    images["CAM_FRONT"] = array_to_image(lookup, np.zeros((48, 64), np.float32), "32FC1", T0,
                                         "x")
    with pytest.raises(MessageError, match="CAM_FRONT.*not a camera image"):
        FrameBuilder(rig(), "c").build(T0, images)


def test_an_empty_sweep_is_used_but_said_and_a_cut_or_corrupt_jpeg_is_refused(lookup):
    """An empty PointCloud2 gives a frame with no points: built, counted in the report, and
    the frame's status says degraded. A JPEG cut short (which libjpeg would fill grey) or
    with corrupt data in its scan (which libjpeg decodes, warning on stderr only) is refused,
    naming the camera, so its set is dropped and counted."""
    from live_runtime.records import frame_quality

    images, infos = camera_set(lookup, [T0] * 6)
    empty = cloud(lookup, T0, np.zeros((0, 4)))
    frame, report = FrameBuilder(rig(), "cl").build(T0, images, infos, lidar=[empty])
    assert len(frame.lidar) == 0 and report.empty_sweeps == 1
    degraded, values = frame_quality(report, (), motion_asked=False)
    assert degraded == ["1 LiDAR sweep(s) without points"] and \
        values["empty LiDAR sweeps"] == "1"
    full = jpeg(80)
    images["CAM_BACK"] = make_compressed_image(lookup, full[:len(full) // 2], "jpeg", T0,
                                               "CAM_BACK_optical")
    with pytest.raises(MessageError, match=r"CAM_BACK: .*truncated JPEG"):
        FrameBuilder(rig(), "cl").build(T0, images, infos,
                                        lidar=[cloud(lookup, T0, [[5.0, 0, 0, 1]])])
    images["CAM_BACK"] = make_compressed_image(lookup, corrupted(encoded(textured(48, 64))),
                                               "jpeg", T0, "CAM_BACK_optical")
    with pytest.raises(MessageError, match=r"CAM_BACK: .*corrupt JPEG .*Corrupt JPEG data"):
        FrameBuilder(rig(), "cl").build(T0, images, infos,
                                        lidar=[cloud(lookup, T0, [[5.0, 0, 0, 1]])])
    padded = make_compressed_image(lookup, full + b"\0\0", "jpeg", T0, "CAM_BACK_optical")
    images["CAM_BACK"] = padded  # zero padding after the marker is fine
    FrameBuilder(rig(), "cl").build(T0, images, infos, lidar=[cloud(lookup, T0, [[5.0, 0, 0, 1]])])
