"""The BEV grid: the one convention every tensor, target and OccupancyGrid follows.

A BEV tensor is ``[..., Y, X]``: row ``r`` holds y = ymin + (r + 0.5) * res and column ``c``
holds x = xmin + (c + 0.5) * res, in ``base_link`` (x forward, y left, z up). That is exactly
``nav_msgs/OccupancyGrid`` order with the origin at (xmin, ymin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Paper Table VI / Bi-Surround Scan zones A, B, C: Chebyshev distance bounds in metres.
ZONE_BOUNDS_M = (0.0, 20.0, 35.0, 50.0)


@dataclass(frozen=True)
class BevGrid:
    """Metric extent and resolution of the BEV grid (all values in metres)."""

    xmin: float = -50.0
    xmax: float = 50.0
    ymin: float = -50.0
    ymax: float = 50.0
    zmin: float = -5.0
    zmax: float = 5.0
    resolution: float = 0.5
    z_bins: int = 8

    def __post_init__(self) -> None:
        if self.resolution <= 0:
            raise ValueError(f"BevGrid.resolution must be positive, got {self.resolution}")
        if self.z_bins < 1:
            raise ValueError(f"BevGrid.z_bins must be >= 1, got {self.z_bins}")
        for lo, hi, name in ((self.xmin, self.xmax, "x"), (self.ymin, self.ymax, "y"),
                             (self.zmin, self.zmax, "z")):
            if not hi > lo:
                raise ValueError(f"BevGrid {name} bounds must satisfy min < max, got [{lo}, {hi})")
        for span, name in ((self.xmax - self.xmin, "x"), (self.ymax - self.ymin, "y")):
            cells = span / self.resolution
            if abs(cells - round(cells)) > 1e-6:
                raise ValueError(f"BevGrid {name} span {span} m is not a whole number of "
                                 f"{self.resolution} m cells")

    @property
    def nx(self) -> int:
        return int(round((self.xmax - self.xmin) / self.resolution))

    @property
    def ny(self) -> int:
        return int(round((self.ymax - self.ymin) / self.resolution))

    @property
    def shape(self) -> tuple[int, int]:
        """(Y, X): the trailing shape of every BEV tensor."""
        return (self.ny, self.nx)

    @property
    def z_resolution(self) -> float:
        return (self.zmax - self.zmin) / self.z_bins

    def xy_to_cell(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Metric (x, y) in base_link -> (row, col) integer cell indices (may be out of range:
        anything beyond the grid, however far, or NaN, becomes -1 or the size)."""
        col = np.floor((np.asarray(x, dtype=np.float64) - self.xmin) / self.resolution)
        row = np.floor((np.asarray(y, dtype=np.float64) - self.ymin) / self.resolution)
        return _index(row, self.ny), _index(col, self.nx)

    def xy_to_cell_float(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Continuous cell coordinates (row, col) where cell centres sit at integers."""
        col = (np.asarray(x, dtype=np.float64) - self.xmin) / self.resolution - 0.5
        row = (np.asarray(y, dtype=np.float64) - self.ymin) / self.resolution - 0.5
        return row, col

    def cell_to_xy(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) cell indices -> metric (x, y) of the cell centres."""
        x = self.xmin + (np.asarray(col, dtype=np.float64) + 0.5) * self.resolution
        y = self.ymin + (np.asarray(row, dtype=np.float64) + 0.5) * self.resolution
        return x, y

    def z_to_bin(self, z: np.ndarray) -> np.ndarray:
        """Height -> bin index (out of range as in ``xy_to_cell``)."""
        return _index(np.floor((np.asarray(z, dtype=np.float64) - self.zmin)
                               / self.z_resolution), self.z_bins)

    def in_bounds(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        row, col = np.asarray(row), np.asarray(col)
        return (row >= 0) & (row < self.ny) & (col >= 0) & (col < self.nx)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Metric (x, y) of every cell centre, each [Y, X]."""
        rows, cols = np.meshgrid(np.arange(self.ny), np.arange(self.nx), indexing="ij")
        return self.cell_to_xy(rows, cols)

    def voxel_centers(self) -> np.ndarray:
        """Metric centres of every voxel, float32 [Z, Y, X, 3] (x, y, z in base_link)."""
        x, y = self.cell_centers()
        z = self.zmin + (np.arange(self.z_bins) + 0.5) * self.z_resolution
        out = np.empty((self.z_bins, self.ny, self.nx, 3), dtype=np.float32)
        out[..., 0] = x[None]
        out[..., 1] = y[None]
        out[..., 2] = z[:, None, None]
        return out

    def zone_index(self) -> np.ndarray:
        """Distance zone per cell, int [Y, X]: 0 = A [0, 20), 1 = B [20, 35), 2 = C [35, 50] m.

        Chebyshev distance max(|x|, |y|) of the cell centre from the ego origin; cells beyond
        the last bound (only on grids larger than the paper's) fall in the last zone.
        """
        x, y = self.cell_centers()
        d = np.maximum(np.abs(x), np.abs(y))
        return np.clip(np.searchsorted(ZONE_BOUNDS_M[1:-1], d, side="right"), 0, 2)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, d: dict) -> "BevGrid":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"BevGrid: unknown keys {sorted(unknown)}")
        return cls(**d)


def _index(v: np.ndarray, n: int) -> np.ndarray:
    """Floored float indices as int64, those outside [0, n) (NaN and 1e30 included) clipped
    to -1 or n, so the cast is exact and never warns."""
    return np.clip(np.nan_to_num(v, nan=-1.0), -1, n).astype(np.int64)
