"""Vehicles from the network's heads: instances grouped as Panoptic-DeepLab and FIERY do, and
an oriented box per instance.

Grouping: the centre heatmap's peaks are its cells that equal the maximum of their
``kernel`` x ``kernel`` neighbourhood and exceed ``threshold``; every predicted vehicle cell
(probability > 0.5, the metric's rule) joins the peak nearest to where its predicted offset
points (cell + offset). One instance per peak that gathers at least one cell.

Each vehicle's box is the rectangle along its cells' principal axes (their second moments)
that bounds the cells' corners, its sides scaled down (never up) to the area the cells cover
(more robust on a coarse grid than the minimum-area rectangle, which snaps a 2-cell-wide
staircase to the grid's axes), in base_link: centre (x, y), length the longer
side, width the shorter, yaw the direction of the longer side. Cells do not say which end is
the front, so yaw is given in [-pi/2, pi/2): the box is the same either way, and
orientation errors are measured modulo pi. Score: the peak's heat times the mean vehicle
probability of the cells, so a confident blob around a weak peak and a strong peak over
faint cells both rank low.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from oebevseg_core.grid import BevGrid

VEHICLE_THRESHOLD = 0.5  # the metric's decision rule (engine.metric.THRESHOLD)


@dataclass(frozen=True)
class InstanceConfig:
    """How peaks are found: a cell is a peak when it is the maximum of its ``kernel`` x
    ``kernel`` neighbourhood (odd, cells) and its heat exceeds ``threshold``."""

    kernel: int = 5
    threshold: float = 0.2

    def __post_init__(self) -> None:
        if not (isinstance(self.kernel, int) and self.kernel >= 1 and self.kernel % 2 == 1):
            raise ValueError(f"InstanceConfig.kernel must be an odd number of cells >= 1, "
                             f"got {self.kernel!r}")
        if not (math.isfinite(self.threshold) and 0.0 <= self.threshold < 1.0):
            raise ValueError(f"InstanceConfig.threshold must be in [0, 1), got "
                             f"{self.threshold!r}")


@dataclass(frozen=True)
class Vehicle:
    """One vehicle in base_link (metres, radians)."""

    x: float
    y: float
    yaw: float  # direction of the longer side, in [-pi/2, pi/2)
    length: float
    width: float
    score: float
    cells: int
    peak: tuple[int, int]  # (row, col) of its centre-heatmap peak


def find_peaks(center: np.ndarray, cfg: InstanceConfig) -> np.ndarray:
    """(P, 2) int (row, col) of the heatmap's peaks, strongest first."""
    heat = np.ascontiguousarray(center, dtype=np.float32)
    local_max = cv2.dilate(heat, np.ones((cfg.kernel, cfg.kernel), np.uint8),
                           borderType=cv2.BORDER_CONSTANT, borderValue=-1.0)
    rows, cols = np.nonzero((heat >= local_max) & (heat > cfg.threshold))
    order = np.argsort(-heat[rows, cols], kind="stable")
    return np.stack([rows[order], cols[order]], axis=1).astype(np.int64)


def group(vehicle_prob: np.ndarray, center: np.ndarray, offset: np.ndarray,
          cfg: InstanceConfig = InstanceConfig()) -> tuple[np.ndarray, np.ndarray]:
    """The instance map (Y, X) int32 (0 background, k for the k-th peak's instance, 1-based
    in peak order) and the peaks (P, 2). ``offset`` is (d_col, d_row) in cells."""
    peaks = find_peaks(center, cfg)
    labels = np.zeros(vehicle_prob.shape, dtype=np.int32)
    rows, cols = np.nonzero(vehicle_prob > VEHICLE_THRESHOLD)
    if len(peaks) == 0 or len(rows) == 0:
        return labels, peaks
    votes_c = cols + offset[0, rows, cols]
    votes_r = rows + offset[1, rows, cols]
    # Nearest peak to each vote, in chunks so that the distance table stays small.
    nearest = np.empty(len(rows), dtype=np.int64)
    pr, pc = peaks[:, 0].astype(np.float64), peaks[:, 1].astype(np.float64)
    step = max(1, 2_000_000 // len(peaks))
    for a in range(0, len(rows), step):
        d2 = (votes_r[a:a + step, None] - pr) ** 2 + (votes_c[a:a + step, None] - pc) ** 2
        nearest[a:a + step] = np.argmin(d2, axis=1)
    labels[rows, cols] = nearest + 1
    return labels, peaks


def box_of_cells(rows: np.ndarray, cols: np.ndarray, grid: BevGrid
                 ) -> tuple[float, float, float, float, float]:
    """(x, y, yaw, length, width): the rectangle along the cells' principal axes that bounds
    their corners, scaled to the cells' area."""
    x, y = grid.cell_to_xy(rows, cols)
    mx, my = float(x.mean()), float(y.mean())
    dx, dy = x - mx, y - my
    cxx, cyy, cxy = float((dx * dx).mean()), float((dy * dy).mean()), float((dx * dy).mean())
    yaw = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)  # the major axis
    c, s = math.cos(yaw), math.sin(yaw)
    along, across = dx * c + dy * s, -dx * s + dy * c
    # A cell's corners reach |c| + |s| half-cells further along a tilted axis than its centre.
    half = 0.5 * grid.resolution * (abs(c) + abs(s))
    a0, a1 = float(along.min()) - half, float(along.max()) + half
    b0, b1 = float(across.min()) - half, float(across.max()) + half
    length, width = a1 - a0, b1 - b0
    if width > length:  # the heading is along the longer side
        length, width, yaw = width, length, yaw + math.pi / 2
    am, bm = (a0 + a1) / 2, (b0 + b1) / 2
    cx, cy = mx + am * c - bm * s, my + am * s + bm * c
    yaw = (yaw + math.pi / 2) % math.pi - math.pi / 2
    # A tilted staircase of cells spans more than the footprint it was drawn from: scale both
    # sides so the box covers the cells' area.
    shrink = min(1.0, math.sqrt(len(rows) * grid.resolution ** 2 / max(length * width, 1e-9)))
    return cx, cy, yaw, length * shrink, width * shrink


def vehicles(vehicle_prob: np.ndarray, center: np.ndarray, offset: np.ndarray, grid: BevGrid,
             cfg: InstanceConfig = InstanceConfig()) -> tuple[list[Vehicle], np.ndarray]:
    """The vehicles of one prediction (strongest score first) and the instance map (Y, X),
    relabelled so that vehicle k (0-based in the list) has label k + 1."""
    labels, peaks = group(vehicle_prob, center, offset, cfg)
    out, relabel = [], np.zeros(len(peaks) + 1, dtype=np.int32)
    if len(peaks):
        flat = labels.ravel()
        order = np.argsort(flat, kind="stable")
        bounds = np.searchsorted(flat[order], np.arange(1, len(peaks) + 2))
        found = []
        for k in range(len(peaks)):
            idx = order[bounds[k]:bounds[k + 1]]
            if len(idx) == 0:
                continue
            rows, cols = np.divmod(idx, labels.shape[1])
            x, y, yaw, length, width = box_of_cells(rows, cols, grid)
            pr, pc = int(peaks[k, 0]), int(peaks[k, 1])
            score = float(center[pr, pc]) * float(vehicle_prob.ravel()[idx].mean())
            found.append((score, k, Vehicle(x, y, yaw, length, width, score, len(idx),
                                            (pr, pc))))
        found.sort(key=lambda t: (-t[0], t[1]))
        for i, (_, k, v) in enumerate(found):
            relabel[k + 1] = i + 1
            out.append(v)
    return out, relabel[labels]
