"""Adapters with rclpy and rosbags messages: images, camera info, clouds, grids."""

import cv2
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message

from msg_adapters.camera_info import camera_info_to_intrinsics, make_camera_info
from msg_adapters.common import make_header, rclpy_lookup
from msg_adapters.errors import MessageError
from msg_adapters.grid import (
    GridInfo,
    bev_to_image32,
    image32_to_bev,
    occupancy_grid,
    occupancy_to_array,
    occupied_cells,
    probability_to_occupancy,
)
from msg_adapters.image import (
    array_to_image,
    compressed_to_rgb,
    image_to_array,
    make_compressed_image,
)
from msg_adapters.msg_types import T_IMAGE, T_OCCUPANCY_GRID, T_POINT_CLOUD2, T_POINT_FIELD
from msg_adapters.pointcloud2 import (
    FLOAT32,
    FLOAT64,
    UINT16,
    array_to_pointcloud2,
    pointcloud2_to_array,
    xyz,
)
from oebevseg_core.viz import bev_to_picture
from tests.lookup_fixture import TYPESTORE

RGB = np.random.default_rng(0).integers(0, 255, (24, 40, 3), dtype=np.uint8)
# Smooth colours for JPEG (random noise is what JPEG loses most).
SMOOTH = np.stack(np.meshgrid(np.linspace(0, 255, 40), np.linspace(0, 255, 24)) +
                  [np.full((24, 40), 128.0)], axis=-1).astype(np.uint8)


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_compressed_image_round_trip(lookup, fmt):
    src = RGB if fmt == "png" else SMOOTH
    ok, buf = cv2.imencode("." + ("jpg" if fmt == "jpeg" else "png"),
                           cv2.cvtColor(src, cv2.COLOR_RGB2BGR))
    msg = make_compressed_image(lookup, buf.tobytes(), fmt, 5, "CAM_FRONT_optical")
    out = compressed_to_rgb(msg)
    assert out.shape == src.shape
    if fmt == "png":
        np.testing.assert_array_equal(out, src)
    else:  # colour channels in RGB order, within JPEG loss
        assert np.abs(out.astype(int) - src).mean() < 4


def test_compressed_image_errors(lookup):
    with pytest.raises(MessageError, match="not jpeg or png"):
        compressed_to_rgb(make_compressed_image(lookup, b"\xff", "bmp", 0, "x"))
    with pytest.raises(MessageError, match="truncated JPEG"):
        compressed_to_rgb(make_compressed_image(lookup, b"\xff\xd8garbage", "jpeg", 0, "x"))
    with pytest.raises(MessageError, match=r"corrupt JPEG \(11 bytes; libjpeg: "):
        compressed_to_rgb(make_compressed_image(lookup, b"\xff\xd8garbage\xff\xd9", "jpeg", 0,
                                                "x"))
    with pytest.raises(MessageError, match="empty image"):
        compressed_to_rgb(make_compressed_image(lookup, b"", "jpeg", 0, "x"))
    ok, buf = cv2.imencode(".jpg", np.full((16, 16, 3), 200, np.uint8))
    with pytest.raises(MessageError, match="truncated JPEG"):  # cv2 alone returns grey pixels
        compressed_to_rgb(make_compressed_image(lookup, buf.tobytes()[:-40], "jpeg", 0, "x"))


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8", "32FC1"])
def test_raw_image_round_trip(lookup, encoding):
    arr = RGB if encoding in ("rgb8", "bgr8") else (
        RGB[..., 0] if encoding == "mono8" else RGB[..., 0].astype(np.float32) / 7)
    msg = array_to_image(lookup, arr, encoding, 1, "f")
    np.testing.assert_array_equal(image_to_array(msg), arr)


def _raw(lookup, arr_bytes, h, w, enc, step, big=False):
    return lookup(T_IMAGE)(header=make_header(lookup, 0, "f"), height=h, width=w,
                           encoding=enc, is_bigendian=big, step=step,
                           data=np.frombuffer(arr_bytes, np.uint8))


def test_image_step_padding_and_big_endian(lookup):
    rows = np.zeros((24, 40 * 3 + 8), np.uint8)  # 8 padding bytes per row
    rows[:, :120] = RGB.reshape(24, 120)
    np.testing.assert_array_equal(image_to_array(_raw(lookup, rows.tobytes(), 24, 40, "rgb8",
                                                      128)), RGB)
    f = np.arange(12, dtype=">f4").reshape(3, 4)
    out = image_to_array(_raw(lookup, f.tobytes(), 3, 4, "32FC1", 16, big=True))
    np.testing.assert_array_equal(out, f.astype(np.float32))
    with pytest.raises(MessageError, match="step 100 is smaller"):
        image_to_array(_raw(lookup, rows.tobytes(), 24, 40, "rgb8", 100))
    with pytest.raises(MessageError, match="truncated"):
        image_to_array(_raw(lookup, rows.tobytes()[:500], 24, 40, "rgb8", 128))
    with pytest.raises(MessageError, match="encoding 'yuv422'"):
        image_to_array(_raw(lookup, rows.tobytes(), 24, 40, "yuv422", 128))


