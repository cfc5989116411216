"""Point sweeps into the keyframe's base_link: the one path the dataset (devkit files) and the
bag tools (PointCloud2 messages) share, so both give the same SensorFrame points bit for bit.

``ref_T_sensor`` is the motion-compensated mounting: sensor (at its own timestamp) -> ego at
that timestamp -> global -> ego at the reference (LIDAR_TOP keyframe) timestamp.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from oebevseg_core.geometry import transform_points
from oebevseg_core.types import RADAR_COLUMNS, RADAR_FIELDS

# Column indices of RADAR_FIELDS the state filters and velocity rotations read.
_DYN_PROP, _AMBIG, _INVALID = (RADAR_FIELDS.index(n) for n in
                               ("dyn_prop", "ambig_state", "invalid_state"))
_VX, _VX_COMP = RADAR_FIELDS.index("vx"), RADAR_FIELDS.index("vx_comp")


@dataclass(frozen=True)
class RadarFilter:
    """The devkit's radar state filters (its defaults); use all_states() to keep everything."""

    invalid_states: tuple[int, ...] = (0,)
    dynprop_states: tuple[int, ...] = tuple(range(7))
    ambig_states: tuple[int, ...] = (3,)

    @classmethod
    def all_states(cls) -> "RadarFilter":
        return cls(tuple(range(18)), tuple(range(18)), tuple(range(18)))

    def keep(self, points: np.ndarray) -> np.ndarray:
        """Rows of ``points`` (N, 18) in RADAR_FIELDS order that pass the three filters, as
        the devkit's ``RadarPointCloud.from_file`` applies them (a NaN anywhere in the first
        point means an empty sweep there, so it does here)."""
        if len(points) == 0 or np.isnan(points[0]).any():
            return points[:0]
        ok = (np.isin(points[:, _INVALID], self.invalid_states)
              & np.isin(points[:, _DYN_PROP], self.dynprop_states)
              & np.isin(points[:, _AMBIG], self.ambig_states))
        return points[ok]


@dataclass(frozen=True)
class RadarReading:
    """How a radar sweep becomes a frame's points: the devkit's state filters (``states``),
    the points within a square of half-side ``min_distance_m`` around the sensor dropped (the
    devkit's ``PointCloud.remove_close``, in the sensor's x and y; 0 keeps them), and whether
    the velocity pairs are rotated into base_link with the positions (ours) or left in the
    radar's own frame (the devkit's ``PointCloud.transform`` moves positions only)."""

    states: RadarFilter = field(default_factory=RadarFilter)
    min_distance_m: float = 0.0
    rotate_velocities: bool = True

    @classmethod
    def simplebev(cls) -> "RadarReading":
        """SimpleBEV's (nuscenesdataset.py ``get_radar_data`` with its default
        use_radar_filters=False): every state kept, remove_close(2.2), velocities as the
        devkit's transform leaves them, in each radar's frame."""
        return cls(RadarFilter.all_states(), 2.2, False)

    def keep(self, points: np.ndarray) -> np.ndarray:
        """Rows of ``points`` (N, 18) in RADAR_FIELDS order, in the sensor's frame, that pass
        the state filters and lie outside the dropped square."""
        points = self.states.keep(points)
        if self.min_distance_m > 0:
            r = self.min_distance_m
            close = (np.abs(points[:, 0]) < r) & (np.abs(points[:, 1]) < r)
            points = points[~close]
        return points


def ref_T_sensor(ego_T_global_ref: np.ndarray, global_T_ego: np.ndarray,
                 ego_T_sensor: np.ndarray) -> np.ndarray:
    """sensor (at its own stamp) -> reference base_link; evaluated in this order everywhere."""
    return ego_T_global_ref @ global_T_ego @ ego_T_sensor


def time_lag_s(ref_stamp_ns: int, stamp_ns: int) -> float:
    """How far (seconds) a sweep lies behind the reference stamp."""
    return (int(ref_stamp_ns) - int(stamp_ns)) * 1e-9


def lidar_to_ref(points: np.ndarray, ref_T: np.ndarray) -> np.ndarray:
    """(N, 4) x, y, z, intensity (float32) in the sensor frame -> float64 in base_link."""
    return transform_points(ref_T, points)


def radar_to_ref(points: np.ndarray, ref_T: np.ndarray, lag_s: float,
                 rotate_velocities: bool = True) -> np.ndarray:
    """(N, 18) RADAR_FIELDS (float64, already filtered) in the sensor frame -> (N, 19)
    RADAR_COLUMNS in base_link: positions and (with ``rotate_velocities``) both velocity
    pairs rotated, the lag appended."""
    pts = np.array(points, dtype=np.float64, copy=True)
    pts[:, :3] = transform_points(ref_T, pts[:, :3])
    if rotate_velocities:
        R2 = ref_T[:2, :2]
        pts[:, _VX:_VX + 2] = pts[:, _VX:_VX + 2] @ R2.T
        pts[:, _VX_COMP:_VX_COMP + 2] = pts[:, _VX_COMP:_VX_COMP + 2] @ R2.T
    return np.c_[pts, np.full(len(pts), lag_s)]


def stack_radar(chunks: list[np.ndarray]) -> np.ndarray:
    """The radar sweeps of one frame as SensorFrame.radar (float32 (M, 19))."""
    if not chunks:
        return np.zeros((0, len(RADAR_COLUMNS)), dtype=np.float32)
    return np.concatenate(chunks).astype(np.float32)


def stack_lidar(chunks: list[np.ndarray]) -> np.ndarray:
    """The LiDAR sweeps of one frame as SensorFrame.lidar (float32 (N, 4))."""
    if not chunks:
        return np.zeros((0, 4), dtype=np.float32)
    return np.concatenate(chunks).astype(np.float32)
