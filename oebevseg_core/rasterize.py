"""Radar and LiDAR points -> BEV channels (parameter-free; part of preprocessing)."""

from __future__ import annotations

import numpy as np

from oebevseg_core.grid import BevGrid
from oebevseg_core.types import RADAR_COLUMNS


def _voxel_index(grid: BevGrid, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat (Z, Y, X) voxel index of each point and the mask of points inside the grid."""
    r, c = grid.xy_to_cell(xyz[:, 0], xyz[:, 1])
    zb = grid.z_to_bin(xyz[:, 2])
    inside = grid.in_bounds(r, c) & (zb >= 0) & (zb < grid.z_bins) & np.isfinite(xyz).all(1)
    ny, nx = grid.shape
    return (zb * ny + r) * nx + c, inside


def rasterize_radar(grid: BevGrid, radar: np.ndarray | None) -> np.ndarray:
    """Radar (M, 19) in base_link -> float32 (16 * Z, Y, X): per-voxel mean of each feature.

    Channel f * Z + z holds feature RADAR_COLUMNS[3 + f] in height bin z (folded like the
    camera features).
    """
    ny, nx, z = *grid.shape, grid.z_bins
    nf = len(RADAR_COLUMNS) - 3
    out = np.zeros((nf, z * ny * nx), dtype=np.float64)
    if radar is not None and len(radar):
        if radar.shape[1] != len(RADAR_COLUMNS):
            raise ValueError(f"radar points must have {len(RADAR_COLUMNS)} columns "
                             f"(RADAR_COLUMNS), got {radar.shape[1]}")
        idx, inside = _voxel_index(grid, radar[:, :3].astype(np.float64))
        idx, feats = idx[inside], np.nan_to_num(radar[inside, 3:].astype(np.float64))
        counts = np.bincount(idx, minlength=z * ny * nx)
        for f in range(nf):
            out[f] = np.bincount(idx, weights=feats[:, f], minlength=z * ny * nx)
        out /= np.maximum(counts, 1)
    return out.reshape(nf * z, ny, nx).astype(np.float32)


def rasterize_lidar(grid: BevGrid, lidar: np.ndarray | None) -> np.ndarray:
    """LiDAR (N, 4) in base_link -> float32 (Z, Y, X) binary occupancy per height bin."""
    ny, nx, z = *grid.shape, grid.z_bins
    occ = np.zeros(z * ny * nx, dtype=np.float32)
    if lidar is not None and len(lidar):
        idx, inside = _voxel_index(grid, lidar[:, :3].astype(np.float64))
        occ[idx[inside]] = 1.0
    return occ.reshape(z, ny, nx)