def test_camera_info(lookup):
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    msg = make_camera_info(lookup, K, 1600, 900, 3, "CAM_FRONT_optical")
    K2, hw = camera_info_to_intrinsics(msg)
    np.testing.assert_array_equal(K2, K)
    assert hw == (900, 1600)
    np.testing.assert_array_equal(np.asarray(msg.p).reshape(3, 4)[:, :3], K)
    bad = make_camera_info(lookup, np.zeros((3, 3)), 1600, 900, 3, "c")
    with pytest.raises(MessageError, match="pinhole"):
        camera_info_to_intrinsics(bad)


def _cloud(lookup, fields, data, width, height=1, point_step=None, row_step=None, big=False):
    F = lookup(T_POINT_FIELD)
    return lookup(T_POINT_CLOUD2)(
        header=make_header(lookup, 0, "LIDAR_TOP"), height=height, width=width,
        fields=[F(name=n, offset=o, datatype=t, count=c) for n, o, t, c in fields],
        is_bigendian=big, point_step=point_step, row_step=row_step,
        data=np.frombuffer(data, np.uint8), is_dense=False)


def test_pointcloud2_round_trip_nuscenes_lidar_layout(lookup):
    pts = np.zeros(5, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                             ("ring", "<f4")])
    pts["x"] = [1, 2, np.nan, np.inf, 5]
    msg = array_to_pointcloud2(lookup, pts, 7, "LIDAR_TOP")
    back = pointcloud2_to_array(msg)
    assert back.dtype.names == pts.dtype.names and msg.point_step == 20
    np.testing.assert_array_equal(back["x"], pts["x"])
    assert len(xyz(back)) == 3  # NaN and inf points filtered on request
    assert len(xyz(back, finite_only=False)) == 5


def test_pointcloud2_padding_offsets_count_and_row_step(lookup):
    # x, y, z float32 at 0/4/8, 4 bytes padding, intensity uint16 at 16, a 2-vector at 20.
    dt = np.dtype({"names": ["x", "y", "z", "intensity", "v"],
                   "formats": ["<f4", "<f4", "<f4", "<u2", ("<f8", (2,))],
                   "offsets": [0, 4, 8, 16, 20], "itemsize": 40})
    pts = np.zeros(6, dtype=dt)
    pts["x"] = np.arange(6)
    pts["intensity"] = 7
    pts["v"] = np.arange(12).reshape(6, 2)
    body = pts.tobytes()
    rows = b"".join(body[r * 3 * 40:(r + 1) * 3 * 40] + b"\0" * 16 for r in range(2))
    fields = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1),
              ("intensity", 16, UINT16, 1), ("v", 20, FLOAT64, 2)]
    msg = _cloud(lookup, fields, rows, width=3, height=2, point_step=40, row_step=136)
    out = pointcloud2_to_array(msg)
    np.testing.assert_array_equal(out["x"], pts["x"])
    np.testing.assert_array_equal(out["v"], pts["v"])
    assert (out["intensity"] == 7).all()


def test_pointcloud2_big_endian_and_zero_copy(lookup):
    pts = np.arange(12, dtype=">f4").reshape(4, 3)
    fields = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)]
    msg = _cloud(lookup, fields, pts.tobytes(), width=4, point_step=12, row_step=48, big=True)
    np.testing.assert_array_equal(xyz(pointcloud2_to_array(msg)), pts.astype(np.float32))
    if isinstance(msg.data, np.ndarray):  # rosbags: the array is a view of the message buffer
        assert np.shares_memory(pointcloud2_to_array(msg), msg.data)


def test_pointcloud2_errors(lookup):
    fields = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)]
    with pytest.raises(MessageError, match="truncated"):
        pointcloud2_to_array(_cloud(lookup, fields, b"\0" * 20, 2, point_step=12, row_step=24))
    with pytest.raises(MessageError, match="runs past point_step"):
        pointcloud2_to_array(_cloud(lookup, fields, b"\0" * 20, 2, point_step=10, row_step=20))
    with pytest.raises(MessageError, match="unknown datatype 9"):
        pointcloud2_to_array(_cloud(lookup, [("x", 0, 9, 1)], b"\0" * 8, 2, point_step=4,
                                    row_step=8))
    with pytest.raises(MessageError, match="row_step"):
        pointcloud2_to_array(_cloud(lookup, fields, b"\0" * 24, 2, point_step=12, row_step=12))
    with pytest.raises(MessageError, match="no field 'z'"):
        xyz(pointcloud2_to_array(_cloud(lookup, fields[:2], b"\0" * 16, 2, point_step=8,
                                        row_step=16)))
    empty = pointcloud2_to_array(_cloud(lookup, fields, b"", 0, point_step=12, row_step=0))
    assert empty.shape == (0,) and xyz(empty).shape == (0, 3)


