"""Core numpy types shared by the dataset, the bag tools, the model wrapper and the node.

Frames: ``base_link`` is the ego frame at the LIDAR_TOP keyframe (x forward, y left, z up);
cameras are optical (z forward, x right, y down). ``ego_T_cam`` maps camera-optical points to
base_link, ``pix_T_cam`` (the intrinsics) maps camera-optical points to pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CAMERA_ORDER: tuple[str, ...] = (
    "CAM_FRONT_LEFT",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
)
RADAR_CHANNELS: tuple[str, ...] = (
    "RADAR_FRONT",
    "RADAR_FRONT_LEFT",
    "RADAR_FRONT_RIGHT",
    "RADAR_BACK_LEFT",
    "RADAR_BACK_RIGHT",
)
LIDAR_CHANNEL = "LIDAR_TOP"
# The 18 nuScenes radar fields, in file order.
RADAR_FIELDS: tuple[str, ...] = (
    "x", "y", "z", "dyn_prop", "id", "rcs", "vx", "vy", "vx_comp", "vy_comp",
    "is_quality_valid", "ambig_state", "x_rms", "y_rms", "invalid_state", "pdh0",
    "vx_rms", "vy_rms",
)
# SensorFrame.radar columns: the 18 fields, then the sweep's time lag behind the keyframe (s).
RADAR_COLUMNS: tuple[str, ...] = RADAR_FIELDS + ("time_lag",)
# What the model rasterises: every column but x, y, z (16, as SimpleBEV's radar features).
RADAR_FEATURES: tuple[str, ...] = RADAR_COLUMNS[3:]


def _check_shape(name: str, arr: np.ndarray, shape: tuple) -> None:
    """Raise ValueError if ``arr`` does not match ``shape`` (None = any size)."""
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name} must have shape {want}, got {list(arr.shape)}")


@dataclass(frozen=True)
class CameraModel:
    """One pinhole camera: intrinsics for an image of (height, width), and its mounting."""

    channel: str
    width: int
    height: int
    pix_T_cam: np.ndarray  # (3, 3)
    ego_T_cam: np.ndarray  # (4, 4) camera optical -> base_link


@dataclass(frozen=True)
class CameraRig:
    """The sensor rig: its cameras in the order the model's slots take them (nuScenes' six in
    CAMERA_ORDER, or any other set) plus LiDAR/radar mountings."""

    cameras: tuple[CameraModel, ...]
    ego_T_lidar: np.ndarray | None = None
    ego_T_radars: dict[str, np.ndarray] = field(default_factory=dict)
    grid: "object | None" = None  # the BevGrid the calibration was written for, if known

    def __post_init__(self) -> None:
        names = self.names
        if not names:
            raise ValueError("CameraRig needs at least one camera")
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"CameraRig cameras {twice} are listed more than once")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(c.channel for c in self.cameras)

    @property
    def intrinsics(self) -> np.ndarray:
        return np.stack([c.pix_T_cam for c in self.cameras]).astype(np.float64)

    @property
    def ego_T_cams(self) -> np.ndarray:
        return np.stack([c.ego_T_cam for c in self.cameras]).astype(np.float64)


@dataclass
class SensorFrame:
    """One synchronised set of sensor data in base_link (see module docstring for frames)."""

    stamp_ns: int
    images: np.ndarray  # uint8 (N, H, W, 3) RGB in the rig's camera order (N 6: CAMERA_ORDER)
    intrinsics: np.ndarray  # float (N, 3, 3) for those pixels
    ego_T_cams: np.ndarray  # float (N, 4, 4) camera optical -> base_link
    lidar: np.ndarray | None = None  # float32 (N, 4) x, y, z, intensity in base_link
    radar: np.ndarray | None = None  # float32 (M, 19): RADAR_COLUMNS, in base_link

    def __post_init__(self) -> None:
        if self.images.dtype != np.uint8:
            raise ValueError(f"SensorFrame.images must be uint8, got {self.images.dtype}")
        _check_shape("SensorFrame.images", self.images, (None, None, None, 3))
        n = len(self.images)
        if n == 0:
            raise ValueError("SensorFrame.images holds no camera")
        _check_shape("SensorFrame.intrinsics", self.intrinsics, (n, 3, 3))
        _check_shape("SensorFrame.ego_T_cams", self.ego_T_cams, (n, 4, 4))
        if self.lidar is not None:
            _check_shape("SensorFrame.lidar", self.lidar, (None, 4))
        if self.radar is not None:
            if self.radar.ndim != 2 or self.radar.shape[1] != len(RADAR_COLUMNS):
                raise ValueError(f"SensorFrame.radar must be (M, {len(RADAR_COLUMNS)}) "
                                 f"(RADAR_COLUMNS), got {self.radar.shape}")

    @property
    def image_hw(self) -> tuple[int, int]:
        return int(self.images.shape[1]), int(self.images.shape[2])


@dataclass
class BevTarget:
    """Ground truth on the BEV grid, every array [Y, X] (offset [2, Y, X]).

    ``visibility`` holds the nuScenes visibility level (1..4) of the vehicle covering a cell
    and 0 for background; ``offset`` is (d_col, d_row): the vector from the cell centre to its
    instance centre, in cells, zero off vehicles; ``instance`` is 0 for background.
    """

    vehicle: np.ndarray  # float32 {0, 1}
    visibility: np.ndarray  # uint8 0..4
    center: np.ndarray  # float32 [0, 1]
    offset: np.ndarray  # float32 (2, Y, X)
    instance: np.ndarray  # int32

    def __post_init__(self) -> None:
        shape = self.vehicle.shape
        for name in ("visibility", "center", "instance"):
            if getattr(self, name).shape != shape:
                raise ValueError(f"BevTarget.{name} shape {getattr(self, name).shape} != "
                                 f"vehicle shape {shape}")
        if self.offset.shape != (2, *shape):
            raise ValueError(f"BevTarget.offset must be (2, {shape[0]}, {shape[1]}), "
                             f"got {self.offset.shape}")

    def valid_mask(self, visibility_filter: bool) -> np.ndarray:
        """Cells that count in the loss and the metric, float32 [Y, X].

        Unfiltered: every cell. Visibility filtering (paper Table II/VI): cells of vehicles
        whose visibility level is 1 (0-40 % visible in the six cameras) are ignored.
        """
        if not visibility_filter:
            return np.ones_like(self.vehicle, dtype=np.float32)
        return (self.visibility != 1).astype(np.float32)


@dataclass
class BevPrediction:
    """Model output for one frame, numpy, in the BEV grid order."""

    vehicle_prob: np.ndarray  # float32 [Y, X] in [0, 1]
    center: np.ndarray  # float32 [Y, X] in [0, 1]
    offset: np.ndarray  # float32 (2, Y, X), cells
    stamp_ns: int = 0
