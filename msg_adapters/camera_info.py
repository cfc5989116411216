"""sensor_msgs/CameraInfo <-> intrinsics."""

from __future__ import annotations

import numpy as np

from msg_adapters.common import Lookup, make_header
from msg_adapters.errors import MessageError
from msg_adapters.msg_types import T_CAMERA_INFO, T_ROI


def camera_info_to_intrinsics(msg) -> tuple[np.ndarray, tuple[int, int]]:
    """CameraInfo -> (K (3, 3) float64, (height, width))."""
    k = np.asarray(msg.k, dtype=np.float64)
    if k.size != 9:
        raise MessageError(f"CameraInfo.k must have 9 values, got {k.size}")
    K = k.reshape(3, 3)
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or \
            K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
        raise MessageError(f"CameraInfo.k is not a valid pinhole matrix: {K.tolist()}")
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0:
        raise MessageError(f"CameraInfo has no image size ({w}x{h})")
    return K, (h, w)


def make_camera_info(lookup: Lookup, K: np.ndarray, width: int, height: int, stamp_ns: int,
                     frame_id: str):
    """CameraInfo for rectified images: K, P = [K | 0], no distortion, identity R."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    P = np.zeros((3, 4))
    P[:, :3] = K
    roi = lookup(T_ROI)(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return lookup(T_CAMERA_INFO)(
        header=make_header(lookup, stamp_ns, frame_id), height=int(height), width=int(width),
        distortion_model="plumb_bob", d=np.zeros(5), k=K.reshape(-1), r=np.eye(3).reshape(-1),
        p=P.reshape(-1), binning_x=0, binning_y=0, roi=roi)