def test_occupancy_grid_order_and_unknown(lookup):
    prob = np.zeros((4, 6), np.float32)
    prob[1, 4] = 0.73  # row 1 = y index 1, column 4 = x index 4
    prob[0, 0] = np.nan
    occ = probability_to_occupancy(prob)
    info = GridInfo(xmin=-1.5, ymin=-1.0, resolution=0.5, width=6, height=4)
    msg = occupancy_grid(lookup, occ, info, 11)
    assert msg.info.origin.position.x == -1.5 and msg.info.origin.orientation.w == 1.0
    data = np.asarray(msg.data)
    assert data[1 * 6 + 4] == 73 and data[0] == -1  # row-major from the (xmin, ymin) cell
    values, info2 = occupancy_to_array(msg)
    np.testing.assert_array_equal(values, occ)
    assert info2 == info
    with pytest.raises(MessageError, match="do not match"):
        occupancy_grid(lookup, occ[:2], info, 0)


def test_published_grid_keeps_the_metric_s_decision_exactly():
    from oebevseg_core.engine.metric import predicted_cells

    # Values around the 0.5 boundary, where rounding to percent alone would move cells across.
    prob = np.array([[0.0, 0.004, 0.4951, 0.5, np.nextafter(np.float32(0.5), np.float32(1))],
                     [0.5001, 0.503, 0.5049, 0.506, 1.0]], dtype=np.float32)
    occ = probability_to_occupancy(prob)
    np.testing.assert_array_equal(occ, [[0, 0, 50, 50, 51], [51, 51, 51, 51, 100]])
    np.testing.assert_array_equal(occupied_cells(occ), predicted_cells(prob))
    rng = np.random.default_rng(4)
    many = np.concatenate([rng.random(20000), 0.5 + rng.normal(0, 0.004, 20000)]).astype(
        np.float32)
    np.testing.assert_array_equal(occupied_cells(probability_to_occupancy(many)),
                                  predicted_cells(many))
    # Away from the boundary it is plain rounding to the nearest percent.
    assert np.abs(probability_to_occupancy(many).astype(int) - np.clip(
        many, 0, 1) * 100).max() <= 1.0


def test_bev_image32_round_trip(lookup):
    bev = np.random.default_rng(1).random((5, 7)).astype(np.float32)
    np.testing.assert_array_equal(image32_to_bev(bev_to_image32(lookup, bev, 1)), bev)


def test_the_heatmap_image_shows_forward_up_and_left_on_the_left(lookup):
    """A grid of 4 rows (y) x 6 columns (x): the cell farthest forward and farthest left
    (the last column, the last row) is the image's top-left pixel, the one nearest behind
    and rightmost its bottom-right; the image is 6 high and 4 wide."""
    bev = np.zeros((4, 6), np.float32)
    bev[3, 5] = 1.0  # x = xmax side, y = ymax (left)
    bev[0, 0] = 2.0  # x = xmin (behind), y = ymin (right)
    bev[0, 5] = 3.0  # forward, right
    img = image_to_array(bev_to_image32(lookup, bev, 1))
    assert img.shape == (6, 4)
    assert img[0, 0] == 1.0 and img[5, 3] == 2.0 and img[0, 3] == 3.0


def test_same_bytes_in_both_worlds():
    """A rosbags-serialised message deserialised by rclpy reads back identically."""
    from tests.lookup_fixture import rosbags_lookup

    pts = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    pts["y"] = [1, 2, 3]
    rb = array_to_pointcloud2(rosbags_lookup, pts, 123_000_000_456, "LIDAR_TOP")
    raw = TYPESTORE.serialize_cdr(rb, T_POINT_CLOUD2)
    cls = rclpy_lookup(T_POINT_CLOUD2)
    rc = deserialize_message(bytes(raw), cls)
    np.testing.assert_array_equal(pointcloud2_to_array(rc)["y"], pts["y"])
    assert rc.header.stamp.sec == 123 and rc.header.stamp.nanosec == 456
    # And back: rclpy's serialisation read by rosbags (padding bytes may differ, content not).
    rb2 = TYPESTORE.deserialize_cdr(bytes(serialize_message(rc)), T_POINT_CLOUD2)
    np.testing.assert_array_equal(pointcloud2_to_array(rb2)["y"], pts["y"])



