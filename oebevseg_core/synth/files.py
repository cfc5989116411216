"""Sensor files in the exact nuScenes on-disk formats."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from oebevseg_core.types import RADAR_FIELDS

# Field sizes and PCD types of the nuScenes radar file (Continental ARS 408-21).
_RADAR_SIZES = (4, 4, 4, 1, 2, 4, 4, 4, 4, 4, 1, 1, 1, 1, 1, 1, 1, 1)
_RADAR_TYPES = ("F", "F", "F", "I", "I", "F", "F", "F", "F", "F", "I", "I", "I", "I", "I", "I",
                "I", "I")
RADAR_DTYPE = np.dtype([(name, {("F", 4): "<f4", ("I", 1): "i1", ("I", 2): "<i2"}[(t, s)])
                        for name, t, s in zip(RADAR_FIELDS, _RADAR_TYPES, _RADAR_SIZES)])


def write_lidar_bin(path: Path, points: np.ndarray) -> None:
    """``.pcd.bin``: float32 x, y, z, intensity, ring per point, no header."""
    pts = np.ascontiguousarray(points, dtype="<f4")
    if pts.ndim != 2 or pts.shape[1] != 5:
        raise ValueError(f"LiDAR points must be (N, 5), got {pts.shape}")
    path.write_bytes(pts.tobytes())


def write_radar_pcd(path: Path, points: np.ndarray) -> None:
    """Binary PCD v0.7 with the 18 nuScenes radar fields.

    nuScenes files end with a byte after the last point, and the devkit's reader relies on it
    (it asserts ``end < len(data)`` for every field), so one newline follows the data.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, len(RADAR_FIELDS))
    rec = np.zeros(len(pts), dtype=RADAR_DTYPE)
    for k, name in enumerate(RADAR_FIELDS):
        rec[name] = pts[:, k]
    n = len(rec)
    if n == 0:
        # The devkit reads a first point whose NaN marks an empty cloud.
        rec = np.zeros(1, dtype=RADAR_DTYPE)
        rec["x"] = np.nan
        n = 1
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(RADAR_FIELDS)}\n"
        f"SIZE {' '.join(map(str, _RADAR_SIZES))}\n"
        f"TYPE {' '.join(_RADAR_TYPES)}\n"
        f"COUNT {' '.join(['1'] * len(RADAR_FIELDS))}\n"
        f"WIDTH {n}\n"
        "HEIGHT 1\n"
        "VIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {n}\n"
        "DATA binary\n"
    )
    path.write_bytes(header.encode("ascii") + rec.tobytes() + b"\n")
