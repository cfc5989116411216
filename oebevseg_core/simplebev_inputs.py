"""SimpleBEV's input preparation (aharley/simple_bev ``nuscenesdataset.py`` at evaluation):
the part of ``preprocess.prepare_frame`` that the imported SimpleBEV models take instead of
ours, so that they see what they were trained on.

- Images: PIL's nearest-neighbour resize of the whole image to the model's input (no crop;
  ``img_transform`` with ``resize_dims = final_dim``), the intrinsics scaled by (W'/W, H'/H)
  without a half-pixel shift (``utils.geom.scale_intrinsics``), skew dropped.
- Radar: the points' 16 features (``RADAR_FEATURES``) written into the reference camera's
  voxels (``utils.vox.get_feat_occupancy``): a point inside the grid goes to its nearest voxel
  centre; none within 0.1 voxel of the camera's origin; voxel (0, 0, 0) is always empty. Where
  several points share a voxel SimpleBEV keeps a random one (``torch.randperm``); we keep the
  last in the frame's order, so that a frame always gives the same input.
"""

from __future__ import annotations

import numpy as np

from oebevseg_core.grid import BevGrid
from oebevseg_core.types import RADAR_COLUMNS, RADAR_FEATURES


def nearest_indices(n_in: int, n_out: int) -> np.ndarray:
    """The source index of each output pixel in PIL's nearest resize: floor((i + 0.5) n_in /
    n_out)."""
    return np.minimum(np.floor((np.arange(n_out) + 0.5) * (n_in / n_out)).astype(np.int64),
                      n_in - 1)


def resize_nearest(img: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """(H, W, C) -> (H', W', C) as PIL's ``Image.resize(size, Image.NEAREST)``."""
    h, w = img.shape[:2]
    return img[nearest_indices(h, out_hw[0])][:, nearest_indices(w, out_hw[1])]


def scaled_intrinsics(K: np.ndarray, in_hw: tuple[int, int], out_hw: tuple[int, int]
                      ) -> np.ndarray:
    """geom.py's scale_intrinsics for a whole-image resize: fx, cx by W'/W; fy, cy by H'/H."""
    sx, sy = out_hw[1] / in_hw[1], out_hw[0] / in_hw[0]
    out = np.zeros((3, 3), dtype=np.float64)
    out[0, 0], out[0, 2] = K[0, 0] * sx, K[0, 2] * sx
    out[1, 1], out[1, 2] = K[1, 1] * sy, K[1, 2] * sy
    out[2, 2] = 1.0
    return out


def camera_grid_bounds(grid: BevGrid, centroid: tuple[float, float, float]):
    """SimpleBEV's (min, voxel size, count) per camera axis x, y, z for ``grid`` read as its
    bounds (see ModelConfig.ref_camera)."""
    cx, cy, cz = centroid
    nz, nx = grid.shape
    return ((grid.xmin + cx, (grid.xmax - grid.xmin) / nx, nx),
            (grid.zmin + cy, (grid.zmax - grid.zmin) / grid.z_bins, grid.z_bins),
            (grid.ymin + cz, (grid.ymax - grid.ymin) / nz, nz))


def voxelize_radar(grid: BevGrid, centroid: tuple[float, float, float],
                   radar: np.ndarray | None, ref_T_ego: np.ndarray) -> np.ndarray:
    """Radar (M, 19) RADAR_COLUMNS in base_link -> float32 (16 * Y, Z, X) on the reference
    camera's grid, channel f * Y + y (segnet.py's metaradar layout)."""
    (x0, dx, nx), (y0, dy, ny), (z0, dz, nz) = camera_grid_bounds(grid, centroid)
    nf = len(RADAR_FEATURES)
    vox = np.zeros((nz * ny * nx, nf), dtype=np.float32)
    if radar is not None and len(radar):
        if radar.shape[1] != len(RADAR_COLUMNS):
            raise ValueError(f"radar points must have {len(RADAR_COLUMNS)} columns "
                             f"(RADAR_COLUMNS), got {radar.shape[1]}")
        p = radar[:, :3].astype(np.float64) @ ref_T_ego[:3, :3].T + ref_T_ego[:3, 3]
        mem = (p - (x0, y0, z0)) / (dx, dy, dz) - 0.5
        origin = -np.array([x0, y0, z0]) / (dx, dy, dz) - 0.5
        size = np.array([nx, ny, nz])
        keep = (np.all((mem > -0.5) & (mem < size - 0.5), 1) & (mem[:, 2] != 0.0)
                & (np.linalg.norm(mem - origin, axis=1) >= 0.1) & np.isfinite(mem).all(1))
        ix, iy, iz = np.round(mem[keep]).astype(np.int64).T
        vox[(iz * ny + iy) * nx + ix] = np.nan_to_num(radar[keep, 3:])  # the last point wins
        vox[0] = 0.0
    return vox.reshape(nz, ny, nx, nf).transpose(3, 1, 0, 2).reshape(nf * ny, nz, nx)
