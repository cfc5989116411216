"""A synchronised set of messages + rig + ego poses -> SensorFrame: the one helper eval-bag and
the node share, so a bag scored offline and replayed live gives the frames the dataset does.

Motion compensation is the training loader's: every message is put into the reference
stamp's base_link through the ego pose at that message's own stamp
(``ref_T_sensor(inv(pose(ref)), pose(msg), mounting)``). Poses come from /tf (``world_frame ->
base_link``, through ``TfPoses``, the default) or a PoseBuffer filled from odometry: exact
when a pose shares the stamp, interpolated otherwise, held near the ends; without usable ego
poses the whole frame uses the static mountings. ``FrameReport`` records
which, per message.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from msg_adapters.camera_info import camera_info_to_intrinsics
from msg_adapters.common import header_stamp_ns
from msg_adapters.errors import MessageError
from msg_adapters.image import compressed_bytes, image_to_array
from msg_adapters.pointcloud2 import pointcloud2_to_array
from oebevseg_core.geometry import invert_rigid, scale_intrinsics
from oebevseg_core.models.config import Modality
from oebevseg_core.poses import PoseBuffer
from oebevseg_core.preprocess import decode_camera, decode_reduction
from oebevseg_core.sweeps import (
    RadarReading,
    lidar_to_ref,
    radar_to_ref,
    ref_T_sensor,
    stack_lidar,
    stack_radar,
    time_lag_s,
)
from oebevseg_core.types import (
    RADAR_CHANNELS,
    RADAR_FIELDS,
    CameraRig,
    SensorFrame,
)

LIDAR_FIELDS = ("x", "y", "z", "intensity")
# A masked camera's pose: 10 km above the ego looking up, so every voxel is behind it.
MASKED_EGO_T_CAM = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 1e4], [0, 0, 0, 1.0]])


@dataclass
class FrameReport:
    """How a frame was assembled: the pose used per message (by kind) and points dropped."""

    poses: Counter = field(default_factory=Counter)  # kind -> messages
    static_reason: str = ""  # why the static rig was used, if it was
    nonfinite_points: int = 0
    empty_sweeps: int = 0  # LiDAR sweeps of the frame with no (finite) point
    lost_sweeps: Counter = field(default_factory=Counter)  # point topic -> sweeps lost on the way

    @property
    def motion(self) -> str:
        """The weakest pose kind used: exact < interpolated < held < static."""
        for kind in ("static", "held", "interpolated", "exact"):
            if self.poses.get(kind):
                return kind
        return "exact"


def decode_image(msg, K: np.ndarray, hw: tuple[int, int],
                 out_hw: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """CompressedImage or raw Image whose calibration is (K, hw) -> (uint8 (H, W, 3) RGB,
    its intrinsics). A compressed image is decoded as the dataset decodes it
    (``decode_camera``, reduced when ``out_hw`` allows); mono is expanded to RGB."""
    if hasattr(msg, "format"):
        data = compressed_bytes(msg)
        try:
            return decode_camera(data, K, hw, out_hw)
        except ValueError as e:
            raise MessageError(f"CompressedImage ({msg.format!r}): {e}") from None
    arr = image_to_array(msg)
    if arr.dtype != np.uint8:
        raise MessageError(f"Image encoding {msg.encoding!r} is not a camera image")
    rgb = np.repeat(arr[..., None], 3, axis=2) if arr.ndim == 2 else arr
    if rgb.shape[:2] != tuple(hw):
        raise MessageError(f"image is {rgb.shape[1]}x{rgb.shape[0]} but its calibration says "
                           f"{hw[1]}x{hw[0]}")
    return rgb, np.asarray(K, dtype=np.float64)


def _columns(msg, names: tuple[str, ...], what: str) -> np.ndarray:
    """The named scalar fields of a PointCloud2 as float64 columns (N, len(names))."""
    pts = pointcloud2_to_array(msg)
    missing = [n for n in names if n not in (pts.dtype.names or ())]
    if missing:
        raise MessageError(f"{what} PointCloud2 lacks fields {missing} (has "
                           f"{list(pts.dtype.names or ())})")
    for n in names:
        if pts.dtype.fields[n][0].shape != ():
            raise MessageError(f"{what} PointCloud2 field {n!r} has count > 1")
    return np.stack([pts[n].astype(np.float64) for n in names], axis=1) if len(pts) else \
        np.zeros((0, len(names)))


class SweepHistory:
    """The last ``keep`` messages of each point topic, so a frame can take earlier sweeps
    (the dataset's ``prev`` chain) of the message the sync chose."""

    def __init__(self, keep: int) -> None:
        if keep < 1:
            raise ValueError(f"SweepHistory keep must be >= 1, got {keep}")
        self.keep = keep
        self._msgs: dict[str, deque] = {}

    def add(self, topic: str, msg, stamp_ns: int | None = None) -> None:
        stamp = header_stamp_ns(msg) if stamp_ns is None else stamp_ns
        q = self._msgs.setdefault(topic, deque(maxlen=self.keep))
        if q and stamp <= q[-1][0]:  # out of order or a time jump: start the topic afresh
            q.clear()
        q.append((stamp, msg))

    def clear(self) -> None:
        self._msgs.clear()

    def sweeps(self, topic: str, msg, n: int, stamp_ns: int | None = None
               ) -> tuple[list, int]:
        """``msg`` (stamped ``stamp_ns``, default its header's) and up to ``n - 1`` messages
        before it on ``topic``, newest first; and how many sweeps that stack lacks because
        they were lost on the way (sensor topics are best effort): each gap between stacked
        stamps over LOST_GAP periods of the topic (the median interval of its history) counts
        the periods missing in it. The stack is still used, its older sweeps in place of the
        lost ones, as the dataset's ``prev`` chain would; the frame says it is degraded."""
        stamp = header_stamp_ns(msg) if stamp_ns is None else stamp_ns
        q = self._msgs.get(topic, ())
        older = [(s, m) for s, m in q if s < stamp][::-1][:n - 1]
        stamps = [stamp] + [s for s, _ in older]
        return [msg] + [m for _, m in older], _missing(stamps, [s for s, _ in q])


# A gap of more than this many typical periods between two stacked sweeps lost some.
LOST_GAP = 1.5


def _missing(stacked: list[int], history: list[int]) -> int:
    """Sweeps missing between the ``stacked`` stamps (newest first), judged by the median
    interval of ``history`` (at least three intervals; fewer: nothing is judged)."""
    if len(stacked) < 2 or len(history) < 4:
        return 0
    period = float(np.median(np.diff(history)))
    if period <= 0:
        return 0
    gaps = -np.diff(np.asarray(stacked, dtype=np.float64)) / period
    return int(sum(round(g) - 1 for g in gaps if g > LOST_GAP))


@dataclass
class FrameBuilder:
    """Builds SensorFrames for one rig and one model's inputs (its ``Modality``, or c, cr, cl)."""

    rig: CameraRig
    modality: Modality = Modality.CAMERA
    radar: RadarReading = field(default_factory=RadarReading)  # the model's (ModelConfig)
    image_hw: tuple[int, int] | None = None  # the model's input: decode no larger than it needs

    def __post_init__(self) -> None:
        try:
            self.modality = Modality(self.modality)
        except ValueError:
            raise ValueError(f"modality must be c, cr or cl, got {self.modality!r}") from None
        if self.modality.uses_lidar and self.rig.ego_T_lidar is None:
            raise ValueError("the rig has no LiDAR mounting, which a cl model needs")
        if self.modality.uses_radar and not self.rig.ego_T_radars:
            raise ValueError("the rig has no radar mountings, which a cr model needs")

    def build(self, ref_stamp_ns: int, images: dict[str, Any],
              camera_infos: dict[str, Any] | None = None, lidar: list | None = None,
              radars: dict[str, list] | None = None, poses: PoseBuffer | None = None,
              masked: tuple[str, ...] = ()) -> tuple[SensorFrame, FrameReport]:
        """``images``: one message per camera; ``camera_infos``: optional, per camera (the
        rig's K is used without one); ``lidar``: LIDAR_TOP sweeps newest first; ``radars``:
        per radar channel, its sweeps newest first; ``masked``: cameras to leave out (degraded
        mode: a black image and MASKED_EGO_T_CAM, so no voxel is seen by them and lifting and
        PV attention average over the others). Raises MessageError naming what is bad."""
        report = FrameReport()
        place = self._placer(ref_stamp_ns, poses, images, lidar, radars, report, masked)
        imgs, Ks, Ts = [], [], []
        for cam in self.rig.cameras:
            if cam.channel in masked:
                f = decode_reduction((cam.height, cam.width), self.image_hw)
                imgs.append(np.zeros((-(-cam.height // f), -(-cam.width // f), 3), np.uint8))
                Ks.append(scale_intrinsics(cam.pix_T_cam, 1.0 / f, 1.0 / f) if f > 1 else
                          np.asarray(cam.pix_T_cam, dtype=np.float64))
                Ts.append(MASKED_EGO_T_CAM)
                continue
            if cam.channel not in images:
                raise MessageError(f"no {cam.channel} image in the set")
            msg = images[cam.channel]
            K, hw = self._calibration(cam, (camera_infos or {}).get(cam.channel))
            try:
                rgb, K = decode_image(msg, K, hw, self.image_hw)
            except MessageError as e:
                raise MessageError(f"{cam.channel}: {e}") from None
            imgs.append(rgb)
            Ks.append(K)
            Ts.append(place(msg, cam.ego_T_cam))
        if len({im.shape for im in imgs}) != 1:
            sizes = [f"{c} {im.shape[1]}x{im.shape[0]}" for c, im in zip(self.rig.names, imgs)]
            raise MessageError(f"camera images differ in size: {', '.join(sizes)}")
        frame = SensorFrame(stamp_ns=int(ref_stamp_ns), images=np.stack(imgs),
                            intrinsics=np.stack(Ks), ego_T_cams=np.stack(Ts))
        if self.modality.uses_lidar:
            frame.lidar = self._lidar(lidar, place, report)
        elif self.modality.uses_radar:
            frame.radar = self._radar(ref_stamp_ns, radars, place, report)
        return frame, report

    def _placer(self, ref_stamp_ns, poses, images, lidar, radars, report, masked=()):
        """A function (msg, mounting) -> mounting compensated into the reference base_link."""
        stamps = [ref_stamp_ns] + [header_stamp_ns(m) for c, m in images.items()
                                   if c not in masked]
        stamps += [header_stamp_ns(m) for m in (lidar or [])]
        stamps += [header_stamp_ns(m) for ms in (radars or {}).values() for m in ms]
        found = {} if poses is not None else None
        if poses is not None:
            for s in stamps:
                p = poses.lookup(s)
                if p is None:
                    span = poses.span_ns
                    report.static_reason = (
                        "no odometry received" if span is None else
                        f"no pose near {s} ns (odometry covers {span[0]}..{span[1]} ns)")
                    found = None
                    break
                found[s] = p
        else:
            report.static_reason = "no odometry given"
        if found is None:
            def static(msg, mounting):
                report.poses["static"] += 1
                return np.asarray(mounting, dtype=np.float64)
            return static
        ego_T_global = invert_rigid(found[ref_stamp_ns].global_T_ego)

        def compensated(msg, mounting):
            p = found[header_stamp_ns(msg)]
            report.poses[p.kind] += 1
            return ref_T_sensor(ego_T_global, p.global_T_ego, mounting)
        return compensated

    def _calibration(self, cam, info) -> tuple[np.ndarray, tuple[int, int]]:
        """(K, (height, width)) from the camera_info when there is one, else from the rig."""
        if info is None:
            return np.asarray(cam.pix_T_cam, dtype=np.float64), (cam.height, cam.width)
        try:
            K, size = camera_info_to_intrinsics(info)
        except MessageError as e:
            raise MessageError(f"{cam.channel} camera_info: {e}") from None
        return K, tuple(size)

    def _lidar(self, sweeps, place, report) -> np.ndarray:
        if not sweeps:
            raise MessageError("no LIDAR_TOP sweep in the set")
        chunks = []
        for msg in sweeps:
            try:
                pts = _columns(msg, LIDAR_FIELDS, "LiDAR").astype(np.float32)
            except MessageError as e:
                raise MessageError(f"LiDAR: {e}") from None
            ok = np.isfinite(pts).all(1)
            report.nonfinite_points += int((~ok).sum())
            report.empty_sweeps += int(not ok.any())  # used, and the frame said degraded
            chunks.append(lidar_to_ref(pts[ok], place(msg, self.rig.ego_T_lidar)))
        return stack_lidar(chunks)

    def _radar(self, ref_stamp_ns, radars, place, report) -> np.ndarray:
        chunks = []
        # The dataset's order for nuScenes' radars, then any others in the rig's order.
        order = [c for c in RADAR_CHANNELS if c in self.rig.ego_T_radars] + \
            [c for c in self.rig.ego_T_radars if c not in RADAR_CHANNELS]
        for ch in order:
            for msg in (radars or {}).get(ch, []):
                try:
                    pts = self.radar.keep(_columns(msg, RADAR_FIELDS, ch))
                except MessageError as e:
                    raise MessageError(f"{ch}: {e}") from None
                ok = np.isfinite(pts).all(1)
                report.nonfinite_points += int((~ok).sum())
                if not ok.any():
                    continue
                lag = time_lag_s(ref_stamp_ns, header_stamp_ns(msg))
                chunks.append(radar_to_ref(pts[ok], place(msg, self.rig.ego_T_radars[ch]), lag,
                                           self.radar.rotate_velocities))
        return stack_radar(chunks)
