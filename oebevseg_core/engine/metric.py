"""The one IoU metric: total intersection / total union over a split, in integers.

A prediction is a vehicle cell when sigmoid(logit) > 0.5 (equivalently logit > 0). Two
protocols: ``unfiltered`` (every vehicle counts) and ``filtered`` (cells of vehicles of
visibility level 1, 0-40 % visible, are ignored in prediction and ground truth alike, as
SimpleBEV does). Zones are the grid's Chebyshev rings (``BevGrid.zone_index``) plus
``all``. Used by training's validation, `oebevseg eval`, `eval-bag` and the demo.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from oebevseg_core.grid import BevGrid

THRESHOLD = 0.5
PROTOCOLS = ("unfiltered", "filtered")
ZONES = ("0-20", "20-35", "35-50", "all")


def predicted_cells(vehicle_prob: torch.Tensor | np.ndarray):
    """The one decision rule: a cell is predicted a vehicle when its probability > 0.5."""
    return vehicle_prob > THRESHOLD


def _zone_masks(grid: BevGrid) -> np.ndarray:
    """Bool (4, Y, X): one mask per entry of ZONES."""
    z = grid.zone_index()
    return np.stack([z == 0, z == 1, z == 2, np.ones_like(z, dtype=bool)])


@dataclass
class IoUCounts:
    """Integer intersection and union per protocol and zone, summed over frames."""

    grid: BevGrid = field(default_factory=BevGrid)
    intersection: np.ndarray = None  # int64 (2, 4): PROTOCOLS x ZONES
    union: np.ndarray = None
    frames: int = 0

    def __post_init__(self) -> None:
        shape = (len(PROTOCOLS), len(ZONES))
        if self.intersection is None:
            self.intersection = np.zeros(shape, dtype=np.int64)
        if self.union is None:
            self.union = np.zeros(shape, dtype=np.int64)
        self._zones = torch.from_numpy(_zone_masks(self.grid))

    def update(self, pred: torch.Tensor | np.ndarray, vehicle: torch.Tensor | np.ndarray,
               visibility: torch.Tensor | np.ndarray) -> None:
        """Add frames. ``pred`` bool (B, Y, X) or (Y, X): the predicted vehicle cells;
        ``vehicle`` {0, 1} and ``visibility`` (0 background, 1..4 nuScenes level) alike."""
        pred, veh, vis = (torch.as_tensor(a) for a in (pred, vehicle, visibility))
        if pred.dim() == 2:
            pred, veh, vis = pred[None], veh[None], vis[None]
        if pred.shape != veh.shape or veh.shape != vis.shape or \
                tuple(pred.shape[1:]) != self.grid.shape:
            raise ValueError(f"IoUCounts.update: prediction {tuple(pred.shape)}, vehicle "
                             f"{tuple(veh.shape)} and visibility {tuple(vis.shape)} must all be "
                             f"(B, {self.grid.shape[0]}, {self.grid.shape[1]})")
        pred, veh = pred.bool().cpu(), veh.bool().cpu()
        keep = vis.cpu() != 1  # the filtered protocol's valid cells
        zones = self._zones
        for p, valid in enumerate((None, keep)):
            inter, uni = pred & veh, pred | veh
            if valid is not None:
                inter, uni = inter & valid, uni & valid
            # (B, Y, X) x (4, Y, X) -> counts per zone, in integers.
            self.intersection[p] += (inter[:, None] & zones).sum((0, 2, 3)).numpy()
            self.union[p] += (uni[:, None] & zones).sum((0, 2, 3)).numpy()
        self.frames += int(pred.shape[0])

    def merge(self, other: "IoUCounts") -> "IoUCounts":
        self.intersection += other.intersection
        self.union += other.union
        self.frames += other.frames
        return self

    def iou(self) -> dict[str, dict[str, float]]:
        """``iou[protocol][zone]``; NaN where the union is empty (no vehicle in that zone)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            v = np.where(self.union > 0, self.intersection / np.maximum(self.union, 1), np.nan)
        return {p: {z: float(v[i, j]) for j, z in enumerate(ZONES)}
                for i, p in enumerate(PROTOCOLS)}

    def to_dict(self) -> dict:
        """The JSON layout of `oebevseg eval --json`: iou, and the counts behind it."""
        return {"iou": self.iou(), "frames": self.frames,
                "intersection": {p: dict(zip(ZONES, map(int, self.intersection[i])))
                                 for i, p in enumerate(PROTOCOLS)},
                "union": {p: dict(zip(ZONES, map(int, self.union[i])))
                          for i, p in enumerate(PROTOCOLS)}}


def format_iou_table(results: dict[str, IoUCounts], rasterization: str) -> str:
    """Paper Table VI's shape: rows are checkpoints, columns both protocols x zones."""
    head = "".join(f"{z:>8}" for z in ZONES)
    lines = [f"{'':<28}{'visibility filtered':^32}  {'unfiltered':^32}",
             f"{'checkpoint':<28}{head}  {head}"]
    for name, counts in results.items():
        iou = counts.iou()
        cells = ["".join(f"{100 * iou[p][z]:>8.2f}" for z in ZONES)
                 for p in ("filtered", "unfiltered")]
        label = name if len(name) <= 27 else "..." + name[-24:]
        lines.append(f"{label:<28}{cells[0]}  {cells[1]}")
    n = {c.frames for c in results.values()}
    lines.append(f"IoU in %, {'/'.join(map(str, sorted(n)))} keyframes; ground truth rasterised "
                 f"{'by cell centre' if rasterization == 'center' else 'as SimpleBEV (fillPoly)'}")
    return "\n".join(lines)
