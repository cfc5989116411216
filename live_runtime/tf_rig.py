"""The rig of one synchronised set from the TF tree and the cameras' camera_info: each
sensor's mounting is ``frame_id <- header.frame_id`` of its own message, each camera's
intrinsics and image size its camera_info's. What the frame builder gets from a rig YAML
otherwise, taken from the robot's own /tf_static instead.

A camera whose image and camera_info name different frames, a camera without a camera_info
yet, or a frame the tree does not know raises MessageError naming the camera (or sensor),
so the set is dropped and counted against that topic.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from live_runtime.tf_buffer import StaticEdges, TfBuffer, TfError
from msg_adapters.camera_info import camera_info_to_intrinsics
from msg_adapters.common import header_stamp_ns
from msg_adapters.errors import MessageError
from oebevseg_core.types import CameraModel, CameraRig


def _frame(msg) -> str:
    return str(msg.header.frame_id).lstrip("/")


def _mounting(tf: TfBuffer, base: str, what: str, msg, static: StaticEdges | None):
    try:
        return tf.lookup(base, _frame(msg), header_stamp_ns(msg), static=static).matrix
    except TfError as e:
        raise MessageError(f"{what}: {e}") from None


def rig_from_tf(tf: TfBuffer, base: str, order: tuple[str, ...], images: Mapping[str, object],
                infos: Mapping[str, object], lidar: list | None = None,
                radars: Mapping[str, list] | None = None, masked: tuple[str, ...] = (),
                static: StaticEdges | None = None) -> CameraRig:
    """``order``: the cameras in the model's slot order; ``images`` / ``infos``: per camera,
    the set's messages; ``lidar``: its sweeps newest first; ``radars``: per channel, its
    sweeps newest first; ``static``: the static tree the set was decided under (default: the
    buffer's now)."""
    cameras: dict[str, CameraModel] = {}
    for cam in order:
        info = infos.get(cam)
        if cam in masked:
            continue
        if info is None:
            raise MessageError(f"{cam}: no camera_info received yet (calibration from TF "
                               f"takes the intrinsics from it)")
        if cam not in images:
            raise MessageError(f"no {cam} image in the set")
        image_frame, info_frame = _frame(images[cam]), _frame(info)
        if image_frame != info_frame:
            raise MessageError(f"{cam}: the image is in frame {image_frame!r} but its "
                               f"camera_info in {info_frame!r}")
        try:
            K, (height, width) = camera_info_to_intrinsics(info)
        except MessageError as e:
            raise MessageError(f"{cam} camera_info: {e}") from None
        cameras[cam] = CameraModel(cam, int(width), int(height), K,
                                   _mounting(tf, base, cam, images[cam], static))
    if not cameras:
        raise MessageError("every camera is masked")
    some = next(iter(cameras.values()))
    for cam in masked:  # only their size matters: a black image of the others' size
        cameras[cam] = CameraModel(cam, some.width, some.height, some.pix_T_cam,
                                   np.eye(4))
    ego_T_lidar = _mounting(tf, base, "LiDAR", lidar[0], static) if lidar else None
    ego_T_radars = {ch: _mounting(tf, base, ch, ms[0], static)
                    for ch, ms in (radars or {}).items() if ms}
    return CameraRig(tuple(cameras[c] for c in order), ego_T_lidar, ego_T_radars)
