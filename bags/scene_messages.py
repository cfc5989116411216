"""One small function per nuScenes record -> ROS 2 message, all in rosbags' classes.

Stamps are the sample_data timestamps (microseconds) in nanoseconds. Frames: ``base_link``
for the ego, ``<CAM>_optical`` for cameras, the channel name for LiDAR and radars, ``map``
for the nuScenes global frame.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bags.pcd import read_binary_pcd
from bags.typestore import lookup
from msg_adapters.camera_info import make_camera_info
from msg_adapters.common import make_header
from msg_adapters.grid import GridInfo, occupancy_grid
from msg_adapters.image import make_compressed_image
from msg_adapters.msg_types import (
    T_ODOMETRY,
    T_POINT,
    T_POSE,
    T_POSE_WITH_COVARIANCE,
    T_QUATERNION,
    T_TF_MESSAGE,
    T_TRANSFORM,
    T_TRANSFORM_STAMPED,
    T_TWIST,
    T_TWIST_WITH_COVARIANCE,
    T_VECTOR3,
)
from msg_adapters.pointcloud2 import array_to_pointcloud2
from oebevseg_core.grid import BevGrid
from oebevseg_core.images import image_bytes_problem
from oebevseg_core.types import BevTarget

LIDAR_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"),
                        ("ring", "<f4")])
# /gt/vehicle_grid cell values: 0 no vehicle, GT_SCALE * v for a vehicle cell whose
# visibility level is v (1..4). Unfiltered protocol: value > 0. Visibility-filtered protocol
# (paper Table II/VI): cells with value == GT_SCALE (level 1, 0-40 % visible) are ignored.
GT_SCALE = 25


def frame_id(channel: str, modality: str) -> str:
    return f"{channel}_optical" if modality == "camera" else channel


def us_to_ns(t_us: int) -> int:
    return int(t_us) * 1000


def camera_messages(dataroot: Path, sd: dict, K: np.ndarray):
    """(CompressedImage with the JPEG bytes as-is, CameraInfo) for one camera sample_data."""
    stamp, fid = us_to_ns(sd["timestamp"]), frame_id(sd["channel"], "camera")
    path = dataroot / sd["filename"]
    data = path.read_bytes()
    problem = image_bytes_problem(data)
    if problem is not None:
        raise ValueError(f"image {path}: {problem}")
    return (make_compressed_image(lookup, data, "jpeg", stamp, fid),
            make_camera_info(lookup, K, sd["width"], sd["height"], stamp, fid))


def lidar_message(dataroot: Path, sd: dict):
    """LIDAR_TOP PointCloud2: the .pcd.bin bytes are already x, y, z, intensity, ring float32."""
    data = (dataroot / sd["filename"]).read_bytes()
    if len(data) % LIDAR_DTYPE.itemsize:
        raise ValueError(f"{sd['filename']}: {len(data)} bytes is not a whole number of points")
    points = np.frombuffer(data, dtype=LIDAR_DTYPE)
    return array_to_pointcloud2(lookup, points, us_to_ns(sd["timestamp"]), sd["channel"],
                                data=data)


def radar_message(dataroot: Path, sd: dict):
    """Radar PointCloud2 with the exact nuScenes layout (18 fields, 43-byte points)."""
    dtype, body, n = read_binary_pcd(dataroot / sd["filename"])
    points = np.frombuffer(body, dtype=dtype, count=n)
    return array_to_pointcloud2(lookup, points, us_to_ns(sd["timestamp"]), sd["channel"],
                                data=body)


def _transform(parent: str, child: str, stamp_ns: int, translation, rotation_wxyz):
    w, x, y, z = (float(v) for v in rotation_wxyz)
    tx, ty, tz = (float(v) for v in translation)
    return lookup(T_TRANSFORM_STAMPED)(
        header=make_header(lookup, stamp_ns, parent), child_frame_id=child,
        transform=lookup(T_TRANSFORM)(
            translation=lookup(T_VECTOR3)(x=tx, y=ty, z=tz),
            rotation=lookup(T_QUATERNION)(x=x, y=y, z=z, w=w)))


def tf_static_message(calibrations: list[tuple[str, str, dict]], stamp_ns: int):
    """base_link -> every sensor frame; ``calibrations`` are (channel, modality, record)."""
    return lookup(T_TF_MESSAGE)(transforms=[
        _transform("base_link", frame_id(ch, mod), stamp_ns, cs["translation"], cs["rotation"])
        for ch, mod, cs in calibrations])


def tf_pose_message(ego_pose: dict):
    """map -> base_link at one ego pose."""
    stamp = us_to_ns(ego_pose["timestamp"])
    return lookup(T_TF_MESSAGE)(transforms=[
        _transform("map", "base_link", stamp, ego_pose["translation"], ego_pose["rotation"])])


def odom_message(ego_pose: dict):
    """/odom: map -> base_link at one ego pose, stamped with its timestamp. No twist or
    covariance is known (zeros); consumers use the poses to motion-compensate sensors."""
    stamp = us_to_ns(ego_pose["timestamp"])
    w, x, y, z = (float(v) for v in ego_pose["rotation"])
    tx, ty, tz = (float(v) for v in ego_pose["translation"])
    vec = lookup(T_VECTOR3)
    pose = lookup(T_POSE)(
        position=lookup(T_POINT)(x=tx, y=ty, z=tz),
        orientation=lookup(T_QUATERNION)(x=x, y=y, z=z, w=w))
    return lookup(T_ODOMETRY)(
        header=make_header(lookup, stamp, "map"), child_frame_id="base_link",
        pose=lookup(T_POSE_WITH_COVARIANCE)(pose=pose, covariance=np.zeros(36)),
        twist=lookup(T_TWIST_WITH_COVARIANCE)(
            twist=lookup(T_TWIST)(linear=vec(x=0.0, y=0.0, z=0.0),
                                  angular=vec(x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36)))


def gt_grid_message(target: BevTarget, grid: BevGrid, stamp_ns: int):
    """/gt/vehicle_grid: visibility level per vehicle cell (see GT_SCALE)."""
    values = (target.visibility.astype(np.int16) * GT_SCALE).astype(np.int8)
    info = GridInfo.of(grid)
    return occupancy_grid(lookup, values, info, stamp_ns, "base_link")