def test_byte_fields_are_what_each_world_stores():
    """rclpy gets array.array (its classes would copy a numpy array element by element),
    rosbags numpy; the bytes are the same, and rclpy serialises the grid's int8 exactly."""
    import array

    from tests.lookup_fixture import rosbags_lookup

    values = np.random.default_rng(2).random((6, 9)).astype(np.float32)
    values[0, :3] = [0.0, 0.5, 1.0]
    info = GridInfo(-1.0, -2.0, 0.5, 9, 6)
    occ = probability_to_occupancy(values)
    occ[1, 1] = -1  # unknown
    for lk in (rclpy_lookup, rosbags_lookup):
        img, grid = bev_to_image32(lk, values, 7), occupancy_grid(lk, occ, info, 7)
        want = array.array if lk is rclpy_lookup else np.ndarray
        assert isinstance(img.data, want) and isinstance(grid.data, want)
        assert bytes(img.data) == bev_to_picture(values).tobytes()
        assert bytes(grid.data) == occ.tobytes()
    back = deserialize_message(serialize_message(occupancy_grid(rclpy_lookup, occ, info, 7)),
                               rclpy_lookup(T_OCCUPANCY_GRID))
    np.testing.assert_array_equal(occupancy_to_array(back)[0], occ)


# -- edge cases found by trying the adapters as a hostile sender would --

def test_overlapping_or_vector_xyz_fields_are_refused(lookup):
    overlap = [("x", 0, FLOAT32, 1), ("y", 2, FLOAT32, 1), ("z", 8, FLOAT32, 1)]
    with pytest.raises(MessageError, match="'x' and 'y' overlap"):
        pointcloud2_to_array(_cloud(lookup, overlap, b"\0" * 24, 2, point_step=12,
                                    row_step=24))
    vec = [("x", 0, FLOAT32, 3), ("y", 12, FLOAT32, 1), ("z", 16, FLOAT32, 1)]
    with pytest.raises(MessageError, match="'x' has count 3"):
        xyz(pointcloud2_to_array(_cloud(lookup, vec, b"\0" * 40, 2, point_step=20,
                                        row_step=40)))


def test_big_endian_points_with_a_payload_keep_their_values(lookup):
    pts = np.zeros(3, dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4")])
    pts["x"] = [1.5, -2.0, 3.25]
    msg = array_to_pointcloud2(lookup, pts, 1, "f", data=pts.tobytes())
    assert not msg.is_bigendian
    np.testing.assert_array_equal(pointcloud2_to_array(msg)["x"], [1.5, -2.0, 3.25])


def test_rgb8_values_saturate_instead_of_wrapping(lookup):
    arr = np.array([[[300.7, -1.0, 127.6]]])
    back = image_to_array(array_to_image(lookup, arr, "rgb8", 0, "c"))
    assert back[0, 0].tolist() == [255, 0, 128]
    with pytest.raises(MessageError, match="finite"):
        array_to_image(lookup, np.full((1, 1, 3), np.nan), "rgb8", 0, "c")


def test_occupancy_grid_refuses_non_finite_geometry_and_wrapped_values(lookup):
    occ = np.zeros((2, 3), np.int8)
    for info, what in ((GridInfo(0.0, 0.0, float("nan"), 3, 2), "resolution"),
                       (GridInfo(0.0, 0.0, float("inf"), 3, 2), "resolution"),
                       (GridInfo(float("nan"), 0.0, 0.5, 3, 2), "origin")):
        with pytest.raises(MessageError, match=what):
            occupancy_grid(lookup, occ, info, 0)
    msg = occupancy_grid(lookup, occ, GridInfo(0.0, 0.0, 0.5, 3, 2), 0)
    msg.info.origin.orientation.w = float("nan")
    with pytest.raises(MessageError, match="rotated"):
        occupancy_to_array(msg)

    class Duck:  # a duck-typed grid whose data is a plain list
        info = occupancy_grid(lookup, occ, GridInfo(0.0, 0.0, 0.5, 3, 2), 0).info
        data = [0, 0, 200, 0, 0, 0]
    with pytest.raises(MessageError, match="outside int8"):
        occupancy_to_array(Duck())


def test_camera_info_must_be_a_pinhole_matrix(lookup):
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [7, 8, 1]])
    with pytest.raises(MessageError, match="pinhole"):
        camera_info_to_intrinsics(make_camera_info(lookup, K, 1600, 900, 3, "c"))


def test_stamps_outside_int32_seconds_are_refused(lookup):
    with pytest.raises(MessageError, match="int32 seconds"):
        make_header(lookup, 2**70, "f")
    with pytest.raises(MessageError, match="integer nanoseconds"):
        make_header(lookup, 1.5e9, "f")
    assert make_header(lookup, 2**31 * 10**9 - 1, "f").stamp.sec == 2**31 - 1
